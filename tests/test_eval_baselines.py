"""Baseline controllers: hand-made steps, and closed-loop claims a user would check (issue 5)."""

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from datagen import make_plant
from datagen.errors import InputError
from eval.baselines import (
    BangBangController,
    LQRController,
    OracleController,
    PIDController,
    RandomController,
    SetpointLead,
    ZeroController,
)
from eval.closedloop import heldout_plants, run_closed_loop
from eval.tuning import coordinate_search, tune


def _grid(v, n=2):
    return np.full((1, n, n), v, dtype=np.float32)


def test_zero_random_bang_bang_by_hand():
    s = np.array([[[0.0, 1.0], [-1.0, 0.5]]], dtype=np.float32)
    sp = np.array([[[0.5, 0.0], [-1.0, 1.0]]], dtype=np.float32)
    assert np.all(ZeroController().act(s, s, s, sp) == 0)
    bb = BangBangController(gain_sign=np.array([[1.0, 1.0], [1.0, -1.0]]))
    # errors +0.5, -1, 0, +0.5 ; the last cell has a negative gain
    assert_allclose(bb.act(s, s, s, sp), [[[1.0, -1.0], [0.0, -1.0]]])
    a1 = RandomController(3).act(s, s, np.zeros((64, 4, 4)), s)
    a2 = RandomController(3).act(s, s, np.zeros((64, 4, 4)), s)
    assert a1.dtype == np.float32 and np.array_equal(a1, a2)
    assert a1.min() >= -1 and a1.max() <= 1 and abs(a1.mean()) < 0.1 and a1.std() > 0.5


def test_pid_step_by_hand_and_anti_windup():
    pid = PIDController(kp=2.0, ki=0.5, kd=1.0, gain_sign=np.ones((2, 2)), reach=np.full((2, 2), 2.0))
    pid.reset(1)
    # e = (0.6 - 0.2)/2 = 0.2 ; I = 0.2 ; ds = (0.2 - 0)/2 = 0.1 -> u = 0.4 + 0.1 - 0.1 = 0.4
    a = pid.act(_grid(0.0), _grid(0.0), _grid(0.2), _grid(0.6))
    assert_allclose(a, 0.4, rtol=1e-6)
    # anti-windup: 50 saturated steps leave the integral where it was, so the output turns at once
    aw = PIDController(kp=1.0, ki=0.5, kd=0.0, gain_sign=np.ones((2, 2)), reach=np.ones((2, 2)))
    aw.reset(1)
    for _ in range(50):
        assert_allclose(aw.act(_grid(0.0), _grid(0.0), _grid(0.0), _grid(2.0)), 1.0)
    # e = -0.5 ; I = 0 - 0.5 -> u = -0.5 - 0.25
    assert_allclose(aw.act(_grid(0.0), _grid(0.0), _grid(0.5), _grid(0.0)), -0.75, rtol=1e-6)
    with pytest.raises(ValueError, match="for_plant"):
        PIDController().act(_grid(0.0), _grid(0.0), _grid(0.0), _grid(1.0))


def test_oracle_reaches_band_reward_one_on_a_fast_plant():
    # gain cells g/(s+1) sampled at dt = 5 s: one step covers 99% of the way, so every setpoint within
    # 0.9 * reach is one step away with |a| < 1 and the oracle is exact from t = 1 on
    plant = make_plant("independent", 4, "gain", dt=5.0, rng=11)
    for scenario in ("zero", "constant", "varying"):
        res = run_closed_loop(OracleController(), plant, scenario, episodes=6, T=20, seed=2)
        assert_allclose(res.band, 1.0)
        assert np.all(res.nrmse < 1e-6)


@pytest.fixture(scope="module")
def gain_plants():
    return heldout_plants("independent", 4, "gain", n=2, seed=0)


@pytest.fixture(scope="module")
def first_order_plants():
    return heldout_plants("independent", 4, "first-order", n=2, seed=0)


@pytest.mark.parametrize("scenario", ["constant", "varying"])
def test_pid_and_lqr_beat_zero_action(gain_plants, first_order_plants, scenario):
    for plants in (gain_plants, first_order_plants):
        zero = run_closed_loop(ZeroController(), plants, scenario, episodes=8, T=40, seed=1).median_band_reward
        pid = run_closed_loop(PIDController(4.0, 1.0, 0.0), plants, scenario, episodes=8, T=40, seed=1)
        lqr = run_closed_loop(LQRController(1e-4), plants, scenario, episodes=8, T=40, seed=1)
        oracle = run_closed_loop(OracleController(), plants, scenario, episodes=8, T=40, seed=1)
        assert zero < 0.4
        assert pid.median_band_reward > zero + 0.4
        assert lqr.median_band_reward > zero + 0.4
        # first-order cells: cheap LQR is the one-step deadbeat law, i.e. the oracle
        assert lqr.median_band_reward >= 0.95 * oracle.median_band_reward


