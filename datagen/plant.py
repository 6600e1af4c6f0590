"""The plant: an N×N grid of coupled discrete LTI subsystems and its fast batched simulator (DESIGN §2-§4).

Subsystem k (of K) drives a ``b × b`` patch of the grid (b the subsystem block). Its input is the mean
action over its patch plus the coupling, ``u = M a + W y``; its output fills its patch, ``s = F y``.
With the stacked cell matrices ``A_blk, B_blk, C_blk`` (block diagonal) the closed grid is

    x_{t+1} = Abar x_t + Bbar a_t,      s_t = Cbar x_t,
    Abar = A_blk + B_blk W C_blk,       Bbar = B_blk M,       Cbar = F C_blk,

assembled with ``scipy.sparse`` (CSR). ``Plant.step`` advances a whole batch of runs with a few sparse
products; ``Plant.to_control`` builds the same grid with python-control's ``interconnect`` (the
reference; slow for large N). States are ordered cell by cell (cell k's n states together), as in
``interconnect``.

Example::

    plant = make_plant("diffusion", 8, "first-order", rng=0)
    x = plant.reset(16, rng=1)                 # (16, 64)
    x, s = plant.step(x, np.zeros((16, 8, 8)))  # s (16, 8, 8)
"""

from __future__ import annotations

from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .cells import FAMILIES, cell_matrices, mimo_matrices, stack_cells
from .errors import InputError
from .threads import one_blas_thread
from .topology import (BOUNDARIES, DEFAULT_COUPLING, TOPOLOGIES, coupling_matrix, radius_bound, spectral_radius,
                       stabilise)

if TYPE_CHECKING:
    import control  # imported lazily (slow import); see datagen.cells

__all__ = ["Plant", "make_plant", "check_block", "patch_matrices", "assemble"]


def check_block(block: int, N: int, what: str = "block") -> int:
    """Return ``block`` if it is a power of two dividing N, else raise ``InputError`` naming it."""
    b = int(block)
    if b != block or b < 1 or (b & (b - 1)) != 0 or N % b != 0:
        raise InputError(f"{what} size {block} must be a power of two dividing the grid size {N}")
    return b


