"""Results protocol: the splits, the declared sizes, the bootstrap interval and the per-cell summary; the
``per-cell`` and ``fast`` setpoint scenarios."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from datagen import InputError, make_plant
from datagen.setpoints import ALL_SCENARIOS, make_setpoints, reachable_range
from eval.baselines import OracleController, ZeroController
from eval.closedloop import ClosedLoopConfig, heldout_plants, run_closed_loop
from eval.compare import compare
from eval.protocol import (TEST, TUNING_SEED, VALIDATION, VALIDATION2, VALIDATION3, VALIDATION4, Protocol, bootstrap_interval, paired_ratio,
                           stack_results, summarise_cell)


def test_splits_are_fixed_distinct_and_not_the_old_tuning_seed():
    assert (VALIDATION.plant_seed, VALIDATION.episode_seed) == (1, 1)
    assert (TEST.plant_seed, TEST.episode_seed) == (2, 2)
    assert TUNING_SEED not in (VALIDATION.plant_seed, TEST.plant_seed)
    with pytest.raises(Exception):
        TEST.plant_seed = 1  # frozen
    p = Protocol(split="validation")
    cfg = p.closed_loop_config()
    assert cfg.seed == 1 and cfg.episodes == 16 and cfg.T == 50 and cfg.scenarios == ALL_SCENARIOS
    plants = Protocol(split="test", n_plants=2).plants("independent", 4, "gain")
    ref = heldout_plants("independent", 4, "gain", n=2, seed=2)
    assert_allclose(plants[1].Abar.toarray(), ref[1].Abar.toarray())


def test_the_second_validation_split_draws_plants_and_episodes_of_its_own():
    """``validation2`` (seed 3): a fresh split for choices made after many rounds on ``validation``; its plants
    are neither validation's nor test's, and its episodes start elsewhere."""
    assert (VALIDATION2.plant_seed, VALIDATION2.episode_seed) == (3, 3)
    seeds = {VALIDATION.plant_seed, TEST.plant_seed, TUNING_SEED}
    assert VALIDATION2.plant_seed not in seeds and VALIDATION2.episode_seed not in seeds
    p = Protocol(split="validation2", n_plants=2)
    assert p.closed_loop_config().seed == 3 and not p.publishable
    assert p.to_dict()["plant_seed"] == 3
    mine = [q.Bbar.toarray() for q in p.plants("independent", 4, "gain")]
    for other in ("validation", "test"):
        theirs = [q.Bbar.toarray() for q in Protocol(split=other, n_plants=2).plants("independent", 4, "gain")]
        assert all(np.abs(m - t).max() > 1e-3 for m in mine for t in theirs)


@pytest.mark.parametrize("split", [VALIDATION3, VALIDATION4])
def test_the_third_and_fourth_validation_splits_are_fresh_too(split):
    """``validation3`` (seed 4) and ``validation4`` (seed 5), for later rounds: each seed is no other split's,
    each split's plants are none of the others', and every study records all five splits."""
    from eval.protocol import SPLITS, is_validation

    assert (split.plant_seed, split.episode_seed) == ({"validation3": 4, "validation4": 5}[split.name],) * 2
    others = [s for s in SPLITS.values() if s is not split]
    assert split.plant_seed not in {s.plant_seed for s in others} | {TUNING_SEED}
    assert split.episode_seed not in {s.episode_seed for s in others} | {TUNING_SEED}
    assert is_validation(split.name) and not is_validation("test") and SPLITS[split.name] is split
    p = Protocol(split=split.name, n_plants=2)
    d = p.to_dict()
    assert p.closed_loop_config().seed == split.plant_seed and not p.publishable and d["plant_seed"] == split.plant_seed
    assert all(d[s.name] == {"name": s.name, "plant_seed": s.plant_seed, "episode_seed": s.episode_seed}
               for s in SPLITS.values())
    mine = [q.Bbar.toarray() for q in p.plants("independent", 4, "gain")]
    for other in others:
        theirs = [q.Bbar.toarray() for q in Protocol(split=other.name, n_plants=2).plants("independent", 4, "gain")]
        assert all(np.abs(m - t).max() > 1e-3 for m in mine for t in theirs)


def test_protocol_declares_its_shortfalls():
    assert Protocol().publishable and Protocol().shortfalls == []
    small = Protocol(n_plants=2, training_seeds=(0,), episodes=4, T=10)
    assert small.shortfalls == ["2 plants < 8", "4 episodes < 16", "1 training seeds < 3", "T = 10, not 50"]
    assert not small.publishable and not Protocol(split="validation").publishable
    d = small.to_dict()
    assert d["plant_seed"] == 2 and d["test"] == {"name": "test", "plant_seed": 2, "episode_seed": 2}
    assert Protocol.from_dict(d) == small
    with pytest.raises(InputError, match="unknown split"):
        Protocol(split="train")
    with pytest.raises(InputError, match="unknown scenario"):
        Protocol(scenarios=("zero", "ramp"))


def test_summary_is_mean_over_seeds_of_the_median_with_ratio_and_nrmse():
    band = np.array([[[1.0, 0.5, 0.1], [0.9, 0.8, 0.7]],      # seed 0: median of 6 = 0.75
                     [[0.2, 0.2, 0.2], [0.4, 0.4, 0.4]]])     # seed 1: median 0.3
    nrmse = np.full_like(band, 0.2)
    o_band, o_nrmse = np.full((2, 3), 0.9), np.full((2, 3), 0.1)
    cell = summarise_cell(band, nrmse, o_band, o_nrmse, np.random.default_rng(0), n_boot=500)
    assert cell["per_seed"] == pytest.approx([0.75, 0.3])
    assert cell["median_band_reward"] == pytest.approx(0.525)
    assert cell["ratio_to_oracle"] == pytest.approx(0.525 / 0.9)
    assert cell["median_nrmse"] == pytest.approx(0.2) and cell["nrmse_ratio"] == pytest.approx(2.0)
    lo, hi = cell["ci"]
    assert 0.2 <= lo <= 0.525 <= hi <= 0.85
    assert cell["ratio_ci"] == pytest.approx([lo / 0.9, hi / 0.9])
    assert (cell["seeds"], cell["plants"], cell["episodes"]) == (2, 2, 3)
    # same generator seed, same interval
    again = summarise_cell(band, nrmse, o_band, o_nrmse, np.random.default_rng(0), n_boot=500)
    assert again["ci"] == cell["ci"]


def test_bootstrap_interval_narrows_with_more_plants_and_covers_the_truth():
    rng = np.random.default_rng(1)
    few = rng.normal(0.5, 0.1, size=(3, 4, 16)) + rng.normal(0, 0.1, size=(1, 4, 1))
    many = rng.normal(0.5, 0.1, size=(3, 64, 16)) + rng.normal(0, 0.1, size=(1, 64, 1))
    (lo1, hi1), _ = bootstrap_interval(few, np.random.default_rng(0))
    (lo2, hi2), _ = bootstrap_interval(many, np.random.default_rng(0))
    assert hi2 - lo2 < 0.5 * (hi1 - lo1)
    assert lo2 < 0.5 < hi2
    # a constant score has a zero-width interval
    (lo, hi), _ = bootstrap_interval(np.full((3, 8, 16), 0.4), np.random.default_rng(0))
    assert lo == hi == pytest.approx(0.4)


def test_paired_ratio_to_pid_sees_a_2_percent_gap_that_the_spread_between_plants_hides():
    """The DDPM 2% below PID on every episode of plants that differ by far more: the DDPM's own interval over
    plants still holds PID's median (the old, unpaired reading: "not below PID"), the paired one lies below 1."""
    rng = np.random.default_rng(3)
    pid = np.clip(rng.uniform(0.3, 0.9, size=(1, 8, 1)) + rng.normal(0, 0.01, size=(1, 8, 16)), 0, 1)
    ddpm = np.repeat(0.98 * pid, 3, axis=0) + rng.normal(0, 0.002, size=(3, 8, 16))
    (lo, hi), _ = bootstrap_interval(ddpm, np.random.default_rng(0))
    assert lo < np.median(pid) < hi
    d = paired_ratio(ddpm, pid, np.random.default_rng(0))
    assert d["ratio"] == pytest.approx(np.median(ddpm.reshape(3, -1), axis=1).mean() / np.median(pid), rel=1e-12)
    assert d["ratio_ci"][0] < d["ratio"] < d["ratio_ci"][1] < 1.0 and d["ratio_ci"][0] > 0.97
    assert paired_ratio(pid, pid, np.random.default_rng(0)) == {"ratio": 1.0, "ratio_ci": [1.0, 1.0]}


