"""LQR beyond the dense Riccati solve (issue 12, item 3): batched per-cell gains, the wide-B reduction of
``mimo``, and the decoupled design of coupled grids (per-cell LQR, coupling cancelled as a measured
disturbance), checked against python-control's dense ``dlqr`` and against the dense whole-grid design."""

import control
import numpy as np
import pytest
from numpy.testing import assert_allclose

from datagen import make_plant
from datagen.plant import Plant
from eval.baselines import LQRController, ZeroController, _tracking_feedforward
from eval.closedloop import heldout_plants, run_closed_loop
from eval.lqr_large import batched_dlqr, decoupled_act, decoupled_design, dlqr_wide, feedforward_wide


@pytest.mark.parametrize("family", ["second-order", "first-order"])
def test_batched_dlqr_equals_python_control_per_cell(family):
    plant = make_plant("independent", 4, family, rng=3)
    A, B, C = plant.cell_A, plant.cell_B, plant.cell_C
    n = A.shape[1]
    Q = np.swapaxes(C, 1, 2) @ C / 0.7**2 + 1e-6 * np.eye(n)
    R = np.full((A.shape[0], 1, 1), 1e-3)
    K, P = batched_dlqr(A, B, Q, R)
    for k in range(A.shape[0]):
        Kc, Pc, _ = control.dlqr(A[k], B[k], Q[k], R[k])
        assert_allclose(K[k], Kc, rtol=1e-9, atol=1e-9)
        assert_allclose(P[k], Pc, rtol=1e-9, atol=1e-9)


def test_wide_b_reduction_equals_dense_dlqr_on_mimo():
    plant = make_plant("mimo", 4, "second-order", rng=1, mimo_states=6)  # 16 inputs, 6 states
    A, B, C = (m.toarray() for m in (plant.Abar, plant.Bbar, plant.Cbar))
    assert B.shape[1] > A.shape[0]
    Q = C.T @ C + 1e-6 * np.eye(A.shape[0])
    K_dense = np.asarray(control.dlqr(A, B, Q, 0.01 * np.eye(B.shape[1]))[0])
    assert_allclose(dlqr_wide(A, B, Q, 0.01), K_dense, rtol=1e-8, atol=1e-10)
    for got, want in zip(feedforward_wide(A, B, C), _tracking_feedforward(A, B, C)):
        assert_allclose(got, want, rtol=1e-8, atol=1e-10)


def test_decoupled_lqr_makes_a_coupled_grid_behave_like_uncoupled_cells():
    """Before clipping, cancelling W y leaves each cell as if alone under its own LQR (to 1e-9)."""
    coupled = make_plant("diffusion", 4, "second-order", rng=7)
    alone = Plant(N=4, topology="independent", family="second-order", dt=coupled.dt, block=1,
                  systems=coupled.systems, W=np.zeros((16, 16)))
    reach = np.ones(16)
    d_c = decoupled_design(coupled, 0.5, reach)
    d_a = decoupled_design(alone, 0.5, reach, cancel_coupling=False)
    assert d_c["kind"] == "decoupled" and d_a["kind"] == "cell"
    assert_allclose(d_c["Kx"], d_a["Kx"], rtol=0, atol=0)
    rng = np.random.default_rng(0)
    x_c = x_a = rng.normal(0, 0.1, (3, coupled.n_x))
    r = rng.normal(0, 0.2, (3, 16))
    for _ in range(20):
        a_c = decoupled_act(d_c, x_c, r)
        # the per-cell law of the uncoupled grid, written out
        u = d_a["Kr"] * r - np.einsum("kn,bkn->bk", d_a["Kx"], x_a.reshape(3, 16, -1))
        x_c, s_c = coupled.step(x_c, a_c.reshape(3, 4, 4))
        x_a, s_a = alone.step(x_a, u.reshape(3, 4, 4))
        assert_allclose(s_c, s_a, rtol=1e-9, atol=1e-12)
    assert np.abs(a_c - u).max() > 1e-3  # the coupling was really cancelled, not zero


def test_decoupled_lqr_tracks_about_as_well_as_the_dense_design():
    """On an 8x8 diffusion grid (64 states) both designs run; the decoupled one is close in band reward."""
    plants = heldout_plants("diffusion", 8, "gain", n=1, seed=0)
    scores = {}
    for name, ctl in {"dense": LQRController(1e-3), "decoupled": LQRController(1e-3, max_states=0),
                      "zero": ZeroController()}.items():
        scores[name] = run_closed_loop(ctl, plants, "constant", episodes=8, T=30, seed=0).median_band_reward
    assert LQRController(1e-3, max_states=0).for_plant(plants[0])._design["kind"] == "decoupled"
    assert abs(scores["decoupled"] - scores["dense"]) < 0.05, scores
    assert scores["decoupled"] > scores["zero"] + 0.3, scores


def test_lqr_designs_a_32x32_diffusion_grid():
    """1024 states: above max_states, so the decoupled design (the dense one refused this before)."""
    plant = make_plant("diffusion", 32, "gain", rng=0)
    ctl = LQRController(0.01).for_plant(plant)
    assert ctl._design["kind"] == "decoupled"
    x = plant.reset(2, rng=0)
    ctl.reset(2)
    ctl.observe(x)
    s = plant.output(x).astype(np.float32)
    a = ctl.act(s, np.zeros_like(s), s, np.zeros_like(s))
    assert a.shape == (2, 32, 32) and a.dtype == np.float32 and np.abs(a).max() <= 1
