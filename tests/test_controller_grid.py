"""Train small, control large (issue 12, item 2): a model trained on N = 8 acts on N = 16 and 32."""

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler

from datagen.errors import InputError
from diffusion import DiffusionController
from diffusion.data import channel_names
from diffusion.presets import make_unet
from diffusion.run import load_run, save_run


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    channels = channel_names(0)
    torch.manual_seed(0)
    unet = make_unet("tiny", len(channels), 8)
    meta = {"mode": "fixed-target", "channels": list(channels), "known": [c for c in channels if c != "a"],
            "grid": 8, "preset": "tiny", "norm": {"mean": [0.0] * 5, "std": [0.3] * 5}, "target": "s_next",
            "step_p95": 0.05, "history": 0, "seed": 0, "step": 0, "config": {}, "versions": {}}
    return save_run(tmp_path_factory.mktemp("run") / "ft", unet, DDPMScheduler(num_train_timesteps=100), meta)


@pytest.fixture(scope="module")
def run(run_dir):
    return load_run(run_dir)


def _inputs(B, n, seed=0):
    rng = np.random.default_rng(seed)
    s_prev, s, sp = (rng.normal(0, 0.3, (B, n, n)).astype(np.float32) for _ in range(3))
    return s_prev, rng.uniform(-1, 1, (B, n, n)).astype(np.float32), s, sp


def _tiles(x, g):
    B, n, _ = x.shape
    nt = n // g
    return x.reshape(B, nt, g, nt, g).transpose(0, 1, 3, 2, 4).reshape(B * nt * nt, g, g)


def test_default_controller_keeps_its_trained_grid(run_dir):
    ctrl = DiffusionController.from_pretrained(run_dir, steps=2)
    with pytest.raises(InputError, match="trained on 8x8"):
        ctrl.act(*_inputs(2, 16))


@pytest.mark.parametrize("n", [16, 32])
def test_grid_none_acts_on_larger_grids(run_dir, n):
    ctrl = DiffusionController.from_pretrained(run_dir, steps=2, grid=None)
    a = ctrl.act(*_inputs(2, n))
    assert a.shape == (2, n, n) and a.dtype == np.float32 and np.abs(a).max() <= 1
    assert a.std() > 0.05  # a real action field, not a constant
    with pytest.raises(InputError, match="multiple of 2"):
        ctrl.act(*_inputs(2, 15))


def test_tiling_equals_the_model_on_each_tile(run):
    """Tiled at N = 16, the controller does exactly what it does on the four 8x8 tiles as a batch."""
    x = _inputs(3, 16, seed=4)
    big = DiffusionController(run, steps=3, grid=None, tiling=True, samples=3, seed=5)
    small = DiffusionController(run, steps=3, samples=3, seed=5)
    big.reset(3)
    small.reset(12)
    for _ in range(2):  # two steps: the generator moves on the same way
        np.testing.assert_array_equal(_tiles(big.act(*x), 8), small.act(*(_tiles(v, 8) for v in x)))
    # whole-grid (no tiling) sampling differs: the UNet sees across tile borders
    conv = DiffusionController(run, steps=3, grid=None, samples=3, seed=5)
    big.reset(3)
    assert not np.allclose(conv.act(*x), big.act(*x))
    with pytest.raises(InputError, match="multiple of 8"):
        big.act(*_inputs(1, 12))
