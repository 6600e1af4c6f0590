"""``eval.opening``: where a controller's tracking error lies in time (issue 12's NRMSE in ``zero``)."""

import numpy as np
import pytest

from eval.baselines import OracleController, ZeroController
from eval.closedloop import heldout_plants, run_closed_loop
from eval.opening import OPENING, Handover, error_profile, render_opening


def test_profile_pools_the_runners_nrmse_and_puts_the_oracles_zero_error_after_the_opening():
    plants = heldout_plants("independent", 4, "first-order", n=2, seed=1)
    rows = {}
    for name, ctl in (("oracle", OracleController()), ("zero", ZeroController())):
        r = run_closed_loop(ctl, plants, "zero", 3, 12, 1, keep_traces=True, name=name)
        rows[name] = d = error_profile(r, plants)
        assert len(d["per_step"]) == 11  # s_2 ... s_12
        # every episode scores the same cells and steps, so the pooled RMS is the RMS of the per-episode NRMSEs
        assert d["pooled_nrmse"] == pytest.approx(np.sqrt(np.mean(r.nrmse ** 2)), rel=1e-5)
        assert d["sse_opening"] + d["sse_rest"] == pytest.approx(np.sum(np.square(d["per_step"])))
    assert rows["zero"]["first_action_mean_abs"] == 0.0 and rows["zero"]["first_action_saturated"] == 0.0
    # the oracle removes the offset and then holds 0; the zero action leaves the free decay
    assert rows["oracle"]["per_step"][-1] < 1e-6 < rows["zero"]["per_step"][-1]
    doc = {"rows": rows, "opening_steps": OPENING, "split": "validation", "plant_seed": 1, "episode_seed": 1,
           "models": {}, "config": {"topology": "independent", "family": "first-order", "N": 4, "scenario": "zero",
                                    "plants": 2, "episodes": 3, "T": 12}}
    o, z = rows["oracle"], rows["zero"]
    share = (z["sse_opening"] - o["sse_opening"]) / (z["sse_opening"] + z["sse_rest"] - o["sse_opening"] - o["sse_rest"])
    text = render_opening(doc)
    assert f"- `zero`: NRMSE {z['median_nrmse'] / o['median_nrmse']:.2f}× the oracle's; {share:.0%} of its" in text
    # the band profile is the band reward's: each episode scores the same cells and steps, so the mean reward
    # over episodes is 1 - 0.9 x the mean share out of the band
    assert 1 - 0.9 * np.mean(z["band_out_per_step"]) == pytest.approx(np.mean(r.band), rel=1e-9)  # r: the zero run
    extra = np.subtract(z["band_out_per_step"], o["band_out_per_step"])
    assert extra.sum() > 0
    assert (f"- `zero`: out of the band (band reward 0.1) in {np.mean(z['band_out_per_step']):.4%} of scored cell-steps "
            f"against the oracle's {np.mean(o['band_out_per_step']):.4%}; {extra[0] / extra.sum():.0%} of that net excess") in text
    with pytest.raises(ValueError, match="keep_traces"):
        error_profile(run_closed_loop(ZeroController(), plants, "zero", 1, 4, 1), plants)


def test_handover_acts_like_its_first_controller_once_and_like_the_oracle_after():
    plants = heldout_plants("independent", 4, "first-order", n=2, seed=1)
    args = ("zero", 3, 12, 1)
    hand = run_closed_loop(Handover(ZeroController(), OracleController()), plants, *args, keep_traces=True)
    zero = run_closed_loop(ZeroController(), plants, *args, keep_traces=True)
    oracle = run_closed_loop(OracleController(), plants, *args, keep_traces=True)
    a, s = np.asarray(hand.traces["a"]), np.asarray(hand.traces["s"])
    assert np.all(a[:, 1] == 0.0)  # the zero action's first call
    np.testing.assert_array_equal(s[:, 2], np.asarray(zero.traces["s"])[:, 2])  # so s_2 is the free response
    # from its second call on the oracle acts: the offset the zero opening left is gone a step later than the
    # oracle's own, and the error is then exactly 0, as the oracle's is
    assert error_profile(hand, plants)["per_step"][-1] < 1e-6
    assert hand.median_nrmse > oracle.median_nrmse
    rows = {"oracle": error_profile(oracle, plants), "zero": error_profile(zero, plants),
            "zero-then-oracle": error_profile(hand, plants)}
    doc = {"rows": rows, "opening_steps": OPENING, "split": "validation", "plant_seed": 1, "episode_seed": 1,
           "models": {}, "config": {"topology": "independent", "family": "first-order", "N": 4, "scenario": "zero",
                                    "plants": 2, "episodes": 3, "T": 12}}
    text = render_opening(doc)
    ratio = hand.median_nrmse / oracle.median_nrmse
    assert f"NRMSE `zero-then-oracle` {ratio:.2f}× the oracle's: the lowest, {ratio:.2f}×" in text
    assert "- `zero-then-oracle`:" not in text  # summarised in one line, not a bullet of its own
    # handing over after every call of the episode is the first controller itself
    every = run_closed_loop(Handover(ZeroController(), OracleController(), calls=11), plants, *args)
    assert every.median_nrmse == zero.median_nrmse
    with pytest.raises(ValueError, match="calls"):
        Handover(ZeroController(), OracleController(), calls=0)


