"""The five-channel information limit of ``mimo`` grids of ``gain`` cells (``eval.info_limit``, issue 12)."""

import numpy as np
import pytest

from datagen import make_plant
from datagen.errors import InputError
from eval.info_limit import FiveChannelLimit


def _one_step(plant, rng):
    x0 = plant.reset(3, rng)
    s0 = plant.output(x0)
    a0 = rng.uniform(-0.5, 0.5, (3, plant.N, plant.N))
    x1, s1 = plant.step(x0, a0)
    return x1, s0, a0, s1


def test_the_channels_show_the_response_to_the_last_action_exactly():
    """On every gain mimo plant s_t - e^(-dt) s_{t-1} is C B_d a_{t-1} (the family's free response), to 1e-9."""
    rng = np.random.default_rng(0)
    for seed in range(3):
        plant = make_plant("mimo", 4, "gain", rng=seed)
        x1, s0, a0, s1 = _one_step(plant, rng)
        x_forced, s_forced = plant.step(np.zeros_like(x1), a0)  # the response to a0 alone, from rest
        np.testing.assert_allclose(s1 - np.exp(-plant.dt) * s0, s_forced, atol=1e-9)


def test_the_limit_action_is_the_best_multiple_of_the_last_action():
    """Its s_{t+1} is no farther from the setpoint than that of any other multiple of a_{t-1} within the bounds."""
    rng = np.random.default_rng(1)
    plant = make_plant("mimo", 4, "gain", rng=3)
    x1, s0, a0, s1 = _one_step(plant, rng)
    sp = rng.uniform(-0.5, 0.5, s1.shape)
    ctl = FiveChannelLimit.for_family("gain", plant.dt)
    ctl.reset(3)
    ctl._calls = 1  # past the probe call
    a1 = ctl.act(s0, a0, s1, sp)
    err = lambda a: np.linalg.norm((plant.step(x1, a)[1] - sp).reshape(3, -1), axis=1)
    best = err(a1)
    peak = np.abs(a0).reshape(3, -1).max(axis=1)
    for lam in np.linspace(-1, 1, 81):
        cand = np.clip(lam / peak[:, None, None] * a0, -1, 1)
        assert np.all(best <= err(cand) + 1e-6)
    ratio = a1.reshape(3, -1) / a0.reshape(3, -1)  # a multiple of a_{t-1}, cell by cell
    np.testing.assert_allclose(ratio, ratio[:, :1] * np.ones_like(ratio), atol=1e-5)


def test_the_first_call_probes_and_a_zero_last_action_gives_zero():
    ctl = FiveChannelLimit(np.exp(-0.1), amplitude=0.5)
    ctl.reset(2)
    z = np.zeros((2, 4, 4))
    assert np.all(ctl.act(z, z, z + 0.1, z) == 0.5)
    assert np.all(ctl.act(z, z, z + 0.1, z) == 0.0)


def test_the_limit_refuses_families_it_is_not_derived_for():
    with pytest.raises(ValueError, match="derived for the gain family"):
        FiveChannelLimit.for_family("first-order", 0.1)
    from eval.study import StudyConfig

    with pytest.raises(InputError, match="five-channel-limit baseline is derived for mimo grids of gain cells"):
        StudyConfig(topology="independent", family="gain", baselines=("zero", "five-channel-limit"))


def test_mimo_target_reads_the_zero_action_and_its_interval():
    """Issue 12's mimo line: the DDPM at least the zero action (point estimate), and not below it beyond the
    interval (the zero action above the DDPM's upper end)."""
    from eval.results_large import mimo_targets

    c = lambda b, hi=None: {"median_band_reward": b, "ci": [b - 0.01, hi if hi is not None else b + 0.01]}  # noqa: E731
    doc = {"config": {"name": "ddpm"},
           "cells": {"zero": {"ddpm": c(0.99), "zero": c(0.98)},
                     "constant": {"ddpm": c(0.80, hi=0.86), "zero": c(0.85)},
                     "varying": {"ddpm": c(0.70), "zero": c(0.95)}}}
    assert mimo_targets(doc) == {"zero": ["constant", "varying"], "zero_beyond": ["varying"]}


def test_mimo_fit_table_reads_its_rows():
    """The ``mimo_fit`` block: one row per model, the errors to 2 places, the rank correlation only on rescale data,
    and a reading that counts the models whose error is above the limit's."""
    from eval.info_limit import render_mimo_fit

    row = lambda name, policy, ddpm, lim, fc=None: {  # noqa: E731
        "model": f"runs/m/{name}", "preset": "cell", "policy": policy, "data_plants": 16, "windows": 64,
        "relative_rmse": {"ddpm": ddpm, "five-channel-limit": lim, "zero": 1.0},
        **({"factor_rank_correlation": fc} if fc else {})}
    data = {"rows": [row("a", "smooth", 0.25, 0.25), row("b", "rescale", 0.70, 0.62, {"ddpm": 0.65, "five-channel-limit": 0.89})],
            "git_commit": "0123456789abcdef", "git_dirty": "x.py"}
    md = render_mimo_fit(data)
    assert "| `a` | `cell` | `smooth` | 16 | 64 | 0.25 | 0.25 | – |" in md
    assert "| `b` | `cell` | `rescale` | 16 | 64 | 0.70 | 0.62 | 0.65 / 0.89 |" in md
    assert "above the limit's for 1 of 2 models" in md and "0.89 for the limit and 0.65 for the DDPM" in md
    assert "`0123456789`" in md and "uncommitted edits: x.py" in md