def patch_matrices(N: int, b: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Patch mean ``M`` ((N/b)², N²) and patch fill ``F`` (N², (N/b)²) of a grid with b × b patches.

    Grid cell k (row ``k // N``, column ``k % N``) belongs to patch ``(row // b) * (N // b) + col // b``.
    """
    side = N // b
    k = np.arange(N * N)
    patch = (k // N // b) * side + (k % N) // b
    F = sp.csr_matrix((np.ones(N * N), (k, patch)), shape=(N * N, side * side))
    M = sp.csr_matrix((np.full(N * N, 1.0 / (b * b)), (patch, k)), shape=(side * side, N * N))
    return M, F


def _block_diag(blocks: np.ndarray) -> sp.csr_matrix:
    """Block-diagonal CSR matrix of a (K, r, c) stack, built from indices (no Python loop over K)."""
    K, r, c = blocks.shape
    kk, ii, jj = np.meshgrid(np.arange(K), np.arange(r), np.arange(c), indexing="ij")
    return sp.csr_matrix((blocks.ravel(), ((kk * r + ii).ravel(), (kk * c + jj).ravel())), shape=(K * r, K * c))


def assemble(
    cell_A: np.ndarray, cell_B: np.ndarray, cell_C: np.ndarray, W: sp.spmatrix, N: int, b: int
) -> tuple[sp.csr_matrix, sp.csr_matrix, sp.csr_matrix]:
    """Closed-grid matrices from stacked cells and coupling.

    Parameters
    ----------
    cell_A (K, n, n), cell_B (K, n, m), cell_C (K, q, n) : discrete cell matrices (D = 0).
    W : (K·m, K·q) sparse coupling, ``u = M a + W y``.
    N, b : grid size and subsystem block; ``K·m = K·q = (N/b)²``.

    Returns
    -------
    Abar (n_x, n_x), Bbar (n_x, N²), Cbar (N², n_x) : CSR, ``n_x = K·n``.
    """
    A_blk, B_blk, C_blk = _block_diag(cell_A), _block_diag(cell_B), _block_diag(cell_C)
    M, F = patch_matrices(N, b)
    Abar = (A_blk + B_blk @ sp.csr_matrix(W) @ C_blk).tocsr()
    return Abar, (B_blk @ M).tocsr(), (F @ C_blk).tocsr()


class Plant:
    """An N×N grid of coupled discrete LTI subsystems (build it with ``make_plant``).

    Attributes
    ----------
    N, topology, family, dt, block : grid size, topology, cell family, sampling time, subsystem block.
    cell_A (K, n, n), cell_B (K, n, m), cell_C (K, q, n), cell_D (K, q, m) : discrete cell matrices.
    W : (K·m, K·q) CSR, ``u = M a + W y`` on stacked cell inputs/outputs.
    Abar (n_x, n_x), Bbar (n_x, N²), Cbar (N², n_x) : CSR closed-grid matrices.
    ops : (Abar, Bbar, Cbar) as used by ``step``: each the CSR matrix, or a dense array when over 25% full.
    n_x : int, total state size ``K·n``.
    coupling, boundary : coupling gain used and diffusion boundary.
    radius : spectral radius of ``Abar`` (computed on first use when the build only needed a bound).
    radius_bound : a certified upper bound on ``radius`` that decided stability (``radius`` itself where the
        build computed it exactly); ``stability`` says which, and whether the coupling was rescaled.
    built_radius : ``radius`` where the build computed (or was given) it, else None (what files store).
    systems : list of the K discrete python-control cell systems (built on first use from the cell matrices).

    The cells are given either as ``cells=(A, B, C, D)``, stacked discrete matrices (what ``make_plant``
    passes), or as ``systems=``, a list of discrete python-control systems of one size.
    """

    def __init__(self, *, N, topology, family, dt, block, W, cells=None, systems=None, coupling=0.0,
                 boundary="periodic", radius=None, radius_bound=None, stability=""):
        self.N, self.topology, self.family, self.dt, self.block = int(N), topology, family, float(dt), int(block)
        if (cells is None) == (systems is None):
            raise TypeError("give exactly one of cells=(A, B, C, D) or systems=[...]")
        if systems is not None:
            self.__dict__["systems"] = list(systems)  # the cached_property's slot
            cells = stack_cells(self.systems)
        self.cell_A, self.cell_B, self.cell_C, self.cell_D = (np.asarray(m, dtype=float) for m in cells)
        assert np.all(self.cell_D == 0), "subsystems must be strictly proper"
        self.W = sp.csr_matrix(W)
        self.coupling, self.boundary = float(coupling), boundary
        self.Abar, self.Bbar, self.Cbar = assemble(self.cell_A, self.cell_B, self.cell_C, self.W, self.N, self.block)
        self.n_x = self.Abar.shape[0]
        # operators of step(): CSR, or a dense array where a matrix is dense anyway (mimo), since BLAS beats
        # sparse products there
        self.ops = tuple(m.toarray() if m.nnz > 0.25 * m.shape[0] * m.shape[1] else m
                         for m in (self.Abar, self.Bbar, self.Cbar))
        if radius is not None:
            self.__dict__["radius"] = float(radius)  # the cached_property's slot
        elif radius_bound is None or not stability:  # nothing certified given: compute it now, as before
            self.__dict__["radius"] = spectral_radius(self.Abar)
        self.built_radius = self.__dict__.get("radius")  # what the build knew exactly (None: a bound only)
        self.radius_bound = float(self.radius if radius_bound is None else radius_bound)
        self.stability = stability or f"spectral radius {self.radius:.4f}"

    def __repr__(self) -> str:
        return (f"Plant(topology={self.topology!r}, family={self.family!r}, N={self.N}, block={self.block}, "
                f"K={self.K}, n_x={self.n_x}, dt={self.dt}, coupling={self.coupling:g}, radius={self.radius:.4f})")

    @cached_property
    def radius(self) -> float:
        """Spectral radius of ``Abar`` (exact eigenvalue solve, on first use where the build had a bound)."""
        return spectral_radius(self.Abar)

    @cached_property
    def systems(self) -> list["control.StateSpace"]:
        """The K discrete cells as python-control systems (D = 0), in cell order."""
        import control

        return [control.ss(self.cell_A[k], self.cell_B[k], self.cell_C[k], self.cell_D[k], self.dt)
                for k in range(self.K)]

    @property
    def K(self) -> int:
        """Number of subsystems."""
        return self.cell_A.shape[0]

    @cached_property
    def _steady_lu(self):
        return spla.splu((sp.identity(self.n_x, format="csc") - self.Abar).tocsc())

    def steady_state(self, a: np.ndarray) -> np.ndarray:
        """States at rest under constant actions: ``x = (I - Abar)^-1 Bbar a``; a (B, N, N) -> (B, n_x)."""
        a = np.asarray(a, dtype=float).reshape(-1, self.N * self.N)
        return np.ascontiguousarray(self._steady_lu.solve(np.asarray(self.Bbar @ a.T)).T)

    def initial_actions(self, batch: int, rng=None, state_block: int = 1) -> np.ndarray:
        """The constant action fields ``reset`` starts runs at rest under, (batch, N, N) float64.

        Uniform in [-1, 1], drawn on the coarse ``(N/state_block)²`` grid and repeated over blocks.
        """
        sb = check_block(state_block, self.N, "state block")
        rng = np.random.default_rng(rng)
        side = self.N // sb
        coarse = rng.uniform(-1.0, 1.0, (batch, side, side))
        return np.repeat(np.repeat(coarse, sb, axis=1), sb, axis=2)

    def reset(self, batch: int, rng=None, state_block: int = 1) -> np.ndarray:
        """Initial states of ``batch`` runs, (batch, n_x) float64.

        Each run starts at rest at the steady state of a constant random action field
        (``initial_actions``: uniform in [-1, 1] on the ``(N/state_block)²`` grid, the state division of
        DESIGN §2). So ``s_0`` lies within the reachable range and is consistent with the coupling.
        """
        return self.steady_state(self.initial_actions(batch, rng, state_block))

    def output(self, x: np.ndarray) -> np.ndarray:
        """Grid outputs ``s = Cbar x``; x (B, n_x) -> (B, N, N)."""
        x = np.asarray(x, dtype=float)
        return np.asarray(self.ops[2] @ x.T).T.reshape(x.shape[0], self.N, self.N)

    def step(self, x: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step of every run: ``x' = Abar x + Bbar a``, ``s' = Cbar x'``.

        Parameters
        ----------
        x : (B, n_x) float64 states at t.
        a : (B, N, N) actions at t (the caller keeps them in [-1, 1]).

        Returns
        -------
        x_next : (B, n_x) float64, s_next : (B, N, N) float64.
        """
        x = np.asarray(x, dtype=float)
        a = np.asarray(a, dtype=float).reshape(x.shape[0], self.N * self.N)
        A, B, _ = self.ops
        x_next = np.ascontiguousarray((A @ x.T + B @ a.T).T)
        return x_next, self.output(x_next)

    def to_control(self) -> "control.InterconnectedSystem":
        """The same grid as a python-control system built with ``control.interconnect``.

        Cells are the discrete ``systems`` (inputs ``u[i]``, outputs ``y[i]`` on the stacked indices); a
        static block (no states) maps ``[a; y]`` to ``[u; s]`` with ``u = M a + W y`` and ``s = F y``. The
        result has inputs ``a[0..N²-1]``, outputs ``s[0..N²-1]`` and the same state order as ``Abar``.
        Slow for large N (python-control's ``interconnect`` scales badly with the number of signals).
        """
        import control

        NN, m, q = self.N * self.N, self.cell_B.shape[2], self.cell_C.shape[1]
        named = [
            control.ss(sys.A, sys.B, sys.C, sys.D, self.dt, name=f"cell{k}",
                       inputs=[f"u[{k * m + i}]" for i in range(m)], outputs=[f"y[{k * q + i}]" for i in range(q)])
            for k, sys in enumerate(self.systems)
        ]
        M, F = patch_matrices(self.N, self.block)
        nu, ny = M.shape[0], F.shape[1]
        D = np.block([[M.toarray(), self.W.toarray()], [np.zeros((NN, NN)), F.toarray()]])
        grid = control.ss(np.zeros((0, 0)), np.zeros((0, NN + ny)), np.zeros((nu + NN, 0)), D, self.dt, name="grid",
                          inputs=[f"a[{i}]" for i in range(NN)] + [f"y[{i}]" for i in range(ny)],
                          outputs=[f"u[{i}]" for i in range(nu)] + [f"s[{i}]" for i in range(NN)])
        return control.interconnect(named + [grid], inplist=[f"a[{i}]" for i in range(NN)],
                                    outlist=[f"s[{i}]" for i in range(NN)], name=f"{self.topology}-grid")


@one_blas_thread()
def make_plant(
    topology: str,
    N: int,
    family: str = "first-order",
    *,
    block: int = 1,
    dt: float = 0.1,
    coupling: float | None = None,
    boundary: str = "periodic",
    rescale_coupling: bool = False,
    mimo_states: int | None = None,
    cell_options=None,
    rng=None,
) -> Plant:
    """Build a random stable N×N grid plant.

    Parameters
    ----------
    topology : {"mimo", "independent", "diffusion", "random"}
    N : int >= 2
        Grid side; the grid has N² actions and N² outputs.
    family : {"first-order", "gain", "second-order"}
        Cell family (for ``mimo``: real poles, all poles at 1 rad/s, or lightly damped pairs).
    block : int
        Subsystem block b, a power of two dividing N: each subsystem drives a b × b patch.
    dt : float
        Sampling time of the ZOH discretisation, seconds.
    coupling : float, optional
        Coupling gain (``DEFAULT_COUPLING[topology]`` when None).
    boundary : {"periodic", "zero-flux"}
        Boundary of the ``diffusion`` Laplacian.
    rescale_coupling : bool
        If the coupled grid is unstable, scale the coupling down (with a warning) instead of raising.
    mimo_states : int, optional
        State size of the ``mimo`` system (default ``min(4 N, (N/b)²)``, even).
    cell_options : dict or RandomCellOptions, optional
        Options of the ``random`` family (``datagen.random_cells.RandomCellOptions``: max_order, gain_range,
        sign, feedthrough); refused for other families.
    rng : int, numpy.random.Generator or None
        Seed or generator for every random draw.

    Returns
    -------
    Plant

    The build runs with one BLAS thread (``datagen.threads.one_blas_thread``): its matrices are small or
    sparse, and a default BLAS pool only adds hand-offs (seconds instead of ~0.1 s at N = 32 on 2 busy cores).
    Stability of a coupled grid is decided by a certified bound where it is conclusive
    (``datagen.topology.radius_bound``: first-order cells, ~1 ms), else by the exact spectral radius (ARPACK,
    ~0.1 s at N = 32); ``Plant.radius`` is then computed on first use. Either way the plant is the same.

    Raises
    ------
    InputError
        Unknown topology, family or boundary; N < 2; bad block; unstable coupling without rescaling.
    """
    if topology not in TOPOLOGIES:
        raise InputError(f"unknown topology {topology!r}; choose one of {', '.join(TOPOLOGIES)}")
    if family not in FAMILIES:
        raise InputError(f"unknown cell family {family!r}; choose one of {', '.join(FAMILIES)}")
    if boundary not in BOUNDARIES:
        raise InputError(f"unknown boundary {boundary!r}; choose one of {', '.join(BOUNDARIES)}")
    if int(N) != N or N < 2:
        raise InputError(f"grid size must be an integer >= 2, got {N}")
    if not dt > 0:
        raise InputError(f"sampling time dt must be > 0, got {dt}")
    N = int(N)
    b = check_block(block, N, "subsystem block")
    rng = np.random.default_rng(rng)
    side = N // b
    coupling = DEFAULT_COUPLING[topology] if coupling is None else float(coupling)
    if family == "random" and topology == "mimo":
        raise InputError("the random cell family is SISO; use it with the independent, diffusion or random topology")
    if topology == "mimo":
        n_states = mimo_states or max(2, min(4 * N, side * side) // 2 * 2)
        cells = mimo_matrices(family, side * side, int(n_states), dt, rng)
        W = coupling_matrix("mimo", 1, 0.0, rng, n_io=side * side)
        radius = float(np.abs(np.linalg.eigvals(cells[0][0])).max())  # stable by construction
        return Plant(N=N, topology=topology, family=family, dt=dt, block=b, cells=cells, W=W, radius=radius,
                     stability=f"stable (spectral radius {radius:.4f})")
    cells = cell_matrices(family, side * side, dt, rng, cell_options)
    W_unit = coupling_matrix(topology, side, 1.0, rng, boundary=boundary)
    cell_A, cell_B, cell_C, _ = cells
    bound = None
    if topology == "independent":
        radius = float(np.abs(np.linalg.eigvals(cell_A)).max())  # block diagonal: exact per cell
        used, note = 0.0, f"stable (spectral radius {radius:.4f})"
    else:
        bound = radius_bound(cell_A, cell_B, cell_C, coupling * W_unit)
        if bound < 1.0:  # certified stable: the same coupling (so the same plant) the exact check accepts
            used, radius, note = coupling, None, f"stable (spectral radius <= {bound:.4f}, certified bound)"
        else:  # inconclusive (higher-order cells, or near the limit): exact radius, refuse or rescale
            def radius_at(c: float) -> float:
                return spectral_radius(assemble(cell_A, cell_B, cell_C, c * W_unit, N, b)[0])

            used, radius, note = stabilise(radius_at, coupling, rescale=rescale_coupling)
            bound = None
    return Plant(N=N, topology=topology, family=family, dt=dt, block=b, cells=cells, W=used * W_unit,
                 coupling=used, boundary=boundary, radius=radius, radius_bound=bound, stability=note)
