"""DiffusionController and ``python -m diffusion sample`` on untrained (random-weight) runs: shapes,
clipping, seeding, the governor, the history buffer, the output file and the errors.

What a *trained* model achieves is in tests/test_sample_quality.py.
"""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler

from _gain_data import write_gain_dataset
from datagen.schema import CHANNELS
from datagen.errors import InputError
from diffusion import DiffusionController
from diffusion.data import channel_names
from diffusion.presets import make_unet
from diffusion.run import save_run

N = 8


def _save_random_run(path, *, mode="fixed-target", history=0, a_std=3.0, step_p95=0.05, T=100):
    """A contract run directory with random tiny-preset weights; ``a_std`` > 1 makes clipping visible."""
    channels = channel_names(history)
    torch.manual_seed(0)
    unet = make_unet("tiny", len(channels), N)
    sched = DDPMScheduler(num_train_timesteps=T, beta_end=0.2)
    std = [0.3] * len(channels)
    std[channels.index("a")] = a_std
    meta = {
        "mode": mode, "channels": list(channels), "known": [c for c in channels if c != "a"], "grid": N,
        "preset": "tiny", "norm": {"mean": [0.0] * len(channels), "std": std}, "target": "s_next",
        "noisy_target_max_ratio": 0.5, "step_p95": step_p95, "history": history, "seed": 0, "step": 0,
        "config": {}, "versions": {},
    }
    return save_run(path, unet, sched, meta)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return _save_random_run(tmp_path_factory.mktemp("run") / "ft")


@pytest.fixture(scope="module")
def inputs():
    rng = np.random.default_rng(0)
    s_prev, s, sp = (rng.normal(0, 0.3, (3, N, N)).astype(np.float32) for _ in range(3))
    a_prev = rng.uniform(-1, 1, (3, N, N)).astype(np.float32)
    return s_prev, a_prev, s, sp


def test_act_shape_dtype_and_clipping(run_dir, inputs):
    ctrl = DiffusionController.from_pretrained(run_dir, steps=4)
    a = ctrl.act(*inputs)
    assert a.shape == (3, N, N) and a.dtype == np.float32
    assert a.min() >= -1.0 and a.max() <= 1.0
    assert np.mean(np.abs(a) == 1.0) > 0.2  # a_std = 3: many raw samples fall outside and are clipped
    assert ctrl.conditioning == "trained"
    a64 = ctrl.act(*(x.astype(np.float64) for x in inputs))  # float64 is accepted and converted
    assert a64.dtype == np.float32


def test_seed_determinism_and_reset(run_dir, inputs):
    a1 = DiffusionController.from_pretrained(run_dir, steps=4, seed=7)
    a2 = DiffusionController.from_pretrained(run_dir, steps=4, seed=7)
    a3 = DiffusionController.from_pretrained(run_dir, steps=4, seed=8)
    first = a1.act(*inputs)
    assert np.array_equal(first, a2.act(*inputs))
    assert not np.array_equal(first, a3.act(*inputs))
    second = a1.act(*inputs)  # the generator moves on ...
    assert not np.array_equal(first, second)
    a1.reset()  # ... and reset reseeds it
    assert np.array_equal(first, a1.act(*inputs))


def test_median_of_samples(run_dir, inputs):
    ctrl = DiffusionController.from_pretrained(run_dir, steps=3, samples=5, seed=1)
    a = ctrl.act(*inputs)
    assert a.shape == (3, N, N)
    # same noise drawn as one batch of 5 x 3 windows: the median over the 5 copies
    ctrl.samples = 1
    ctrl.reset()
    raw = ctrl.act(*(np.concatenate([x] * 5) for x in inputs))  # 15 windows, clipped single samples
    np.testing.assert_allclose(a, np.median(raw.reshape(5, 3, N, N), axis=0), atol=1e-6)


def test_cautious_combination_is_the_error_minimising_action_under_an_unknown_gain(run_dir, inputs):
    """``combine="cautious"``: samples ``a_i = d / b_i`` (the action that would be exact for gain ``b_i``) give
    ``d * sum b_i / sum b_i^2``, which minimises the mean of ``(b_i a - d)^2`` over the samples, below the
    median's and the plain mean's; identical samples give that sample; an unknown rule is refused."""
    from diffusion.controller import combine_samples

    rng = np.random.default_rng(3)
    b = torch.from_numpy(rng.uniform(0.4, 2.0, (16, 5, 7)))  # 16 samples of the gain, per cell
    d = torch.from_numpy(rng.uniform(0.1, 0.5, (5, 7)) * rng.choice([-1.0, 1.0], (5, 7)))  # |a| >> the 1e-3 floor
    a = (d / b).float()
    got = combine_samples(a, "cautious").double()
    want = d * b.sum(0) / (b ** 2).sum(0)
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-6)
    err = lambda x: ((b * x - d) ** 2).mean(0)  # noqa: E731
    for other in (combine_samples(a, "median").double(), a.double().mean(0)):
        assert bool((err(got) <= err(other) + 1e-12).all()) and float(err(got).sum()) < float(err(other).sum())
    same = DiffusionController.from_pretrained(run_dir, steps=3, samples=4, combine="cautious", init_noise=0.0)
    one = DiffusionController.from_pretrained(run_dir, steps=3, init_noise=0.0)
    np.testing.assert_allclose(same.act(*inputs), one.act(*inputs), atol=1e-5)
    with pytest.raises(InputError, match="unknown combine 'mean'"):
        DiffusionController.from_pretrained(run_dir, samples=4, combine="mean")


