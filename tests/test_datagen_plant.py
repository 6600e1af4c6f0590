"""The fast sparse simulator against python-control, coupling patterns, stability handling."""

import control
import numpy as np
import pytest
import scipy.sparse as sp

from datagen import InputError, make_plant
from datagen.topology import laplacian

TOPOLOGIES = ["mimo", "independent", "diffusion", "random"]
FAMILIES = ["first-order", "gain", "second-order"]


def _fast_rollout(plant, x0, a):
    """Outputs s_0..s_{T-1} and states x_0..x_{T-1} of the batched simulator for one run, (T, N²), (T, n_x)."""
    xs, ss, x = [x0], [plant.output(x0)], x0
    for t in range(a.shape[0] - 1):
        x, s = plant.step(x, a[t][None])
        xs.append(x)
        ss.append(s)
    return np.concatenate(ss).reshape(a.shape[0], -1), np.concatenate(xs)


@pytest.mark.parametrize("N", [4, 8])
@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("topology", TOPOLOGIES)
def test_fast_simulator_equals_forced_response(topology, family, N):
    plant = make_plant(topology, N, family, rng=10 * N + FAMILIES.index(family))
    rng = np.random.default_rng(1)
    T = 25
    x0 = plant.reset(1, rng)
    a = rng.uniform(-1, 1, (T, N, N))
    S, X = _fast_rollout(plant, x0, a)
    ref = control.forced_response(plant.to_control(), np.arange(T) * plant.dt, a.reshape(T, -1).T, x0[0],
                                  return_states=True)
    assert np.abs(S).max() > 0.05  # the runs actually move
    np.testing.assert_allclose(S, ref.outputs.T, rtol=1e-9, atol=1e-9 * np.abs(S).max())
    np.testing.assert_allclose(X, ref.states.T, rtol=1e-9, atol=1e-9 * np.abs(X).max())


@pytest.mark.parametrize("topology,block,boundary", [("diffusion", 2, "zero-flux"), ("random", 2, "periodic"),
                                                     ("independent", 4, "periodic"), ("mimo", 2, "periodic")])
