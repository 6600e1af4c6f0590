"""Plants that change during an episode (the draft's Fig. 2: the system h_t may differ from h_{t-1}).

At step K of an episode the plant in force is replaced by a *switched* plant (``switch_plant``); the state
``x_K`` is carried over unchanged, so what the switch keeps depends on its kind:

- ``redraw``: new cells of the same family (``cell_systems``, or a new ``mimo_system`` of the same state
  size), the same coupling W. Every cell changes. ``x_K`` keeps its meaning cell by cell (n states per cell,
  same order): for ``first-order`` and ``gain`` cells (C = 1, the state is the output) the outputs are kept
  exactly and only the dynamics change; for ``second-order`` cells the canonical-form state is kept, so the
  output jumps to ``C' x_K``; for ``mimo`` the state is kept as numbers but has no shared meaning.
- ``gain-flip``: the sign of the actuator of a share of the cells flips (their DC gain g becomes -g).
- ``scale``: the actuator of a share of the cells is multiplied by ``scale`` (g becomes scale · g).

For ``gain-flip`` and ``scale`` the switched cell k has ``B_k' = d_k B_k`` and the coupling rows of its
input are divided by ``d_k`` (``W' = diag(1/d) W``), so ``B_blk' W' = B_blk W``: the closed grid's state
matrix ``Abar`` is unchanged (so is its stability), the state and the outputs are kept exactly, the free
response is unchanged, and only the response to actions changes: ``Bbar' = Bbar diag(d)`` on the action
pixels of the cells switched. On an ``independent`` grid that is exactly the cell's gain g -> d g.

The switched plant is an ordinary ``Plant`` (``step``, ``to_control``, the oracle and ``reachable_range``
work on it). Setpoints drawn for the original plant may lie beyond what the new one reaches (``scale`` < 1,
``redraw``); ``switched_setpoints`` clips the post-switch ones to ``0.9 * reachable_range(new)`` cell by
cell (``gain-flip`` keeps every reach, so it changes no setpoint).

Example::

    new, changed = switch_plant(plant, "gain-flip", rng=np.random.default_rng(3), share=0.5)
    # changed: (N, N) bool, the cells whose gain flipped; new.step(x, a) from step K on
"""

from __future__ import annotations

import numpy as np

from .plant import Plant
from .errors import InputError

__all__ = ["SWITCHES", "check_switch", "switch_plant", "switched_setpoints"]

SWITCHES: tuple[str, ...] = ("redraw", "gain-flip", "scale")
"""Kinds of plant switch, see the module docstring."""


def check_switch(kind: str, share: float = 0.5, scale: float = 0.5) -> None:
    """Raise ``InputError`` for an unknown kind, a share outside (0, 1] or a scale that is not > 0."""
    if kind not in SWITCHES:
        raise InputError(f"unknown plant switch {kind!r}; choose one of {', '.join(SWITCHES)}")
    if not 0.0 < float(share) <= 1.0:
        raise InputError(f"switch share must be in (0, 1], got {share}")
    if not float(scale) > 0.0:
        raise InputError(f"switch scale must be > 0 (use gain-flip for a sign change), got {scale}")


def _patch_mask(plant: Plant, inputs: np.ndarray) -> np.ndarray:
    """(N, N) bool: the grid cells whose actions drive the stacked subsystem inputs ``inputs``."""
    side = plant.N // plant.block
    coarse = np.zeros(side * side, dtype=bool)
    coarse[inputs] = True
    b = plant.block
    return np.repeat(np.repeat(coarse.reshape(side, side), b, axis=0), b, axis=1)


