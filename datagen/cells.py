"""Cell families: random stable subsystems as python-control objects, discretised with ZOH (DESIGN §2).

Every subsystem is a continuous-time state-space cell whose parameters are drawn with an explicit
``numpy.random.Generator`` (python-control's ``rss``/``drss`` cannot be seeded), discretised with zero-order
hold (ZOH). All K cells of a grid are discretised at once (``cell_matrices``): in closed form for the
first-order families (``A_d = e^{-p dt}``, ``B_d = g (1 - e^{-p dt})``) and with one batched
``scipy.linalg.expm`` over the stacked ``[[A, B], [0, 0]] dt`` matrices otherwise (``zoh``). python-control's
per-cell ``control.c2d(..., method="zoh")`` is the reference (``reference_cell_systems``; equal to 1e-12 in
``tests/test_datagen_plant.py``): it costs ~0.3 ms per cell with one BLAS thread and up to ~8 ms with a
default multi-threaded BLAS pool on a busy 2-core machine, i.e. seconds at N = 32. Subsystems are strictly
proper (D = 0), so the coupled grid has no algebraic loop.

Families (continuous-time transfer functions, DC gain ``g``):

- ``first-order``: ``g p / (s + p)``, random pole ``p ~ U(0.5, 5)`` rad/s and gain ``g ~ U(0.5, 2)``.
- ``gain``: ``g / (s + 1)``, pole fixed at 1 rad/s, ``g`` a spatially smooth random field in [0.5, 2]
  over the subsystem grid (one free parameter per cell, DESIGN §8).
- ``second-order``: ``g w^2 / (s^2 + 2 z w s + w^2)``, damping ``z ~ U(0.3, 1.2)``, natural frequency
  ``w ~ U(1, 5)`` rad/s, ``g ~ U(0.5, 2)``.

- ``random``: random stable SISO systems of order 1-3 with real and complex poles, DC gain of either sign
  over a wide log-uniform range, optional feedthrough (``datagen.random_cells``, its own module; its
  docstring defines what windows mean when D != 0).

Gains of the first three families are positive by design, so a cell's sign is the same everywhere (not so in
``random``, whose sign every gain-aware baseline reads off the plant); the DESIGN §8 remark that a start
does not identify a gain still holds for its magnitude.

Example::

    A, B, C, D = cell_matrices("first-order", 16, dt=0.1, rng=np.random.default_rng(0))  # (16, 1, 1) each
    systems = cell_systems("first-order", 16, dt=0.1, rng=np.random.default_rng(0))       # same, as control.ss
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.ndimage import gaussian_filter

from .errors import InputError

if TYPE_CHECKING:
    import control

# python-control is imported inside the functions that build systems: importing it (scipy.signal) takes
# seconds, and the command line must answer bad input in well under a second.

__all__ = [
    "FAMILIES",
    "GAIN_RANGE",
    "smooth_field",
    "cell_parameters",
    "continuous_cell",
    "continuous_cells",
    "zoh",
    "cell_matrices",
    "cell_systems",
    "reference_cell_systems",
    "mimo_matrices",
    "mimo_system",
    "stack_cells",
]

FAMILIES: tuple[str, ...] = ("first-order", "gain", "second-order", "random")
"""Cell families every SISO topology accepts (``random``: ``datagen.random_cells``, SISO topologies only)."""

GAIN_RANGE: tuple[float, float] = (0.5, 2.0)
"""Range of the DC gain ``g`` of a cell."""


def smooth_field(rng: np.random.Generator, side: int, sigma: float | None = None) -> np.ndarray:
    """A spatially smooth random field on a ``side × side`` periodic grid, scaled to [0, 1].

    Parameters
    ----------
    rng : numpy.random.Generator
        Source of the white noise that is smoothed.
    side : int
        Grid side; the field has ``side**2`` values.
    sigma : float, optional
        Gaussian smoothing width in cells, default ``side / 4``.

    Returns
    -------
    field : (side, side) float64 in [0, 1]
        Min-max scaled; a constant 0.5 when ``side == 1``.
    """
    white = rng.standard_normal((side, side))
    if side == 1:
        return np.full((1, 1), 0.5)
    sigma = side / 4.0 if sigma is None else sigma
    field = gaussian_filter(white, sigma=sigma, mode="wrap")
    span = field.max() - field.min()
    return (field - field.min()) / span if span > 0 else np.full_like(field, 0.5)


def cell_parameters(family: str, K: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Draw the continuous-time parameters of ``K`` cells of one family.

    Parameters
    ----------
    family : {"first-order", "gain", "second-order"}
    K : int
        Number of cells, a perfect square (the subsystem grid is ``sqrt(K) × sqrt(K)``, row-major).
    rng : numpy.random.Generator

    Returns
    -------
    params : dict of (K,) float64 arrays
        ``g`` (DC gain) always; ``p`` (pole, rad/s) for the first-order families; ``z`` (damping) and
        ``w`` (natural frequency, rad/s) for ``second-order``.
    """
    lo, hi = GAIN_RANGE
    if family == "first-order":
        return {"p": rng.uniform(0.5, 5.0, K), "g": rng.uniform(lo, hi, K)}
    if family == "gain":
        side = int(round(np.sqrt(K)))
        assert side * side == K, "gain family needs a square subsystem grid"
        g = lo + (hi - lo) * smooth_field(rng, side).ravel()
        return {"p": np.ones(K), "g": g}
    if family == "second-order":
        return {"z": rng.uniform(0.3, 1.2, K), "w": rng.uniform(1.0, 5.0, K), "g": rng.uniform(lo, hi, K)}
    raise InputError(f"unknown cell family {family!r}; choose one of {', '.join(FAMILIES)}")