def test_gain_blind_is_the_oracle_with_the_expected_gain_and_minimises_the_expected_error():
    """GainBlind: the oracle's action with each cell's input gain c b replaced by κ (1 - α), κ = E[g²] / E[g];
    that κ minimises the expected squared one-step error over g ~ U(lo, hi); and its handover row gets a line
    of its own, apart from the plant-blind openings'."""
    from datagen.policies import oracle_action
    from eval.opening import GAIN_BLIND, HANDED, GainBlind

    plant = heldout_plants("diffusion", 4, "first-order", n=1, seed=1)[0]
    rng = np.random.default_rng(0)
    x = rng.uniform(-0.2, 0.2, (3, plant.n_x))
    alpha, c, cb = plant.cell_A[:, 0, 0], plant.cell_C[:, 0, 0], (plant.cell_C @ plant.cell_B)[:, 0, 0]
    y = c * x
    w = np.asarray(plant.W @ y.T).T
    sp = (c * alpha * x + cb * w + rng.uniform(-0.05, 0.05, x.shape)).reshape(3, 4, 4)  # reachable: no clipping
    ctl = GainBlind().for_plant(plant)
    ctl.reset(3)
    ctl.observe(x)
    a_gb = ctl.act(None, None, np.zeros((3, 4, 4), np.float32), sp).reshape(3, -1).astype(np.float64)
    a_or = oracle_action(plant, x, sp, clip=False).reshape(3, -1)
    assert np.abs(a_gb).max() < 1 and np.abs(a_or).max() < 1
    kappa = GainBlind().kappa
    np.testing.assert_allclose((a_gb + w) * kappa * (1 - alpha), (a_or + w) * cb, rtol=1e-5, atol=1e-7)
    # κ minimises E_g[(m + g (1 - α) z)²] over z: a finer or coarser κ has a larger expected error
    g = np.linspace(0.5, 2.0, 20001)
    err = lambda k: np.mean((1.0 - g / k) ** 2)  # noqa: E731  (m = 1, z = -m / (k (1 - α)))
    assert abs(kappa - 1.4) < 1e-12 and err(kappa) < min(err(kappa * 0.99), err(kappa * 1.01))
    assert GainBlind((1.5, 1.5)).kappa == 1.5
    with pytest.raises(ValueError, match="one-state"):
        GainBlind().for_plant(heldout_plants("independent", 4, "second-order", n=1, seed=1)[0])
    row = {"per_step": [0.1, 0.0], "sse_opening": 0.01, "sse_rest": 0.0, "pooled_nrmse": 0.07, "median_nrmse": 0.02,
           "first_action_mean_abs": 0.5, "first_action_saturated": 0.0}
    rows = {"oracle": dict(row, median_nrmse=0.01, sse_opening=0.005), "p1" + HANDED: dict(row, median_nrmse=0.013),
            GAIN_BLIND + HANDED: dict(row, median_nrmse=0.0115)}
    doc = {"rows": rows, "opening_steps": 1, "split": "validation", "plant_seed": 1, "episode_seed": 1, "models": {},
           "config": {"topology": "diffusion", "family": "first-order", "N": 4, "scenario": "zero", "plants": 1,
                      "episodes": 1, "T": 3}}
    text = render_opening(doc)
    assert "NRMSE `p1-then-oracle` 1.30× the oracle's: the lowest, 1.30×" in text
    assert "`gain-blind-then-oracle` (`eval.opening.GainBlind`" in text and "NRMSE 1.15× the oracle's, above the 1.1× target" in text
    rows[GAIN_BLIND + HANDED]["median_nrmse"] = 0.01104  # 1.104: two places would read 1.10 and "above"
    assert "NRMSE 1.104× the oracle's, above the 1.1× target" in render_opening(doc)


def test_profile_tells_an_oscillation_after_the_opening_from_an_offset():
    """``rest_lag1`` / ``rest_static_share``: an error that alternates in sign after the opening reads -1 and 0;
    a constant offset +1 and 1; the reading names the shape, and the oracle's zero error has none."""
    from types import SimpleNamespace

    plants = heldout_plants("independent", 4, "first-order", n=2, seed=1)
    E, T = 2 * 3, 12
    sp = np.zeros((E, T + 1, 4, 4), np.float32)
    t = np.arange(T + 1)[None, :, None, None]
    rows = {}
    for name, err in (("oracle", 0.0 * t), ("osc", 0.01 * (-1.0) ** t + 0 * sp), ("offset", 0.01 + 0 * sp)):
        res = SimpleNamespace(traces={"s": sp + err, "sp": sp, "a": np.zeros((E, T, 4, 4), np.float32)},
                              median_nrmse=0.01 if name != "oracle" else 0.005)
        rows[name] = error_profile(res, plants)
    assert rows["osc"]["rest_lag1"] == pytest.approx(-1.0) and rows["osc"]["rest_static_share"] < 0.05
    assert rows["offset"]["rest_lag1"] == pytest.approx(1.0) and rows["offset"]["rest_static_share"] == pytest.approx(1.0)
    assert np.isnan(rows["oracle"]["rest_lag1"])
    doc = {"rows": rows, "opening_steps": OPENING, "split": "validation", "plant_seed": 1, "episode_seed": 1,
           "models": {}, "config": {"topology": "independent", "family": "first-order", "N": 4, "scenario": "zero",
                                    "plants": 2, "episodes": 3, "T": T}}
    text = render_opening(doc)
    assert f"From s_{2 + OPENING} on its error alternates in sign from step to step (a period-2 oscillation): " \
           "lag-1 autocorrelation -1.00" in text
    assert "drifts or holds an offset: lag-1 autocorrelation +1.00, and 100% of its squared error" in text