def test_subsystem_blocks_match_forced_response(topology, block, boundary):
    N, T = 8, 20
    plant = make_plant(topology, N, "second-order", block=block, boundary=boundary, rng=3)
    assert plant.K == (1 if topology == "mimo" else (N // block) ** 2)
    rng = np.random.default_rng(2)
    x0 = plant.reset(1, rng, state_block=2)
    a = rng.uniform(-1, 1, (T, N, N))
    S, _ = _fast_rollout(plant, x0, a)
    ref = control.forced_response(plant.to_control(), np.arange(T) * plant.dt, a.reshape(T, -1).T, x0[0])
    np.testing.assert_allclose(S, ref.outputs.T, rtol=1e-9, atol=1e-9 * np.abs(S).max())
    # a subsystem's output fills its b x b patch
    s = S.reshape(T, N, N)
    if topology != "mimo":
        patch = s[:, :block, :block]
        assert np.allclose(patch, patch[:, :1, :1])


def test_batch_step_is_runwise():
    plant = make_plant("diffusion", 8, "first-order", rng=0)
    rng = np.random.default_rng(0)
    x, a = plant.reset(5, rng), rng.uniform(-1, 1, (5, 8, 8))
    xb, sb = plant.step(x, a)
    for i in range(5):
        xi, si = plant.step(x[i:i + 1], a[i:i + 1])
        np.testing.assert_allclose(xb[i:i + 1], xi, rtol=1e-12)
        np.testing.assert_allclose(sb[i:i + 1], si, rtol=1e-12)
    assert xb.shape == (5, plant.n_x) and sb.shape == (5, 8, 8)


@pytest.mark.parametrize("boundary", ["periodic", "zero-flux"])
def test_w_patterns(boundary):
    N = 8
    assert make_plant("independent", N, rng=0).W.nnz == 0
    assert make_plant("mimo", N, rng=0).W.nnz == 0
    W = make_plant("diffusion", N, boundary=boundary, coupling=0.2, rng=0).W.toarray()
    r, c = np.divmod(np.arange(N * N), N)
    dist = np.abs(r[:, None] - r[None, :]) + np.abs(c[:, None] - c[None, :])
    if boundary == "periodic":
        dr = np.minimum(np.abs(r[:, None] - r[None, :]), N - np.abs(r[:, None] - r[None, :]))
        dc = np.minimum(np.abs(c[:, None] - c[None, :]), N - np.abs(c[:, None] - c[None, :]))
        dist = dr + dc
    off = ~np.eye(N * N, dtype=bool)
    assert np.array_equal(W[off] != 0, (dist == 1)[off])  # off-diagonal: exactly the 4 neighbours
    np.testing.assert_allclose(W[dist == 1], 0.2)
    np.testing.assert_allclose(W.sum(axis=1), 0, atol=1e-12)  # Laplacian rows sum to zero
    degree = -np.diag(W) / 0.2
    assert degree.max() == 4 and degree.min() == (4 if boundary == "periodic" else 2)
    Wr = make_plant("random", N, coupling=0.3, rng=1).W.toarray()
    assert np.all(np.diag(Wr) == 0)  # no self-links
    assert np.all((Wr != 0).sum(axis=1) == 1) and np.all((Wr != 0).sum(axis=0) == 1)  # a permutation
    np.testing.assert_allclose(np.abs(Wr[Wr != 0]), 0.3)


def test_laplacian_small_periodic():
    L = laplacian(2, "periodic").toarray()  # on a 2x2 torus each neighbour counts twice
    np.testing.assert_allclose(L, [[-4, 2, 2, 0], [2, -4, 0, 2], [2, 0, -4, 2], [0, 2, 2, -4]])


def test_unstable_coupling_refused_or_rescaled():
    with pytest.raises(InputError, match=r"spectral radius \d+\.\d+ >= 1"):
        make_plant("random", 8, "first-order", coupling=5.0, rng=0)
    with pytest.warns(UserWarning, match="rescaled coupling 5 ->"):
        plant = make_plant("random", 8, "first-order", coupling=5.0, rescale_coupling=True, rng=0)
    assert plant.radius <= 0.99 and 0 < plant.coupling < 5.0
    assert "rescaled" in plant.stability
    dense = np.abs(np.linalg.eigvals(plant.Abar.toarray())).max()
    assert dense == pytest.approx(plant.radius, rel=1e-8)


@pytest.mark.parametrize("kwargs,msg", [
    (dict(topology="ring", N=4), "unknown topology 'ring'"),
    (dict(topology="independent", N=4, family="third-order"), "unknown cell family"),
    (dict(topology="independent", N=1), "grid size must be an integer >= 2"),
    (dict(topology="independent", N=8, block=3), "subsystem block size 3 must be a power of two"),
    (dict(topology="independent", N=12, block=8), "subsystem block size 8 must be a power of two dividing"),
])
def test_bad_plant_input(kwargs, msg):
    with pytest.raises(InputError, match=msg):
        make_plant(**kwargs)


def test_same_seed_same_plant_and_sparse_csr():
    p1, p2 = make_plant("random", 8, "gain", rng=5), make_plant("random", 8, "gain", rng=5)
    assert (p1.Abar != p2.Abar).nnz == 0 and np.array_equal(p1.cell_B, p2.cell_B)
    assert all(isinstance(m, sp.csr_matrix) for m in (p1.Abar, p1.Bbar, p1.Cbar))
    # the gain family's field is smooth in space: neighbours differ far less than random pairs
    g = (p1.cell_C[:, 0, 0] * p1.cell_B[:, 0, 0] / (1 - p1.cell_A[:, 0, 0])).reshape(8, 8)
    assert np.abs(np.diff(g, axis=1)).mean() < 0.5 * np.abs(g.ravel()[:, None] - g.ravel()[None, :]).mean()


def test_mimo_zoh_equals_c2d_of_full_system():
    """cells.mimo_system discretises (A, I, C) and applies the ZOH integral to B; same as c2d of (A, B, C)."""
    import control

    from datagen.cells import mimo_system

    sys_d = mimo_system("second-order", 16, 8, 0.1, np.random.default_rng(0))
    rng = np.random.default_rng(0)  # replay the draws of mimo_system to rebuild the continuous system
    z, w = rng.uniform(0.3, 1.2, 4), rng.uniform(1.0, 5.0, 4)
    Lam = np.zeros((8, 8))
    for i in range(4):
        Lam[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[0.0, w[i]], [-w[i], -2.0 * z[i] * w[i]]]
    V, _ = np.linalg.qr(rng.standard_normal((8, 8)))
    A, B = V @ Lam @ V.T, rng.standard_normal((8, 16))
    ref = control.c2d(control.ss(A, B, np.eye(8), np.zeros((8, 16))), 0.1, method="zoh")
    np.testing.assert_allclose(sys_d.A, ref.A, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(sys_d.B, ref.B, rtol=1e-10, atol=1e-13)
    assert sys_d.dt == 0.1 and not np.any(sys_d.D)


@pytest.mark.parametrize("family", FAMILIES)
def test_vectorised_cells_equal_per_cell_c2d(family):
    """cell_matrices (closed form / one batched expm) = python-control's c2d of every cell, to 1e-12."""
    from datagen.cells import cell_matrices, reference_cell_systems, stack_cells

    fast = cell_matrices(family, 64, 0.1, np.random.default_rng(7))
    ref = stack_cells(reference_cell_systems(family, 64, 0.1, np.random.default_rng(7)))
    for ours, theirs in zip(fast, ref):
        assert ours.shape == theirs.shape
        np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-12)
    assert np.abs(np.linalg.eigvals(fast[0])).max() < 1  # stable cells


def test_batched_zoh_of_any_stacked_systems_equals_c2d():
    """cells.zoh works for any stack of continuous (A, B) (e.g. a new cell family), orders and inputs > 1."""
    from datagen.cells import zoh

    rng = np.random.default_rng(3)
    A = rng.standard_normal((5, 3, 3)) - 2 * np.eye(3)
    B = rng.standard_normal((5, 3, 2))
    Ad, Bd = zoh(A, B, 0.05)
    for k in range(5):
        ref = control.c2d(control.ss(A[k], B[k], np.eye(3), np.zeros((3, 2))), 0.05, method="zoh")
        np.testing.assert_allclose(Ad[k], ref.A, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Bd[k], ref.B, rtol=0, atol=1e-12)


def test_plant_systems_are_its_cell_matrices():
    """Plant.systems (built on first use) holds the same discrete cells as the stacked arrays."""
    plant = make_plant("diffusion", 4, "second-order", rng=2)
    assert len(plant.systems) == plant.K == 16
    np.testing.assert_array_equal(plant.systems[5].A, plant.cell_A[5])
    np.testing.assert_array_equal(plant.systems[5].B, plant.cell_B[5])
    assert plant.systems[5].dt == plant.dt


def _exact_path(topology, N, family, **kw):
    """make_plant with the certified bound switched off: the exact-eigenvalue decision of before."""
    import datagen.plant as plant_mod

    saved = plant_mod.radius_bound
    plant_mod.radius_bound = lambda *a, **k: float("inf")
    try:
        return make_plant(topology, N, family, **kw)
    finally:
        plant_mod.radius_bound = saved


@pytest.mark.parametrize("topology,N,family,kw", [
    ("diffusion", 8, "first-order", {}), ("diffusion", 16, "gain", {"boundary": "zero-flux"}),
    ("random", 8, "gain", {}), ("random", 16, "first-order", {"block": 2}), ("diffusion", 8, "second-order", {}),
    ("random", 4, "first-order", {"coupling": 0.9}), ("diffusion", 4, "first-order", {"coupling": -0.05}),
])
def test_certified_bound_gives_the_same_plant(topology, N, family, kw):
    """Where the bound decides, the plant is bitwise the one the exact check builds, and the bound holds."""
    fast, exact = make_plant(topology, N, family, rng=3, **kw), _exact_path(topology, N, family, rng=3, **kw)
    for name in ("cell_A", "cell_B", "cell_C", "Abar", "Bbar", "Cbar"):
        a, b = getattr(fast, name), getattr(exact, name)
        a, b = (a.toarray(), b.toarray()) if sp.issparse(a) else (a, b)
        assert np.array_equal(a, b), name
    assert fast.coupling == exact.coupling
    dense = np.abs(np.linalg.eigvals(fast.Abar.toarray())).max()
    assert fast.radius == exact.radius and dense == pytest.approx(fast.radius, abs=1e-10)
    assert dense <= fast.radius_bound < 1.0
    if family != "second-order" and "coupling" not in kw:  # default couplings of first-order cells: certified
        assert "certified bound" in fast.stability and fast.built_radius is None
        assert fast.radius_bound - dense < 0.02  # tight enough to be useful
    elif "certified bound" not in fast.stability:  # higher-order cells, or near the limit: the exact radius
        assert fast.built_radius == fast.radius_bound == fast.radius


def test_bound_holds_on_random_matrices_and_defers_near_the_limit():
    from datagen.topology import radius_bound

    rng = np.random.default_rng(0)
    for _ in range(40):  # random scalar cells and random sparse couplings of both signs
        K = 36
        a, b, c = rng.uniform(-1, 1, K), rng.uniform(-1, 1, K), rng.uniform(-2, 2, K)
        W = sp.random(K, K, density=0.1, random_state=rng, data_rvs=lambda n: rng.uniform(-1, 1, n))
        Abar = np.diag(a) + np.diag(b) @ W.toarray() @ np.diag(c)
        rho = np.abs(np.linalg.eigvals(Abar)).max()
        assert radius_bound(a.reshape(K, 1, 1), b.reshape(K, 1, 1), c.reshape(K, 1, 1), W) >= rho
    # a coupling the exact check accepts but the bound cannot certify is still accepted (by the exact path)
    plant = make_plant("random", 4, "first-order", coupling=0.9, rng=3)  # radius 0.988
    assert plant.radius < 1.0 and plant.built_radius == plant.radius and "certified" not in plant.stability