def test_setpoint_lead_by_hand_and_passes_constant_setpoints_through():
    """The inner controller is asked for sp + lead (sp - previous sp); the first step of an episode and a
    constant setpoint pass unchanged; reset forgets; a lead outside [0, 2] is refused."""
    seen = []

    class Echo:
        def act(self, s_prev, a_prev, s, setpoint):
            seen.append(np.array(setpoint, dtype=np.float64))
            return np.zeros_like(s)

    lead = SetpointLead(Echo(), 0.5)
    s = _grid(0.0)
    for v in (0.2, 0.4, 0.4, 0.1):
        lead.act(s, s, s, _grid(v))
    assert_allclose([x[0, 0, 0] for x in seen], [0.2, 0.5, 0.4, -0.05], atol=1e-7)
    lead.reset(1)
    lead.act(s, s, s, _grid(0.3))
    assert_allclose(seen[-1], 0.3, atol=1e-7)
    assert not hasattr(lead, "for_plant") and not getattr(lead, "needs_state", False)
    with pytest.raises(InputError, match="lead"):
        SetpointLead(Echo(), 2.5)


def test_still_approach_asks_for_a_share_of_the_error_where_the_setpoint_is_still():
    """With ``approach`` k, a cell whose setpoint has not moved (and every cell at the first call) asks for
    s + k (sp - s); a moving cell gets the lead target; k outside (0, 1] is refused."""
    seen = []

    class Echo:
        def act(self, s_prev, a_prev, s, setpoint):
            seen.append(np.array(setpoint, dtype=np.float64))
            return np.zeros_like(s)

    ctl = SetpointLead(Echo(), 0.5, approach=0.8)
    s = np.array([[[0.0, 1.0]]], dtype=np.float32)
    ctl.act(s, s, s, np.array([[[1.0, 1.0]]], dtype=np.float32))  # first call: both still
    ctl.act(s, s, s, np.array([[[1.0, 2.0]]], dtype=np.float32))  # cell 0 still, cell 1 moves by 1
    assert_allclose(seen[0][0, 0], [0.8, 1.0], atol=1e-7)
    assert_allclose(seen[1][0, 0], [0.8, 2.5], atol=1e-7)
    for bad in (0.0, 1.5):
        with pytest.raises(InputError, match="still_approach"):
            SetpointLead(Echo(), 0.5, approach=bad)


def test_first_approach_sets_the_first_calls_target_alone_and_survives_binding_to_a_plant():
    """``first_approach`` k1 replaces ``approach`` at an episode's first call only (after ``reset`` too); 1 is the
    plain target there even with ``approach`` < 1; None leaves ``approach`` at the first call; ``for_plant`` keeps
    both factors; k1 outside (0, 2] is refused."""
    seen = []

    class Echo:
        def act(self, s_prev, a_prev, s, setpoint):
            seen.append(float(np.asarray(setpoint)[0, 0, 0]))
            return np.zeros_like(s)

        def for_plant(self, plant):
            return self

    s, sp = _grid(0.2, 1), _grid(1.0, 1)
    for first, want in ((1.5, 1.4), (1.0, 1.0), (None, 0.84)):  # s + k (sp - s) with k = 1.5, 1, approach 0.8
        ctl = SetpointLead(Echo(), 0.5, approach=0.8, first_approach=first)
        seen.clear()
        ctl.act(s, s, s, sp)
        ctl.act(s, s, s, sp)  # second call, setpoint still: approach 0.8
        ctl.reset(1)
        ctl.act(s, s, s, sp)  # a new episode: the first call again
        assert_allclose(seen, [want, 0.84, want], atol=1e-6)
    bound = SetpointLead(Echo(), 0.5, approach=0.8, first_approach=1.5).for_plant(None)
    assert (bound.lead, bound.approach, bound.first_approach) == (0.5, 0.8, 1.5)
    for bad in (0.0, 2.5):
        with pytest.raises(InputError, match="first_approach"):
            SetpointLead(Echo(), 0.5, first_approach=bad)


