"""Setpoint scenarios and the reachable range of a plant (DESIGN §6).

``reachable_range(plant)`` is, per grid cell, the largest |s| that constant actions in [-1, 1] reach at
steady state: the row-abs-sum of the DC gain matrix ``G = Cbar (I - Abar)^-1 Bbar`` (each action at +1 or
-1 with the sign of its gain). Setpoints lie within ``0.9 * reach`` so the oracle can reach them.

Scenarios (the draft's three tests):

- ``zero``: every setpoint is 0.
- ``constant``: one random setpoint field per episode, held for the whole episode.
- ``varying``: a random setpoint field that moves smoothly in time.

Two more (DESIGN §6 "More scenarios"), harder than the draft's, with setpoints per cell:

- ``per-cell``: an independent constant per cell, uniform over 5-95% of that cell's steady-state range
  ``[-reach_k, reach_k]``, i.e. ``sp_k = reach_k * U(-0.9, 0.9)``, held for the episode.
- ``fast``: per-cell sinusoids ``sp_k(t) = 0.9 reach_k sin(0.15 t + phi_k)``, random phase ``phi_k``,
  over the same range.

Both are drawn per subsystem (``N / plant.block`` per side) and repeated over patches. On coupled grids not
every such field is reachable jointly, and the oracle drops as well; compare ratios.

Each setpoint is the steady-state output of a constant action field ``0.9 z``: ``sp = G (0.9 z)``, with
``z`` a random field in [-1, 1] that is smooth in space (and, for ``varying``, in time). So
``|sp_k| <= 0.9 * reach_k`` cell by cell, as DESIGN §6 asks, and, more than that, the whole field is
reachable jointly by actions within [-1, 1] (a per-cell bound alone is not enough once cells are coupled:
with the ``random`` topology, fields drawn independently per cell up to 0.9 reach are often not reachable
together, and a low-order ``mimo`` plant only reaches a subspace of fields). For ``independent`` plants
``sp = 0.9 g_k z_k``, smooth in space; coupling makes ``sp`` as smooth as the plant's response to ``z``.
The fields ``z`` are drawn on the subsystem grid (``N / plant.block`` per side) and repeated over patches.

Example::

    reach = reachable_range(plant)                                  # (N, N)
    sp = make_setpoints("varying", plant, batch=4, T=50, rng=rng)   # (4, 51, N, N)
"""

from __future__ import annotations

import weakref

import numpy as np
from scipy.ndimage import gaussian_filter

from .plant import Plant
from .errors import InputError

__all__ = ["SCENARIOS", "MORE_SCENARIOS", "ALL_SCENARIOS", "FAST_RAD_PER_STEP", "SETPOINT_FRACTION", "dc_gain", "reachable_range", "smooth_fields", "make_setpoints"]

SCENARIOS: tuple[str, ...] = ("zero", "constant", "varying")
"""The draft's three setpoint tests."""
MORE_SCENARIOS: tuple[str, ...] = ("per-cell", "fast")
"""Independent setpoints per cell: constant (``per-cell``) and sinusoidal (``fast``)."""
ALL_SCENARIOS: tuple[str, ...] = SCENARIOS + MORE_SCENARIOS
"""Every scenario ``make_setpoints`` accepts, in table order."""
FAST_RAD_PER_STEP: float = 0.15
"""Angular frequency of the ``fast`` scenario's sinusoids, radians per control step."""
SETPOINT_FRACTION: float = 0.9
"""Setpoints lie within this fraction of the reachable range, cell by cell."""

_DC_CACHE: "weakref.WeakKeyDictionary[Plant, np.ndarray]" = weakref.WeakKeyDictionary()


def dc_gain(plant: Plant) -> np.ndarray:
    """Steady-state gain from constant actions to outputs, ``Cbar (I - Abar)^-1 Bbar``, (N², N²) float64.

    Computed with one sparse LU of ``I - Abar`` and cached per plant.
    """
    if plant not in _DC_CACHE:
        NN = plant.N * plant.N
        x = plant.steady_state(np.eye(NN).reshape(NN, plant.N, plant.N))  # (N², n_x): row j = response to e_j
        _DC_CACHE[plant] = np.asarray(plant.Cbar @ x.T)
    return _DC_CACHE[plant]


def reachable_range(plant: Plant) -> np.ndarray:
    """Per cell, the largest |s| constant actions in [-1, 1] reach at steady state, (N, N) float64 > 0."""
    reach = np.abs(dc_gain(plant)).sum(axis=1).reshape(plant.N, plant.N)
    assert np.all(reach > 0), "every cell must be reachable"
    return reach