def test_ddpm_and_replacement_run(tmp_path, inputs):
    run = _save_random_run(tmp_path / "full", mode="full", T=20)
    ctrl = DiffusionController.from_pretrained(run, sampler="ddpm")  # full 20-step schedule
    assert ctrl.conditioning == "replacement"
    assert ctrl.act(*inputs).shape == (3, N, N)
    resampled = DiffusionController.from_pretrained(run, sampler="ddim", steps=4, resample=2, jump_length=2)
    assert resampled.act(*inputs).shape == (3, N, N)


def test_governor_limits_the_requested_step(tmp_path, inputs):
    run = _save_random_run(tmp_path / "gov", step_p95=0.05)
    s_prev, a_prev, s, _ = inputs
    far = s + 1.0
    gov = DiffusionController.from_pretrained(run, governor=True)
    win = gov.window(s_prev, a_prev, s, far)
    np.testing.assert_allclose(win[:, CHANNELS.index("s_next")], s + 0.05, atol=1e-6)
    plain = DiffusionController.from_pretrained(run)
    np.testing.assert_allclose(plain.window(s_prev, a_prev, s, far)[:, CHANNELS.index("s_next")], far)


def test_history_buffer(tmp_path, inputs):
    run = _save_random_run(tmp_path / "hist", history=2)
    ctrl = DiffusionController.from_pretrained(run, steps=2)
    ch = ctrl.channels
    assert ch[5:] == ("s_prev2", "a_prev2", "s_prev3", "a_prev3")
    s_prev, a_prev, s, sp = inputs
    w1 = ctrl.window(s_prev, a_prev, s, sp)  # episode start: earliest state, zero action
    np.testing.assert_array_equal(w1[:, ch.index("s_prev2")], s_prev)
    assert not w1[:, ch.index("a_prev2")].any()
    w2 = ctrl.window(s, a_prev * 0.5, s + 1, sp)
    np.testing.assert_array_equal(w2[:, ch.index("s_prev2")], s_prev)  # s_{t-2} = last call's s_{t-1}
    np.testing.assert_array_equal(w2[:, ch.index("a_prev2")], a_prev)
    np.testing.assert_array_equal(w2[:, ch.index("s_prev3")], s_prev)  # before the start: earliest state
    assert ctrl.act(s + 1, a_prev, s + 2, sp).shape == (3, N, N)
    with pytest.raises(InputError, match="reset"):
        ctrl.act(s[:2], a_prev[:2], s[:2], sp[:2])
    ctrl.reset(2)
    assert ctrl.act(s[:2], a_prev[:2], s[:2], sp[:2]).shape == (2, N, N)


def test_input_errors(run_dir, inputs):
    ctrl = DiffusionController.from_pretrained(run_dir, steps=2)
    s_prev, a_prev, s, sp = inputs
    with pytest.raises(InputError, match="trained on 8x8"):
        ctrl.act(np.zeros((3, 4, 4), np.float32), a_prev[:, :4, :4], s[:, :4, :4], sp[:, :4, :4])
    with pytest.raises(InputError, match=r"shape \(B, N, N\)"):
        ctrl.act(s_prev[0], a_prev[0], s[0], sp[0])
    with pytest.raises(InputError, match="float"):
        ctrl.act(s_prev.astype(np.int64), a_prev, s, sp)
    with pytest.raises(InputError, match="one shape"):
        ctrl.act(s_prev, a_prev[:2], s, sp)
    bad = sp.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(InputError, match="NaN"):
        ctrl.act(s_prev, a_prev, s, bad)
    with pytest.raises(InputError, match="unknown sampler"):
        DiffusionController.from_pretrained(run_dir, sampler="euler")
    with pytest.raises(InputError, match="samples"):
        DiffusionController.from_pretrained(run_dir, samples=0)
    with pytest.raises(InputError):
        DiffusionController.from_pretrained(run_dir.parent / "missing")


def test_trained_conditioning_needs_a_conditional_model(tmp_path):
    run = _save_random_run(tmp_path / "full", mode="full")
    with pytest.raises(InputError, match="replacement"):
        DiffusionController.from_pretrained(run, conditioning="trained")


# -- python -m diffusion sample ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def data_file(tmp_path_factory):
    return write_gain_dataset(tmp_path_factory.mktemp("data") / "d.h5", plants=1, runs=3, steps=6, grid=N, seed=3)