def test_stack_results_from_closed_loop_runs_gives_the_comparison_numbers():
    plants = heldout_plants("independent", 4, "gain", n=2, seed=VALIDATION.plant_seed)
    cmp = compare({"zero": ZeroController()}, plants, ClosedLoopConfig(scenarios=("constant",), episodes=3, T=6,
                                                                          seed=VALIDATION.episode_seed))
    r, o = cmp.results["constant"]["zero"], cmp.results["constant"]["oracle"]
    band, nrmse = stack_results([r, r])
    assert band.shape == (2, 2, 3)
    ob, oe = stack_results([o])
    cell = summarise_cell(band, nrmse, ob[0], oe[0], np.random.default_rng(0), n_boot=100)
    assert cell["median_band_reward"] == pytest.approx(cmp.median("constant", "zero"))
    oracle = summarise_cell(ob, oe, ob[0], oe[0], np.random.default_rng(0), n_boot=100)
    assert oracle["ratio_to_oracle"] == 1.0 and oracle["ratio_ci"] == [1.0, 1.0]  # paired: same plant draws
    assert cell["ratio_to_oracle"] == pytest.approx(cmp.ratio("constant", "zero"))


@pytest.mark.parametrize("topology", ["independent", "diffusion"])
def test_per_cell_setpoints_are_independent_constants_over_5_to_95_percent_of_the_range(topology):
    plant = make_plant(topology, 8, "gain", rng=3)
    reach, T = reachable_range(plant), 20
    sp = make_setpoints("per-cell", plant, 400, T, np.random.default_rng(0))
    assert sp.shape == (400, T + 1, 8, 8)
    assert np.all(sp == sp[:, :1])  # constant in time
    u = sp[:, 0] / reach  # uniform over [-0.9, 0.9], i.e. 5-95% of [-reach, reach]
    assert np.abs(u).max() <= 0.9 + 1e-12 and np.abs(u).max() > 0.89
    assert abs(u.mean()) < 0.01 and u.std() == pytest.approx(0.9 / np.sqrt(3), rel=0.02)
    # independent between neighbouring cells (smooth fields would correlate strongly)
    assert abs(np.corrcoef(u[:, 0, 0], u[:, 0, 1])[0, 1]) < 0.15