def test_still_approach_damps_a_controller_that_over_corrects():
    """A one-step inverse that believes the gain is 0.6 of the true one over-corrects: its error about a still
    setpoint flips sign each step and shrinks only by 2/3. Asked for 0.6 of the error it lands on the setpoint."""

    class Inverse:  # s' = s + b u with b = 1, believed 0.6
        def act(self, s_prev, a_prev, s, setpoint):
            return np.clip((np.asarray(setpoint) - s) / 0.6, -1, 1).astype(np.float32)

    def errors(ctl):
        s, out = _grid(0.3, 1), []
        for _ in range(4):
            s = s + ctl.act(s, s, s, _grid(0.0, 1))
            out.append(float(s[0, 0, 0]))
        return out

    plain = errors(SetpointLead(Inverse(), 0.0))
    assert_allclose(plain, [-0.2, 0.2 * 2 / 3, -0.2 * 4 / 9, 0.2 * 8 / 27], atol=1e-6)
    assert_allclose(errors(SetpointLead(Inverse(), 0.0, approach=0.6)), 0.0, atol=1e-6)


def test_setpoint_lead_keeps_the_oracle_ahead_of_fast_setpoints(gain_plants):
    """Around the one-step oracle (bound per plant, told the state through the wrapper), lead 0 is the oracle
    itself, a constant setpoint changes nothing, and in ``fast`` (setpoints that move every step beyond what one
    bounded action follows) a lead of 0.5 raises the band reward."""
    run = lambda c, sc: run_closed_loop(c, gain_plants, sc, episodes=8, T=50, seed=1)  # noqa: E731
    for sc in ("constant", "fast"):
        oracle = run(OracleController(), sc)
        assert np.array_equal(run(SetpointLead(OracleController(), 0.0), sc).band, oracle.band)
        led = run(SetpointLead(OracleController(), 0.5), sc)
        if sc == "constant":
            assert np.array_equal(led.band, oracle.band)
        else:
            assert led.median_band_reward > oracle.median_band_reward + 0.02


def test_lqr_whole_grid_equals_per_cell_on_uncoupled_grid_and_runs_coupled():
    plant = make_plant("independent", 4, "second-order", rng=5)
    x = plant.reset(3, rng=0)
    s = plant.output(x).astype(np.float32)
    sp = np.random.default_rng(1).uniform(-0.5, 0.5, s.shape).astype(np.float32)
    acts = []
    for per_cell in (True, False):
        ctl = LQRController(0.05, per_cell=per_cell).for_plant(plant)
        ctl.observe(x)
        acts.append(ctl.act(s, s, s, sp))
    assert_allclose(acts[0], acts[1], atol=1e-5)
    coupled = heldout_plants("diffusion", 4, "first-order", n=1, seed=0)
    zero = run_closed_loop(ZeroController(), coupled, "constant", episodes=6, T=30, seed=0).median_band_reward
    lqr = run_closed_loop(LQRController(1e-3), coupled, "constant", episodes=6, T=30, seed=0).median_band_reward
    assert lqr > zero + 0.3


def test_coordinate_search_finds_grid_maximum():
    grid = {"x": (-2.0, -1.0, 0.0, 1.0, 2.0), "y": (0.0, 1.0, 2.0, 3.0)}
    best, score, tried = coordinate_search(lambda p: -(p["x"] - 1) ** 2 - (p["y"] - 3) ** 2, grid)
    assert best == {"x": 1.0, "y": 3.0} and score == 0.0
    assert len(tried) == len({tuple(p.values()) for p, _ in tried})  # each point evaluated once


def test_tune_pid_records_the_tuning_and_beats_untuned():
    from eval.closedloop import ClosedLoopConfig

    cfg = ClosedLoopConfig(scenarios=("constant",), episodes=4, T=30, seed=0)
    grid = {"kp": (0.25, 1.0, 4.0, 16.0), "ki": (0.0, 0.1, 1.0), "kd": (0.0,)}
    t = tune("pid", "gain", "independent", 4, n_plants=2, seed=0, config=cfg, grid=grid)
    d = json.loads(json.dumps(t.to_dict()))
    assert d["params"] == t.params and d["family"] == "gain" and d["plant_seed"] == 0 and d["n_plants"] == 2
    assert d["score"] == max(x["score"] for x in d["tried"])
    assert any(x["params"]["kp"] == 0.25 for x in d["tried"])  # weak gains were tried and lost clearly
    assert t.score > min(x["score"] for x in d["tried"]) + 0.2
    assert isinstance(t.controller(), PIDController) and t.controller().params() == t.params