def _cli(*args):
    """``python -m diffusion sample ARGS`` in this process (a subprocess run is in the last test)."""
    import contextlib
    import io

    from diffusion.__main__ import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["sample", *map(str, args)])
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def test_sample_command_writes_windows_and_settings(run_dir, data_file, tmp_path):
    out = tmp_path / "s.h5"
    res = _cli("--model", run_dir, "--data", data_file, "--known", "s_prev,a_prev,s,s_next", "--sampler", "ddim",
               "--steps", 3, "--out", out, "--limit", 7, "--seed", 5)
    assert res.returncode == 0, res.stderr
    assert "wrote" in res.stdout and "corr" in res.stdout
    with h5py.File(out) as f:
        gen, true = f["generated"][...], f["windows"][...]
        attrs = dict(f.attrs)
        assert f["index"].shape == (7, 2)
    assert gen.shape == true.shape == (7, 5, N, N)
    with h5py.File(data_file) as f:
        np.testing.assert_array_equal(true, f["windows"][:7])
    known = [CHANNELS.index(c) for c in ("s_prev", "a_prev", "s", "s_next")]
    np.testing.assert_array_equal(gen[:, known], true[:, known])
    assert np.abs(gen[:, 3]).max() <= 1.0
    assert (attrs["sampler"], int(attrs["steps"]), attrs["known"], int(attrs["seed"])) == ("ddim", 3, "s_prev,a_prev,s,s_next", 5)
    assert attrs["conditioning"] == "trained" and attrs["model"] == str(run_dir)
    assert "torch" in json.loads(attrs["versions"])
    assert [p.name for p in tmp_path.iterdir()] == ["s.h5"]  # no temporary file left
    again = tmp_path / "again.h5"
    assert _cli("--model", run_dir, "--data", data_file, "--steps", 3, "--out", again, "--limit", 7, "--seed", 5).returncode == 0
    with h5py.File(again) as f:
        np.testing.assert_array_equal(f["generated"][...], gen)  # same seed, same windows


def test_sample_unconditional(tmp_path):
    run = _save_random_run(tmp_path / "full", mode="full", T=20)
    out = tmp_path / "u.h5"
    from diffusion.sample_cli import main

    assert main(["--model", str(run), "--known", "none", "--count", "5", "--steps", "3", "--out", str(out)]) == 0
    with h5py.File(out) as f:
        assert f["generated"].shape == (5, 5, N, N) and "windows" not in f
        assert f.attrs["conditioning"] == "none" and f.attrs["known"] == "none"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--known", "s,bogus"], "unknown channel 'bogus'"),
        (["--known", "none"], "needs --count"),
        (["--steps", "5000"], "exceeds"),
    ],
)
def test_sample_command_bad_input(run_dir, data_file, tmp_path, extra, message):
    args = ["--model", run_dir, "--out", tmp_path / "x.h5", *extra]
    if "none" not in extra:
        args += ["--data", data_file]
    res = _cli(*args)
    assert res.returncode == 2
    assert message in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.h5").exists()


def test_sample_command_missing_model_and_grid(tmp_path, data_file):
    res = subprocess.run([sys.executable, "-m", "diffusion", "sample", "--model", str(tmp_path / "nope"),
                          "--data", str(data_file), "--out", str(tmp_path / "x.h5")],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    other = write_gain_dataset(tmp_path / "d4.h5", plants=1, runs=2, steps=4, grid=4, seed=0)
    run = _save_random_run(tmp_path / "r8")
    res = _cli("--model", run, "--data", other, "--out", tmp_path / "x.h5")
    assert res.returncode == 2 and "grid 4" in res.stderr


def test_opening_windows_are_the_windows_the_controller_feeds_its_model(tmp_path, data_file):
    """``load_data(..., opening=True)``: the windows of a run's first H steps too, each equal, channel for
    channel, to the window ``DiffusionController.window`` builds at that call of a replay of the run (the
    steps before the start filled with s_0 and a zero action), read from memory or lazily from HDF5; the
    later windows are the ones without the option."""
    from diffusion.data import load_data

    run = _save_random_run(tmp_path / "hist", history=2)
    ctrl = DiffusionController.from_pretrained(run, steps=2)
    known = [i for i, c in enumerate(ctrl.channels) if c != "a"]
    with h5py.File(data_file) as f:
        states, actions = f["states"][...], f["actions"][...]
    T = actions.shape[1]
    for in_memory in (True, False):
        data = load_data(data_file, history=2, target="s_next", val_fraction=0, opening=True, in_memory=in_memory)
        plain = load_data(data_file, history=2, target="s_next", val_fraction=0, in_memory=in_memory)
        assert len(data.train) == len(plain.train) + 2 * len(plain.train.runs)
        for r in data.train.runs:
            w, w_plain = data.train.run_windows(int(r)), plain.train.run_windows(int(r))
            np.testing.assert_array_equal(w[2:], w_plain)
            s, a = states[r][:, None], actions[r][:, None]
            ctrl.reset(1)
            for t in range(1, T):
                fed = ctrl.window(s[t - 1], a[t - 1], s[t], s[t + 1])  # hindsight: s_next holds s_{t+1}
                np.testing.assert_array_equal(fed[0, known], w[t - 1, known])
            assert not w[0, ctrl.channels.index("a_prev3")].any() and not w[1, ctrl.channels.index("a_prev3")].any()
    with pytest.raises(InputError, match="history"):
        load_data(data_file, history=-1, opening=True)