def continuous_cell(family: str, params: dict[str, np.ndarray], k: int) -> control.StateSpace:
    """Cell ``k`` of a family as a continuous-time python-control state-space system (D = 0).

    First-order cells are ``x' = -p x + p g u, y = x``; second-order cells use the controllable
    canonical form of ``g w^2 / (s^2 + 2 z w s + w^2)``.
    """
    import control

    g = float(params["g"][k])
    if family in ("first-order", "gain"):
        p = float(params["p"][k])
        return control.ss([[-p]], [[p * g]], [[1.0]], [[0.0]])
    z, w = float(params["z"][k]), float(params["w"][k])
    return control.ss([[0.0, 1.0], [-w * w, -2.0 * z * w]], [[0.0], [1.0]], [[g * w * w, 0.0]], [[0.0]])


def continuous_cells(family: str, params: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """All cells of a family as stacked continuous-time matrices (the realisation of ``continuous_cell``).

    Returns
    -------
    A (K, n, n), B (K, n, 1), C (K, 1, n), D (K, 1, 1) : float64, n = 1 (first-order families) or 2.
    """
    g = np.asarray(params["g"], dtype=float)
    K = g.shape[0]
    if family in ("first-order", "gain"):
        p = np.asarray(params["p"], dtype=float)
        return (-p.reshape(K, 1, 1), (p * g).reshape(K, 1, 1), np.ones((K, 1, 1)), np.zeros((K, 1, 1)))
    z, w = np.asarray(params["z"], dtype=float), np.asarray(params["w"], dtype=float)
    A = np.zeros((K, 2, 2))
    A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = 1.0, -w * w, -2.0 * z * w
    B = np.zeros((K, 2, 1))
    B[:, 1, 0] = 1.0
    C = np.zeros((K, 1, 2))
    C[:, 0, 0] = g * w * w
    return A, B, C, np.zeros((K, 1, 1))


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of a stack of continuous systems, one batched matrix exponential.

    ``expm([[A, B], [0, 0]] dt) = [[A_d, B_d], [0, I]]`` (the block formula ``control.c2d(method="zoh")``
    and ``scipy.signal.cont2discrete`` use, per system); ``C`` and ``D`` are unchanged by ZOH.

    Parameters
    ----------
    A : (K, n, n), B : (K, n, m) float64 continuous-time matrices of K systems of one size.
    dt : float, sampling time in seconds.

    Returns
    -------
    A_d (K, n, n), B_d (K, n, m) : float64.
    """
    from scipy.linalg import expm

    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    K, n, m = B.shape
    M = np.zeros((K, n + m, n + m))
    M[:, :n, :n], M[:, :n, n:] = A * dt, B * dt
    E = expm(M)  # batched over the leading axis (scipy >= 1.9)
    return np.ascontiguousarray(E[:, :n, :n]), np.ascontiguousarray(E[:, :n, n:])


def cell_matrices(family: str, K: int, dt: float, rng: np.random.Generator, options=None) -> tuple[np.ndarray, ...]:
    """``K`` random stable SISO cells of ``family``, ZOH-discretised at ``dt``, as stacked matrices.

    The same draws as ``cell_systems`` and ``reference_cell_systems``. The first-order families use the
    closed form of their ZOH (``A_d = e^{-p dt}``, ``B_d = g (1 - e^{-p dt})``); others one batched
    ``expm`` (``zoh``), which any family given as stacked continuous (A, B, C, D) can use.

    Returns
    -------
    A (K, n, n), B (K, n, 1), C (K, 1, n), D (K, 1, 1) : float64 discrete matrices; cell k at row
        ``k // sqrt(K)``, column ``k % sqrt(K)`` of the subsystem grid.
    """
    if family not in FAMILIES:
        raise InputError(f"unknown cell family {family!r}; choose one of {', '.join(FAMILIES)}")
    if family == "random":  # cells of mixed order from datagen.random_cells (``options``: RandomCellOptions)
        return stack_cells(cell_systems(family, K, dt, rng, options))
    if options:
        raise InputError(f"cell options {sorted(options)} apply to the random family only, not {family!r}")
    params = cell_parameters(family, K, rng)
    if family in ("first-order", "gain"):
        decay = np.exp(-params["p"] * dt)
        return (decay.reshape(K, 1, 1), (params["g"] * -np.expm1(-params["p"] * dt)).reshape(K, 1, 1),
                np.ones((K, 1, 1)), np.zeros((K, 1, 1)))
    A, B, C, D = continuous_cells(family, params)
    Ad, Bd = zoh(A, B, dt)
    return Ad, Bd, C, D


def cell_systems(family: str, K: int, dt: float, rng: np.random.Generator, options=None) -> list[control.StateSpace]:
    """``K`` random stable SISO cells of ``family``, discretised with ZOH at sampling time ``dt``.

    ``options`` (a ``datagen.random_cells.RandomCellOptions`` or a dict of its fields) applies to the
    ``random`` family only, whose cells come from ``datagen.random_cells``.

    Returns
    -------
    systems : list of K discrete ``control.StateSpace`` (1 input, 1 output, D = 0), cell k at row
        ``k // sqrt(K)``, column ``k % sqrt(K)`` of the subsystem grid; the matrices of ``cell_matrices``.
    """
    import control

    if family == "random":
        from .random_cells import RandomCellOptions, random_cell_systems

        opts = options if isinstance(options, RandomCellOptions) else RandomCellOptions(**(options or {}))
        return random_cell_systems(K, dt, rng, opts)
    A, B, C, D = cell_matrices(family, K, dt, rng, options)
    return [control.ss(A[k], B[k], C[k], D[k], dt) for k in range(K)]


def reference_cell_systems(family: str, K: int, dt: float, rng: np.random.Generator,
                           options=None) -> list[control.StateSpace]:
    """The same cells as ``cell_systems``, built the slow reference way: ``control.c2d`` of each cell.

    For tests and the benchmark (``datagen.bench_build``): one python-control system and one ``c2d`` per
    cell. The ``random`` family is built by ``datagen.random_cells`` either way (``cell_systems``).
    """
    import control

    if family not in FAMILIES:
        raise InputError(f"unknown cell family {family!r}; choose one of {', '.join(FAMILIES)}")
    if family == "random":
        return cell_systems(family, K, dt, rng, options)
    params = cell_parameters(family, K, rng)
    return [control.c2d(continuous_cell(family, params, k), dt, method="zoh") for k in range(K)]


def mimo_matrices(family: str, n_io: int, n_states: int, dt: float, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """One random stable MIMO system with ``n_io`` inputs and outputs and ``n_states`` states (D = 0).

    The continuous state matrix is ``A = V Λ V^T`` with ``V`` a random orthogonal matrix (a well
    conditioned realisation) and ``Λ`` set by the family: ``first-order`` real poles ``-U(0.5, 5)``;
    ``gain`` every pole at -1 (``A = -I``); ``second-order`` 2×2 blocks of complex pole pairs with damping
    ``U(0.3, 1.2)`` and natural frequency ``U(1, 5)`` (n_states rounded down to even). ``B, C ~ N(0, 1)``;
    ``C`` is then scaled so the median row-abs-sum of the DC gain matrix is 1.25, the median SISO gain,
    which keeps outputs of all topologies on a comparable scale. Discretised with ZOH.

    Returns
    -------
    A (1, n, n), B (1, n, n_io), C (1, n_io, n), D (1, n_io, n_io) : float64, stacked as one cell.
    """
    if family not in FAMILIES:
        raise InputError(f"unknown cell family {family!r}; choose one of {', '.join(FAMILIES)}")
    if family == "random":
        raise InputError("the random cell family is SISO; use it with the independent, diffusion or random topology")
    if family == "second-order":
        n_states = max(2, n_states // 2 * 2)
        z, w = rng.uniform(0.3, 1.2, n_states // 2), rng.uniform(1.0, 5.0, n_states // 2)
        Lam = np.zeros((n_states, n_states))
        for i, (zi, wi) in enumerate(zip(z, w)):  # companion block of s^2 + 2 z w s + w^2
            Lam[2 * i: 2 * i + 2, 2 * i: 2 * i + 2] = [[0.0, wi], [-wi, -2.0 * zi * wi]]
    elif family == "gain":
        Lam = -np.eye(n_states)
    else:
        Lam = np.diag(-rng.uniform(0.5, 5.0, n_states))
    V, _ = np.linalg.qr(rng.standard_normal((n_states, n_states)))
    A = V @ Lam @ V.T
    B = rng.standard_normal((n_states, n_io))
    C = rng.standard_normal((n_io, n_states))
    dc = C @ np.linalg.solve(-A, B)
    C *= np.mean(GAIN_RANGE) / np.median(np.abs(dc).sum(axis=1))
    # ZOH is linear in B: Bd = (int_0^dt e^{A s} ds) B. So discretise the n-input system (A, I) (an expm of
    # size 2n, not n + n_io: 1 s -> 10 ms at N = 32) and apply the integral to B; same matrices as
    # c2d(ss(A, B, C, 0)) up to rounding (tests/test_datagen_plant.py checks it).
    Ad, unit_B = zoh(A[None], np.eye(n_states)[None], dt)
    return Ad, unit_B @ B, C[None], np.zeros((1, n_io, n_io))


def mimo_system(family: str, n_io: int, n_states: int, dt: float, rng: np.random.Generator) -> control.StateSpace:
    """``mimo_matrices`` as one discrete ``control.StateSpace`` with ``n_io`` inputs and outputs."""
    import control

    A, B, C, D = mimo_matrices(family, n_io, n_states, dt, rng)
    return control.ss(A[0], B[0], C[0], D[0], dt)


def stack_cells(systems: list[control.StateSpace]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Stack the matrices of equally sized systems.

    Returns
    -------
    A (K, n, n), B (K, n, m), C (K, q, n), D (K, q, m) : float64
    """
    A = np.stack([np.asarray(s.A, dtype=float) for s in systems])
    B = np.stack([np.asarray(s.B, dtype=float) for s in systems])
    C = np.stack([np.asarray(s.C, dtype=float) for s in systems])
    D = np.stack([np.asarray(s.D, dtype=float) for s in systems])
    return A, B, C, D