def smooth_fields(
    rng: np.random.Generator, batch: int, T: int | None, side: int, sigma_space: float, sigma_time: float | None
) -> np.ndarray:
    """Random fields smooth in space (periodic) and optionally in time, each scaled to max |z| = 1.

    Parameters
    ----------
    rng : numpy.random.Generator
    batch : int
        Number of independent fields.
    T : int or None
        Number of time points; None gives one field per batch entry (no time axis).
    side : int
        Grid side.
    sigma_space, sigma_time : float
        Gaussian smoothing widths in cells and in steps.

    Returns
    -------
    z : (batch, side, side) or (batch, T, side, side) float64 in [-1, 1]; per batch entry max |z| = 1.
    """
    shape = (batch, side, side) if T is None else (batch, T, side, side)
    white = rng.standard_normal(shape)
    sig = (0.0, sigma_space, sigma_space) if T is None else (0.0, sigma_time, sigma_space, sigma_space)
    mode = ("wrap", "wrap", "wrap") if T is None else ("wrap", "nearest", "wrap", "wrap")
    z = gaussian_filter(white, sigma=sig, mode=mode) if side > 1 or T is not None else white
    peak = np.abs(z).reshape(batch, -1).max(axis=1)
    return z / peak.reshape((batch,) + (1,) * (z.ndim - 1))


def make_setpoints(
    scenario: str,
    plant: Plant,
    batch: int,
    T: int,
    rng,
    *,
    sigma_space: float | None = None,
    sigma_time: float | None = None,
) -> np.ndarray:
    """Setpoint schedules of ``batch`` episodes of ``T`` steps.

    Parameters
    ----------
    scenario : {"zero", "constant", "varying", "per-cell", "fast"}
    plant : Plant
    batch, T : int
        Episodes and steps; the schedule covers ``sp_0 … sp_T``.
    rng : int or numpy.random.Generator
    sigma_space : float, optional
        Spatial smoothing in subsystem cells (default a quarter of the subsystem grid side).
    sigma_time : float, optional
        Temporal smoothing of ``varying`` in steps (default ``max(2, T / 8)``); the field is drawn on
        keyframes every ``sigma_time // 3`` steps and interpolated linearly in between.

    Returns
    -------
    sp : (batch, T + 1, N, N) float64 with ``|sp| <= 0.9 * reachable_range(plant)`` everywhere; for the
        draft's three scenarios each ``sp[i, t]`` is the steady-state output of constant actions within
        [-0.9, 0.9] (jointly reachable); ``per-cell`` and ``fast`` only bound each cell.
    """
    if scenario not in ALL_SCENARIOS:
        raise InputError(f"unknown setpoint scenario {scenario!r}; choose one of {', '.join(ALL_SCENARIOS)}")
    N, b = plant.N, plant.block
    if scenario == "zero":
        return np.zeros((batch, T + 1, N, N))
    rng = np.random.default_rng(rng)
    if scenario in MORE_SCENARIOS:
        return _per_cell_setpoints(scenario, plant, batch, T, rng)
    side = N // b
    sigma_space = max(side / 4.0, 0.5) if sigma_space is None else sigma_space
    sigma_time = max(2.0, T / 8.0) if sigma_time is None else sigma_time
    if scenario == "constant":
        z = smooth_fields(rng, batch, None, side, sigma_space, None)[:, None]  # (batch, 1, side, side)
        h = 1
    else:
        # Keyframes every h ~ sigma_time / 3 steps, linearly interpolated in time. Smoothing, the steady-state
        # map and interpolation are all linear, so this is interpolating sp itself, and every sp_t stays the
        # steady state of an action field within [-0.9, 0.9] (a convex combination of two). The error is
        # about h^2 / (8 sigma_time^2) ~ 1% of the amplitude; the cost (filter, sparse solves) drops h-fold.
        h = max(1, int(sigma_time // 3))
        z = smooth_fields(rng, batch, -(-T // h) + 1, side, sigma_space, sigma_time / h)
    z = np.repeat(np.repeat(z, b, axis=-2), b, axis=-1)
    K = z.shape[1]
    # steady state through the sparse LU of I - Abar: cheaper than the dense (N², N²) gain for many fields
    sp = plant.output(plant.steady_state(SETPOINT_FRACTION * z.reshape(-1, N, N))).reshape(batch, K, N, N)
    if scenario == "constant":
        return np.repeat(sp, T + 1, axis=1)
    t = np.arange(T + 1) / h
    i0 = np.minimum(t.astype(int), K - 2)
    w = (t - i0)[None, :, None, None]
    return (1.0 - w) * sp[:, i0] + w * sp[:, i0 + 1]


def _per_cell_setpoints(scenario: str, plant: Plant, batch: int, T: int, rng: np.random.Generator) -> np.ndarray:
    """``per-cell`` and ``fast`` schedules, (batch, T + 1, N, N) float64 (see the module docstring)."""
    N, b = plant.N, plant.block
    side = N // b
    reach = reachable_range(plant)  # (N, N), equal over each subsystem's patch
    if scenario == "per-cell":
        # 5-95% of [-reach, reach]: -reach + 2 reach (0.05 + 0.9 u) = 0.9 reach (2u - 1)
        z = rng.uniform(-1.0, 1.0, size=(batch, 1, side, side))
    else:
        phase = rng.uniform(0.0, 2.0 * np.pi, size=(batch, 1, side, side))
        t = np.arange(T + 1, dtype=np.float64)[None, :, None, None]
        z = np.sin(FAST_RAD_PER_STEP * t + phase)
    z = np.repeat(np.repeat(z, b, axis=-2), b, axis=-1)
    sp = SETPOINT_FRACTION * reach * z
    return np.repeat(sp, T + 1, axis=1) if scenario == "per-cell" else sp