def test_fast_setpoints_are_per_cell_sinusoids_at_0_15_rad_per_step():
    plant = make_plant("independent", 4, "gain", rng=2)
    reach, T = reachable_range(plant), 60
    sp = make_setpoints("fast", plant, 50, T, np.random.default_rng(0))
    z = sp / (0.9 * reach)
    assert np.abs(z).max() <= 1 + 1e-12
    # z_{t+1} + z_{t-1} = 2 cos(0.15) z_t for every sinusoid of that frequency
    assert_allclose(z[:, 2:] + z[:, :-2], 2 * np.cos(0.15) * z[:, 1:-1], atol=1e-12)
    assert z[:, 0].min() < -0.9 and z[:, 0].max() > 0.9  # z_0 = sin(phi), random phase
    assert abs(np.corrcoef(z[:, 0, 0, 0], z[:, 0, 0, 1])[0, 1]) < 0.35  # independent per cell


def test_closed_loop_runs_the_new_scenarios_and_keeps_the_old_episodes():
    plants = heldout_plants("independent", 4, "gain", n=1, seed=1)
    cfg = ClosedLoopConfig(scenarios=("constant", "per-cell", "fast"), episodes=4, T=8, seed=1)
    cmp = compare({"zero": ZeroController()}, plants, cfg)
    assert cmp.scenarios == ["constant", "per-cell", "fast"]
    for sc in ("per-cell", "fast"):
        assert cmp.median(sc, "oracle") > cmp.median(sc, "zero")
    # adding scenarios did not change the draft's episodes
    old = run_closed_loop(OracleController(), plants, "constant", episodes=4, T=8, seed=1)
    assert_allclose(old.band, cmp.results["constant"]["oracle"].band)
    with pytest.raises(InputError, match="unknown scenario"):
        ClosedLoopConfig(scenarios=("ramp",))
