"""Closed-loop runner: the episode-start convention, shared episodes, scores and ratios to the oracle."""

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from datagen import InputError, make_plant
from datagen.setpoints import reachable_range
from eval.baselines import OracleController, PIDController, ZeroController
from eval.closedloop import ClosedLoopConfig, heldout_plants, run_closed_loop, training_plants
from eval.compare import compare
from eval.metrics import band_reward, tracking_nrmse


class Recorder:
    """Records every call; acts with a constant 0.3 (out of a bound plant it remembers)."""

    name = "recorder"

    def __init__(self, log=None, plant=None, value=0.3):
        self.log = [] if log is None else log
        self.plant, self.value = plant, value

    def for_plant(self, plant):
        self.log.append(("bind", plant))
        return Recorder(self.log, plant, self.value)

    def reset(self, batch):
        self.log.append(("reset", batch))

    def act(self, s_prev, a_prev, s, setpoint):
        self.log.append(("act", s_prev.copy(), a_prev.copy(), s.copy(), setpoint.copy()))
        assert s.dtype == np.float32 and setpoint.dtype == np.float32
        return np.full(s.shape, self.value, dtype=np.float32)


@pytest.fixture(scope="module")
def plants():
    return heldout_plants("independent", 4, "first-order", n=2, seed=0)


def test_episode_start_convention_and_what_the_controller_sees(plants):
    rec = Recorder()
    T, E = 6, 3
    res = run_closed_loop(rec, plants, "varying", episodes=E, T=T, seed=4, keep_traces=True)
    s, a, sp = res.traces["s"], res.traces["a"], res.traces["sp"]
    assert s.shape == (2 * E, T + 1, 4, 4) and a.shape == (2 * E, T, 4, 4) and sp.shape == s.shape
    assert np.all(a[:, 0] == 0)  # the shared probe step a_0 = 0
    assert_allclose(a[:, 1:], 0.3)
    kinds = [e[0] for e in rec.log]
    assert kinds == (["bind", "reset"] + ["act"] * (T - 1)) * 2  # bound and reset once per plant
    acts = [e for e in rec.log if e[0] == "act"]
    for t, (_, s_prev, a_prev, s_t, sp_next) in enumerate(acts[: T - 1], start=1):
        assert_allclose(s_prev, s[:E, t - 1], rtol=1e-6)
        assert_allclose(a_prev, a[:E, t - 1])
        assert_allclose(s_t, s[:E, t], rtol=1e-6)
        assert_allclose(sp_next, sp[:E, t + 1], rtol=1e-6)
    assert np.all(acts[0][2] == 0)  # at t = 1 the controller sees a_0 = 0
    # scores: s_2 … s_T against sp_2 … sp_T, with the plant's reach
    reach = np.stack([np.broadcast_to(reachable_range(p), (E, 1, 4, 4)) for p in plants]).reshape(2 * E, 1, 4, 4)
    assert_allclose(res.band, band_reward(s[:, 2:], sp[:, 2:], reach), rtol=1e-5)
    assert_allclose(res.nrmse, tracking_nrmse(s[:, 2:], sp[:, 2:], reach), rtol=1e-4)
    assert list(res.plant_index) == [0] * E + [1] * E


def test_every_controller_meets_the_same_episodes(plants):
    a = run_closed_loop(ZeroController(), plants, "constant", episodes=4, T=5, seed=9, keep_traces=True)
    b = run_closed_loop(OracleController(), plants, "constant", episodes=4, T=5, seed=9, keep_traces=True)
    c = run_closed_loop(ZeroController(), plants, "constant", episodes=4, T=5, seed=10, keep_traces=True)
    assert np.array_equal(a.traces["sp"], b.traces["sp"]) and np.array_equal(a.traces["s"][:, :2], b.traces["s"][:, :2])
    assert not np.array_equal(a.traces["sp"], c.traces["sp"])
    assert not np.array_equal(a.traces["s"][:, 2:], b.traces["s"][:, 2:])  # controllers did act differently


