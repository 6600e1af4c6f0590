"""Coupling topologies: the matrix W of ``u = a + W y`` and the stability check (DESIGN §2).

W acts on the stacked subsystem outputs ``y`` (length K·q) and adds to the stacked subsystem inputs
``u`` (length K·m); subsystem k sits at row ``k // side``, column ``k % side`` of the subsystem grid.

- ``mimo``: one MIMO subsystem, no coupling (W = 0).
- ``independent``: W = 0.
- ``diffusion``: ``W = coupling · L``, L the 4-neighbour graph Laplacian (``L = adjacency - degree``, so
  ``u_k += coupling · sum_j (y_j - y_k)``), periodic or zero-flux boundary.
- ``random``: ``W[k, pi(k)] = ±coupling`` with a random sign, pi a random permutation without fixed points
  (a derangement), so every subsystem listens to exactly one other subsystem.

The coupled grid must be stable. ``radius_bound`` first tries a certified upper bound on the spectral radius
(about a millisecond; conclusive for first-order cells at ordinary couplings); when it is below 1 the grid is
stable and no eigenvalue solve is needed. Otherwise ``spectral_radius`` of the assembled discrete state
matrix is checked by ``stabilise``, which refuses (``InputError`` naming the radius) or rescales the
coupling when asked.
"""

from __future__ import annotations

import warnings
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .errors import InputError

__all__ = [
    "TOPOLOGIES",
    "BOUNDARIES",
    "DEFAULT_COUPLING",
    "laplacian",
    "derangement",
    "coupling_matrix",
    "spectral_radius",
    "stabilise",
    "radius_bound",
]

TOPOLOGIES: tuple[str, ...] = ("mimo", "independent", "diffusion", "random")
BOUNDARIES: tuple[str, ...] = ("periodic", "zero-flux")
DEFAULT_COUPLING: dict[str, float] = {"mimo": 0.0, "independent": 0.0, "diffusion": 0.2, "random": 0.3}
"""Coupling gain per topology when none is given; each keeps every family's grid stable."""

_DENSE_EIG_MAX = 400  # below this size dense eigvals is faster and exact; above, ARPACK (see spectral_radius)


def laplacian(side: int, boundary: str = "periodic") -> sp.csr_matrix:
    """4-neighbour graph Laplacian ``adjacency - degree`` of a ``side × side`` grid, (side², side²) CSR.

    With ``periodic`` boundary the grid wraps (on a side of 2 both horizontal neighbours are the same
    cell, giving weight 2); with ``zero-flux`` boundary cells on the edge have fewer neighbours. Every row
    sums to zero.
    """
    if boundary not in BOUNDARIES:
        raise InputError(f"unknown boundary {boundary!r}; choose one of {', '.join(BOUNDARIES)}")
    K = side * side
    r, c = np.divmod(np.arange(K), side)
    rows, cols = [], []
    for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
        rr, cc = r + dr, c + dc
        if boundary == "periodic":
            rr, cc, ok = rr % side, cc % side, np.ones(K, bool)
        else:
            ok = (rr >= 0) & (rr < side) & (cc >= 0) & (cc < side)
        nb = rr * side + cc
        keep = ok & (nb != np.arange(K))  # a 1-wide periodic grid would link a cell to itself
        rows.append(np.arange(K)[keep])
        cols.append(nb[keep])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    adj = sp.coo_matrix((np.ones(rows.size), (rows, cols)), shape=(K, K)).tocsr()
    return (adj - sp.diags(np.asarray(adj.sum(axis=1)).ravel())).tocsr()


def derangement(K: int, rng: np.random.Generator) -> np.ndarray:
    """A uniformly random permutation of ``range(K)`` without fixed points, (K,) int64 (K >= 2)."""
    if K < 2:
        raise InputError("the random topology needs at least 2 subsystems (grid / subsystem block >= 2)")
    while True:  # rejection: about e tries on average
        perm = rng.permutation(K)
        if not np.any(perm == np.arange(K)):
            return perm


def coupling_matrix(
    topology: str,
    side: int,
    coupling: float,
    rng: np.random.Generator,
    *,
    boundary: str = "periodic",
    n_io: int = 1,
) -> sp.csr_matrix:
    """The coupling matrix W of a topology on a ``side × side`` subsystem grid.

    Parameters
    ----------
    topology : {"mimo", "independent", "diffusion", "random"}
    side : int
        Side of the subsystem grid (K = side² subsystems).
    coupling : float
        Coupling gain (ignored by ``mimo`` and ``independent``).
    rng : numpy.random.Generator
        Draws the permutation and signs of ``random``.
    boundary : {"periodic", "zero-flux"}
        Boundary of ``diffusion``.
    n_io : int
        Inputs (= outputs) per subsystem; only ``mimo`` has more than one.

    Returns
    -------
    W : (K·n_io, K·n_io) float64 CSR, ``u += W @ y``.
    """
    K = side * side
    if topology in ("mimo", "independent"):
        return sp.csr_matrix((K * n_io, K * n_io))
    if topology == "diffusion":
        return (coupling * laplacian(side, boundary)).tocsr()
    if topology == "random":
        perm = derangement(K, rng)
        sign = rng.choice([-1.0, 1.0], size=K)
        return sp.csr_matrix((coupling * sign, (np.arange(K), perm)), shape=(K, K))
    raise InputError(f"unknown topology {topology!r}; choose one of {', '.join(TOPOLOGIES)}")


