"""A briefly trained model (diffusion.train, tiny preset) as a controller on held-out windows.

Data: ``independent`` grid of ``gain`` cells (datagen.make_plant; pole fixed, so a_t is identifiable,
DESIGN §8), N = 8, random actions; training on 8 plants x 16 runs x 24 steps, held out: 2 fresh plants
(new gain fields) x 4 runs. Metrics as DESIGN §6: Pearson r of â_t and a_t over all cells, precision@5%
= share of cells with |â - a| <= 0.1.

Measured (2 CPU cores, seed 0; bars are set below them with margin for seed/platform noise):

| training | sampler | corr (1 sample) | corr (median of 5) | precision@5% (median of 5) |
|---|---|---|---|---|
| 300 steps, lr 5e-3 (default test, 30-120 s) | DDIM-10 | 0.674 | 0.900 | 0.443 |
| 3000 steps, lr 2e-3 (slow test, ~20 min on a busy machine) | DDIM-10 | 0.945 | 0.972 | 0.594 (0.541 for 1 sample) |
| same model | DDPM-1000, 1 sample, 40 windows | 0.957 | | 0.506 |
| 3000 steps, mode ``full``, by replacement (slow test) | DDIM-10 (+ RePaint r=3) | | 0.067 (0.102) | 0.10 |
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from _gain_data import write_gain_dataset
from diffusion import DiffusionController
from diffusion.train import TrainConfig, train

N = 8


def _metrics(a_hat, a):
    return float(np.corrcoef(a_hat.ravel(), a.ravel())[0, 1]), float(np.mean(np.abs(a_hat - a) <= 0.1))


def _train(tmp, steps, lr, mode="fixed-target"):
    data = write_gain_dataset(tmp / "train.h5", plants=8, runs=16, steps=24, grid=N, seed=0)
    cfg = TrainConfig(data=str(data), out=str(tmp / "run"), mode=mode, preset="tiny", steps=steps, lr=lr,
                      batch_size=64, ema_decay=0.99, val_every=0, checkpoint_every=10**9, progress=False,
                      device="cpu", seed=0)
    train(cfg)
    return tmp / "run"


@pytest.fixture(scope="module")
def held_out(tmp_path_factory):
    path = write_gain_dataset(tmp_path_factory.mktemp("heldout") / "test.h5", plants=2, runs=4, steps=24, grid=N,
                              seed=1)
    with h5py.File(path) as f:
        return path, f["windows"][...]


@pytest.fixture(scope="module")
def brief_run(tmp_path_factory):
    return _train(tmp_path_factory.mktemp("brief"), steps=300, lr=5e-3)


def test_brief_model_recovers_the_action(brief_run, held_out):
    _, w = held_out
    single = DiffusionController.from_pretrained(brief_run, sampler="ddim", steps=10, seed=0)
    corr1, _ = _metrics(single.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]), w[:, 3])
    median = DiffusionController.from_pretrained(brief_run, sampler="ddim", steps=10, samples=5, seed=0)
    a_hat = median.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4])
    corr5, prec5 = _metrics(a_hat, w[:, 3])
    print(f"brief model: corr 1 sample {corr1:.3f}, median of 5 {corr5:.3f}, precision@5% {prec5:.3f}")
    assert corr1 > 0.55  # measured 0.67
    assert corr5 > 0.80  # measured 0.90: the median of 5 samples removes most sampling noise
    assert prec5 > 0.30  # measured 0.443 (zero action scores ~0.10)
    zero_prec = float(np.mean(np.abs(w[:, 3]) <= 0.1))
    assert prec5 > 2 * zero_prec
    # bfloat16 UNet (the speed option): same seed, same noise, actions within a few hundredths
    fast = DiffusionController.from_pretrained(brief_run, sampler="ddim", steps=10, seed=0, unet_dtype="bfloat16")
    single.reset()
    diff = np.abs(fast.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]) - single.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]))
    print(f"bf16 vs fp32: mean |diff| {diff.mean():.4f}, 99th pct {np.percentile(diff, 99):.4f}")
    assert diff.mean() < 0.05


def test_sample_command_on_held_out_windows(brief_run, held_out, tmp_path):
    from diffusion.sample_cli import SampleFileConfig, sample_file

    path, w = held_out
    out = tmp_path / "s.h5"
    summary = sample_file(SampleFileConfig(model=str(brief_run), data=str(path), out=str(out), steps=10, limit=92))
    with h5py.File(out) as f:
        gen, true = f["generated"][...], f["windows"][...]
    corr, prec = _metrics(gen[:, 3], true[:, 3])
    assert summary["corr_a"] == pytest.approx(corr)
    assert corr > 0.55  # one sample per window, as the controller's single-sample number above


@pytest.mark.slow
def test_long_training_model(tmp_path, held_out):
    run = _train(tmp_path, steps=3000, lr=2e-3)
    _, w = held_out
    results = {}
    for k in (1, 5):
        ctrl = DiffusionController.from_pretrained(run, sampler="ddim", steps=10, samples=k, seed=0)
        results[k] = _metrics(ctrl.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]), w[:, 3])
    ddpm = DiffusionController.from_pretrained(run, sampler="ddpm", seed=0)
    results["ddpm"] = _metrics(ddpm.act(w[:40, 0], w[:40, 1], w[:40, 2], w[:40, 4]), w[:40, 3])
    print("long model (corr, precision@5%):", results)
    assert results[1][0] > 0.88  # measured 0.945
    assert results[5][0] > 0.93  # measured 0.972
    assert results[5][1] > 0.45  # measured 0.594
    assert results["ddpm"][0] > 0.88  # measured 0.957


@pytest.mark.slow
def test_full_model_by_replacement(tmp_path, held_out):
    """A ``full`` model (every channel noised in training) conditioned by replacement, with and without
    RePaint resampling: a measured gap, kept as a test so a fix shows up.

    Measured (3000 steps, same data and held-out windows): corr 0.067 (DDIM-10, median of 5), 0.102 with
    resampling r=3; DDPM-1000 0.13 on 32 windows. Not the sampler: the loop reproduces exact Gaussian
    conditionals (tests/test_sample_loop.py). The model is: its unconditional DDPM windows break the
    cell dynamics (relative residual of g1*a_t - g2*a_(t-1) 0.52, true windows 2e-7), so there is no
    sharp relation for replacement to condition on. The fixed-target model above reaches 0.97.
    """
    run = _train(tmp_path, steps=3000, lr=2e-3, mode="full")
    _, w = held_out
    results = {}
    for label, kw in (("plain", {}), ("resample", {"resample": 3, "jump_length": 1})):
        ctrl = DiffusionController.from_pretrained(run, sampler="ddim", steps=10, samples=5, seed=0, **kw)
        assert ctrl.conditioning == "replacement"
        results[label] = _metrics(ctrl.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]), w[:, 3])
    print("full model by replacement (corr, precision@5%):", results)
    assert 0.0 < results["resample"][0] < 0.5  # the gap: far below fixed-target (0.97); raise the bar when fixed