def test_compare_ratios_to_the_oracle_on_the_same_episodes(plants):
    cfg = ClosedLoopConfig(scenarios=("zero", "constant"), episodes=6, T=30, seed=0)
    cmp = compare({"zero": ZeroController(), "pid": PIDController(4.0, 1.0, 0.0)}, plants, cfg)
    assert cmp.controllers == ["zero", "pid", "oracle"]  # the oracle is added when missing
    for sc in cfg.scenarios:
        oracle = cmp.results[sc]["oracle"].median_band_reward
        assert cmp.ratio(sc, "oracle") == 1.0
        assert cmp.ratio(sc, "pid") == pytest.approx(cmp.results[sc]["pid"].median_band_reward / oracle)
    assert cmp.ratio("constant", "zero") < 0.4 < 0.8 < cmp.ratio("constant", "pid")
    d = json.loads(json.dumps(cmp.to_dict()))
    assert set(d) == {"zero", "constant"}
    assert set(d["constant"]["pid"]) >= {"median_band_reward", "ratio_to_oracle", "median_nrmse", "band_rewards"}
    assert len(cmp.rewards()["zero"]["pid"]) == 12


def test_runner_rejects_bad_controllers_and_counts_clipping(plants):
    class Wrong:
        def act(self, s_prev, a_prev, s, setpoint):
            return np.zeros((1, 3, 3), np.float32)

    class Nan:
        def act(self, s_prev, a_prev, s, setpoint):
            return np.full(s.shape, np.nan, np.float32)

    with pytest.raises(ValueError, match="shape"):
        run_closed_loop(Wrong(), plants, "zero", episodes=2, T=4)
    with pytest.raises(ValueError, match="non-finite"):
        run_closed_loop(Nan(), plants, "zero", episodes=2, T=4)
    big = run_closed_loop(Recorder(value=3.0), plants[0], "zero", episodes=2, T=5, keep_traces=True)
    assert big.clipped == 1.0 and big.traces["a"].max() == 1.0
    with pytest.raises(InputError, match="scenario"):
        ClosedLoopConfig(scenarios=("ramp",))
    with pytest.raises(InputError, match="T must be"):
        run_closed_loop(ZeroController(), plants, "zero", T=1)


def test_heldout_and_training_plants_differ():
    h = heldout_plants("independent", 4, "gain", n=2, seed=0)
    t = training_plants("independent", 4, "gain", n=2, seed=0)
    d = make_plant("independent", 4, "gain", rng=0)
    bs = [p.cell_B.ravel() for p in h + t + [d]]
    for i in range(len(bs)):
        for j in range(i):
            assert not np.allclose(bs[i], bs[j])
    again = heldout_plants("independent", 4, "gain", n=2, seed=0)
    assert np.array_equal(again[1].cell_B, h[1].cell_B)


def test_a_bare_act_controller_runs_like_a_model(plants):
    class Bare:  # what a DiffusionController needs to offer: act only (no reset, for_plant, name)
        def act(self, s_prev, a_prev, s, setpoint):
            return np.clip(setpoint - s, -1, 1).astype(np.float32)

    res = run_closed_loop(Bare(), plants, "constant", episodes=4, T=20, seed=0)
    zero = run_closed_loop(ZeroController(), plants, "constant", episodes=4, T=20, seed=0)
    assert res.controller == "Bare" and res.band.shape == (8,)
    assert res.median_band_reward > zero.median_band_reward


class _Proportional:
    """a = 0.5 (sp - s), plant-free: the runner batches every plant's episodes into one call."""

    def __init__(self):
        self.batches = []

    def reset(self, batch):
        self.batches.append(batch)

    def act(self, s_prev, a_prev, s, setpoint):
        return 0.5 * (setpoint - s)


class _BoundProportional(_Proportional):
    def for_plant(self, plant):
        return self


def test_plant_free_controller_acts_on_all_plants_at_once_with_the_same_scores():
    plants = heldout_plants("independent", 4, "gain", n=3, seed=1)
    batched, looped = _Proportional(), _BoundProportional()
    rb = run_closed_loop(batched, plants, "varying", episodes=4, T=8, seed=1, keep_traces=True)
    rl = run_closed_loop(looped, plants, "varying", episodes=4, T=8, seed=1, keep_traces=True)
    assert batched.batches == [12] and looped.batches == [4, 4, 4]
    assert_allclose(rb.band, rl.band)
    assert_allclose(rb.nrmse, rl.nrmse)
    assert_allclose(rb.traces["s"], rl.traces["s"])
    assert list(rb.plant_index) == [0] * 4 + [1] * 4 + [2] * 4
