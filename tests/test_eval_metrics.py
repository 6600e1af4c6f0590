"""Metrics of DESIGN §6 on hand-made arrays with known answers."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from eval.metrics import (
    action_precision,
    band_reward,
    correlation_matrix,
    median_band_reward,
    sign_precision,
    tracking_nrmse,
)


def test_correlation_matrix_known_values():
    # two cells per window, B = 2 windows, N = 1 would be (B, C, 1, 1); use N = 2 and 4 numbers per channel
    base = np.array([1.0, 2.0, 3.0, 4.0])
    true = np.stack([base, -base, base**2, np.zeros(4)]).reshape(4, 1, 2, 2)  # (C, B=1, 2, 2)
    true = np.moveaxis(true, 0, 1)  # (B=1, C=4, 2, 2)
    gen = true.copy()
    gen[:, 1] = 3.0 * true[:, 0] + 7.0  # channel 1 generated = affine copy of true channel 0
    r = correlation_matrix(gen, true)
    assert r.shape == (4, 4)
    assert_allclose(r[0, 0], 1.0)
    assert_allclose(r[0, 1], -1.0)
    assert_allclose(r[1, 0], 1.0)  # affine maps keep r = 1
    # r(x, x^2) for x = 1..4 by hand: cov = 5*... -> 0.98437...
    x, y = base - base.mean(), base**2 - (base**2).mean()
    assert_allclose(r[0, 2], (x @ y) / np.sqrt((x @ x) * (y @ y)))
    assert_allclose(r[0, 2], 0.984374038697, rtol=1e-10)
    # constant channel 3: its row and column are NaN, and nothing else is
    assert np.all(np.isnan(r[3, :])) and np.all(np.isnan(r[:, 3]))
    assert not np.any(np.isnan(r[:3, :3]))


def test_correlation_matrix_pools_windows_and_cells():
    rng = np.random.default_rng(0)
    true = rng.normal(size=(400, 5, 4, 4))
    noise = rng.normal(size=true.shape)
    gen = true + noise  # r = 1/sqrt(2) in expectation on every diagonal entry
    r = correlation_matrix(gen, true)
    assert_allclose(np.diag(r), 1 / np.sqrt(2), atol=0.02)
    assert np.all(np.abs(r - np.diag(np.diag(r))) < 0.05)


def test_correlation_matrix_rejects_mismatch():
    with pytest.raises(ValueError, match="shape"):
        correlation_matrix(np.zeros((2, 5, 4, 4)), np.zeros((2, 5, 4, 3)))
    with pytest.raises(ValueError, match=r"\(B, C, N, N\)"):
        correlation_matrix(np.zeros((2, 5, 4)), np.zeros((2, 5, 4)))


def test_action_precision_and_sign():
    a = np.array([0.0, 0.5, -0.5, 1.0, -1.0, 0.2], dtype=np.float32)
    a_hat = np.array([0.1, 0.45, -0.75, 0.85, 1.0, 0.0], dtype=np.float32)
    # |diff| = 0.1 (tie, inside), 0.05, 0.25, 0.15, 2.0, 0.2 -> 2 of 6 within 0.1
    assert action_precision(a_hat, a) == pytest.approx(2 / 6)
    assert action_precision(a_hat, a, tol=0.1) == pytest.approx(4 / 6)  # within 0.2: +0.15 and +0.2 tie
    # signs: (+ vs 0) no, yes, yes, yes, no, (0 vs +) no -> 3 of 6
    assert sign_precision(a_hat, a) == pytest.approx(3 / 6)
    assert sign_precision(a, a) == 1.0 and action_precision(a, a) == 1.0


def test_band_reward_and_nrmse_known_episode():
    # one plant N = 2 with reach 1 in cells 0-2 and 10 in cell 3: band half-widths 0.1 and 1.0
    reach = np.array([[1.0, 1.0], [1.0, 10.0]])
    sp = np.zeros((2, 2, 2, 2))
    s = np.zeros_like(sp)
    # episode 0, step 0: errors 0.05 (in), 0.1 (tie, in), 0.2 (out), 0.9 (in, wide band); step 1 all exact
    s[0, 0] = [[0.05, -0.1], [0.2, 0.9]]
    # episode 1: everything off by 0.5 -> cells 0-2 out, cell 3 in
    s[1] = 0.5
    r = band_reward(s, sp, reach)
    assert_allclose(r, [(3 + 0.1 + 4) / 8, (2 * (3 * 0.1 + 1)) / 8])
    assert median_band_reward(r) == pytest.approx(np.median(r))
    e = tracking_nrmse(s, sp, reach)
    # episode 1: errors / (2 reach) = 0.25, 0.25, 0.25, 0.025 on both steps
    assert_allclose(e[1], np.sqrt((3 * 0.25**2 + 0.025**2) / 4))
    assert_allclose(e[0], np.sqrt((0.025**2 + 0.05**2 + 0.1**2 + 0.045**2) / 8))


def test_band_reward_per_episode_reach_and_errors():
    sp = np.ones((3, 4, 2, 2))
    reach = np.array([1.0, 2.0, 4.0]).reshape(3, 1, 1, 1) * np.ones((3, 1, 2, 2))
    s = sp + 0.15  # outside for reach 1 (band 0.1), inside for reach 2 and 4
    assert_allclose(band_reward(s, sp, reach), [0.1, 1.0, 1.0])
    assert median_band_reward([]) != median_band_reward([])  # NaN
    with pytest.raises(ValueError, match="reach must be > 0"):
        band_reward(s, sp, np.zeros((2, 2)))
    with pytest.raises(ValueError, match="broadcast"):
        band_reward(s, sp, np.ones((3, 3)))


def test_ratio_interval_is_paired_and_brackets_the_ratio():
    from eval.metrics import ratio_interval

    rng = np.random.default_rng(0)
    oracle = rng.uniform(0.5, 1.0, 32)
    assert ratio_interval(0.5 * oracle, oracle) == pytest.approx((0.5, 0.5))  # paired: no spread at all
    ctl = np.clip(oracle - rng.uniform(0, 0.2, 32), 0.1, 1)
    lo, hi = ratio_interval(ctl, oracle, seed=3)
    ratio = np.median(ctl) / np.median(oracle)
    assert lo < ratio < hi and hi - lo < 0.3
    assert ratio_interval(ctl, oracle, seed=3) == (lo, hi)  # seeded
    with pytest.raises(ValueError, match="paired"):
        ratio_interval(ctl[:3], oracle)


def test_progress_bar_advances_by_weight_and_shows_an_eta(capsys):
    from eval.progress import callback, controller_weight, stage_bar

    class Ddpm:
        samples = 5

        class sampler_config:
            steps = 10

    assert controller_weight(Ddpm()) == 50 and controller_weight(object()) == 1
    seen = []
    with stage_bar("closed loop", 51, enabled=True) as bar:
        report = callback(bar, [50, 1], also=seen.append)
        report("constant ddpm 0.9")
        assert bar.bar.n == 50
        report("constant pid 0.95")
    err = capsys.readouterr().err
    assert "closed loop: 100%" in err and "ETA" in err and seen == ["constant ddpm 0.9", "constant pid 0.95"]