def switch_plant(plant: Plant, kind: str, rng=None, *, share: float = 0.5, scale: float = 0.5
                 ) -> tuple[Plant, np.ndarray]:
    """The plant an episode switches to, and which grid cells the switch changed.

    Parameters
    ----------
    plant : Plant
        The plant in force before the switch.
    kind : {"redraw", "gain-flip", "scale"}
        See the module docstring.
    rng : int, numpy.random.Generator or None
        Draws the new cells (``redraw``) or which cells switch (``gain-flip``, ``scale``).
    share : float in (0, 1]
        ``gain-flip``/``scale``: share of the subsystem-grid cells that switch, ``max(1, round(share · K'))``
        of the ``K' = (N / block)²`` actuated cells, drawn without replacement. Ignored by ``redraw``.
    scale : float > 0
        ``scale``: factor on the switched cells' actuators. Ignored by the other kinds.

    Returns
    -------
    new : Plant
        Same N, topology, family, dt, block and state layout (``n_x``) as ``plant``.
    changed : (N, N) bool
        Grid cells whose own gain changed (every cell for ``redraw``).

    Raises
    ------
    InputError
        Bad kind, share or scale; a redrawn coupled grid that is unstable (radius >= 1).
    """
    import control

    import scipy.sparse as sp

    from .cells import cell_systems, mimo_system

    check_switch(kind, share, scale)
    rng = np.random.default_rng(rng)
    n_inputs = (plant.N // plant.block) ** 2  # stacked subsystem inputs = actuated subsystem-grid cells
    if kind == "redraw":
        if plant.topology == "mimo":
            systems = [mimo_system(plant.family, n_inputs, plant.n_x, plant.dt, rng)]
        else:
            systems = cell_systems(plant.family, plant.K, plant.dt, rng)
        new = Plant(N=plant.N, topology=plant.topology, family=plant.family, dt=plant.dt, block=plant.block,
                    systems=systems, W=plant.W, coupling=plant.coupling, boundary=plant.boundary)
        if new.n_x != plant.n_x:
            raise InputError(f"redrawn plant has {new.n_x} states, the original {plant.n_x}; cannot keep the state")
        if not new.radius < 1.0:
            raise InputError(f"redrawn {plant.topology} grid is unstable (spectral radius {new.radius:.4f}); "
                             "use another seed or a smaller coupling")
        return new, np.ones((plant.N, plant.N), dtype=bool)
    n_switch = max(1, int(round(float(share) * n_inputs)))
    chosen = np.sort(rng.choice(n_inputs, size=n_switch, replace=False))
    d = np.ones(n_inputs)
    d[chosen] = -1.0 if kind == "gain-flip" else float(scale)
    m = plant.cell_B.shape[2]
    systems = []
    for k, sys in enumerate(plant.systems):
        dk = d[k * m:(k + 1) * m][None, :]  # the cell's actuator gain: scales B (and D, were it nonzero)
        systems.append(control.ss(sys.A, np.asarray(sys.B, dtype=float) * dk, sys.C,
                                  np.asarray(sys.D, dtype=float) * dk, sys.dt))
    # u = M a + W y enters through B: W' = diag(1/d) W keeps B W, hence Abar, unchanged (module docstring)
    W = sp.diags(1.0 / d) @ plant.W
    new = Plant(N=plant.N, topology=plant.topology, family=plant.family, dt=plant.dt, block=plant.block,
                systems=systems, W=W, coupling=plant.coupling, boundary=plant.boundary, radius=plant.radius,
                stability=plant.stability)
    return new, _patch_mask(plant, chosen)


def switched_setpoints(sp: np.ndarray, K: int, new: Plant) -> np.ndarray:
    """Setpoint schedule after a switch at step K: ``sp_t`` for t >= K + 1 clipped to 0.9 · reach of ``new``.

    Parameters
    ----------
    sp : (E, T + 1, N, N) schedule ``sp_0 … sp_T`` drawn for the original plant.
    K : int
        Switch step: ``s_{K+1}`` is the first output the new plant makes, so ``sp_{K+1}`` is the first
        setpoint it is asked to reach.
    new : Plant
        The switched plant.

    Returns
    -------
    (E, T + 1, N, N) float64, a copy; unchanged where the new plant reaches the old setpoint.
    """
    from .setpoints import SETPOINT_FRACTION, reachable_range

    out = np.array(sp, dtype=np.float64, copy=True)
    lim = SETPOINT_FRACTION * np.asarray(reachable_range(new), dtype=np.float64)
    out[:, K + 1:] = np.clip(out[:, K + 1:], -lim, lim)
    return out