def spectral_radius(A: sp.spmatrix | np.ndarray) -> float:
    """Largest eigenvalue modulus of a square matrix.

    Dense ``eigvals`` up to 400 rows (exact); above, ARPACK's ``eigs`` for the 6 eigenvalues of largest
    magnitude, falling back to dense when ARPACK does not converge.
    """
    n = A.shape[0]
    if n == 0:
        return 0.0
    if n <= _DENSE_EIG_MAX:
        dense = A.toarray() if sp.issparse(A) else np.asarray(A)
        return float(np.abs(np.linalg.eigvals(dense)).max())
    try:
        # tol 1e-8, ncv 20: the radius to ~1e-10 (tests compare with dense eigvals to 1e-8) with about half
        # the work of tol 1e-10, ncv 40 (coupled second-order grids have clustered eigenvalues near the
        # radius: 1181 instead of 2589 products at N = 32)
        vals = spla.eigs(sp.csr_matrix(A), k=6, which="LM", tol=1e-8, ncv=20, maxiter=20 * n,
                         v0=np.ones(n) / np.sqrt(n), return_eigenvectors=False)
        return float(np.abs(vals).max())
    except spla.ArpackNoConvergence:
        dense = A.toarray() if sp.issparse(A) else np.asarray(A)
        return float(np.abs(np.linalg.eigvals(dense)).max())


def stabilise(
    radius_at: Callable[[float], float],
    coupling: float,
    *,
    rescale: bool = False,
    max_radius: float = 0.99,
) -> tuple[float, float, str]:
    """Check that a coupled grid is stable; refuse, or rescale its coupling gain when asked.

    Parameters
    ----------
    radius_at : callable
        ``radius_at(c)`` is the spectral radius of the assembled plant with coupling gain ``c``.
    coupling : float
        The requested coupling gain.
    rescale : bool
        If False (default) an unstable grid (radius >= 1) raises ``InputError``; if True the gain is
        scaled down by bisection until the radius is at most ``max_radius``, with a warning.
    max_radius : float
        Target radius of a rescaled grid.

    Returns
    -------
    coupling : float
        The gain used (the requested one unless rescaled).
    radius : float
        Spectral radius of the plant with that gain.
    note : str
        What was done, e.g. ``"stable (radius 0.95)"`` or ``"rescaled coupling 3 -> 1.2 (radius 0.99)"``.
    """
    radius = radius_at(coupling)
    if radius < 1.0:
        return coupling, radius, f"stable (spectral radius {radius:.4f})"
    if not rescale:
        raise InputError(
            f"coupling gain {coupling:g} makes the grid unstable (spectral radius {radius:.4f} >= 1); "
            "lower --coupling or ask for --rescale-coupling"
        )
    lo, hi = 0.0, 1.0  # scale factors: lo is stable, hi is not
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if radius_at(coupling * mid) <= max_radius:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-3:
            break
    new = coupling * lo
    radius_new = radius_at(new)
    note = f"rescaled coupling {coupling:g} -> {new:.4g} (spectral radius {radius:.4f} -> {radius_new:.4f})"
    warnings.warn(note, stacklevel=3)
    return new, radius_new, note


_BOUND_MARGIN = 1e-9
"""Added to the certified bound: covers the rounding of its few thousand floating-point operations."""


def radius_bound(cell_A: np.ndarray, cell_B: np.ndarray, cell_C: np.ndarray, W: sp.spmatrix,
                 iterations: int = 60) -> float:
    """A certified upper bound on the spectral radius of ``A_blk + B_blk W C_blk``, in about a millisecond.

    For first-order SISO cells (n = 1: the ``first-order`` and ``gain`` families) the coupled matrix is
    ``Abar = diag(a) + diag(b) W diag(c)`` and, for every positive vector v (Collatz-Wielandt, with
    ``rho(Abar) <= rho(|Abar|)``),

        rho(Abar) <= rho(|Abar|) <= max_k (|Abar| v)_k / v_k.

    ``v`` starts at ones (the Gershgorin row bound) and is improved by ``iterations`` power steps on
    ``|Abar|``; the smallest bound is kept and ``_BOUND_MARGIN`` added for rounding. On the default
    couplings it is within 1e-2 of the radius (diffusion: within 1e-3) and far below 1, so no eigenvalue
    solve is needed to know the grid is stable.

    Returns ``inf`` (inconclusive: compute the radius exactly, ``spectral_radius``) for cells of higher
    order: there a norm bound cannot see that diffusion coupling damps (its small-gain bound exceeds 1
    for second-order cells at the default coupling), so the exact solve is the faster way.
    """
    A, B, C = (np.asarray(m, dtype=float) for m in (cell_A, cell_B, cell_C))
    K = A.shape[0]
    if A.shape[1:] != (1, 1) or B.shape[1:] != (1, 1) or C.shape[1:] != (1, 1) or W.shape != (K, K):
        return float("inf")
    b, c = B[:, 0, 0], C[:, 0, 0]
    off = sp.csr_matrix(W).tocoo()  # duplicates summed, as in Abar
    keep = off.row != off.col
    rows, cols = off.row[keep], off.col[keep]
    diag = np.abs(A[:, 0, 0] + sp.csr_matrix(W).diagonal() * b * c)
    absA = sp.csr_matrix((np.concatenate([np.abs(b[rows] * off.data[keep] * c[cols]), diag]),
                          (np.concatenate([rows, np.arange(K)]), np.concatenate([cols, np.arange(K)]))),
                         shape=(K, K))  # |Abar|
    v = np.ones(K)
    best = float("inf")
    for _ in range(iterations + 1):
        Av = absA @ v
        best = min(best, float(np.max(Av / v)))
        s = Av.max()
        if not s > 0:  # |Abar| = 0
            return _BOUND_MARGIN
        v = Av / s + 1e-12  # stays positive (Collatz-Wielandt needs v > 0)
    return best + _BOUND_MARGIN
