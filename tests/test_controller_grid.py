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


def test_cell_preset_acts_cell_by_cell_on_any_grid(tmp_path):
    """``--preset cell`` (a per-cell MLP denoiser): saved and loaded like a UNet run; each cell's action depends on
    its own channels only, so the model trained on 8x8 acts on any N and a cell's action does not change when
    another cell's inputs do."""
    channels = channel_names(0)
    torch.manual_seed(0)
    net = make_unet("cell", len(channels), 8)
    meta = {"mode": "fixed-target", "channels": list(channels), "known": [c for c in channels if c != "a"],
            "grid": 8, "preset": "cell", "norm": {"mean": [0.0] * 5, "std": [0.3] * 5}, "target": "s_next",
            "step_p95": 0.05, "history": 0, "seed": 0, "step": 0, "config": {}, "versions": {}}
    rd = save_run(tmp_path / "cell", net, DDPMScheduler(num_train_timesteps=100), meta)
    assert type(load_run(rd).unet).__name__ == "CellMLPDenoiser"
    ctrl = DiffusionController.from_pretrained(rd, steps=1, grid=None, seed=0)  # DDIM-1: no noise draw after x_T
    x = _inputs(2, 12)  # N = 12: not a multiple of any UNet preset's down-sampling but 2 and 4
    a = ctrl.act(*x)
    assert a.shape == (2, 12, 12) and np.isfinite(a).all() and a.std() > 0
    y = [v.copy() for v in x]
    y[2][:, 5, 7] += 0.5  # another state in one cell
    b = DiffusionController.from_pretrained(rd, steps=1, grid=None, seed=0).act(*y)  # same seed: same noise
    changed = np.argwhere(np.abs(b - a).max(axis=0) > 0)
    assert changed.tolist() == [[5, 7]]
    with pytest.raises(InputError, match="--network mlp"):
        from diffusion.regression import RegressionConfig, train_regression

        train_regression(RegressionConfig(data=str(tmp_path / "none.h5"), out=str(tmp_path / "r"), preset="cell"))


def test_cell_preset_trains_and_resumes_like_a_unet(tmp_path):
    from _tiny_data import write_tiny_dataset
    from diffusion.train import TrainConfig, train

    data = write_tiny_dataset(tmp_path / "d.h5", runs=8, steps=12, grid=8, setpoints=True)
    base = dict(data=str(data), preset="cell", batch_size=16, lr=1e-3, val_every=0, progress=False,
                checkpoint_every=2, prediction="v_prediction")
    whole = train(TrainConfig(out=str(tmp_path / "whole"), steps=4, **base))
    train(TrainConfig(out=str(tmp_path / "part"), steps=2, **base))
    resumed = train(TrainConfig(out=str(tmp_path / "part"), steps=4, resume=True, **base))
    assert resumed.step == 4 and resumed.train_loss == pytest.approx(whole.train_loss, rel=1e-5)
    run = load_run(tmp_path / "part")
    assert type(run.unet).__name__ == "CellMLPDenoiser" and run.config["preset"] == "cell"


@pytest.mark.parametrize("preset", ["cell", "cell-nbr", "cell-global"])
def test_cell_preset_gemm_forward_equals_its_conv_reference(preset):
    """The cell denoiser's batched-GEMM forward (the fast path) gives the 1 x 1-convolution network's values and
    gradients, in training and inference mode and for a channels-last input."""
    import torch

    from diffusion.presets import make_unet

    torch.manual_seed(0)
    net = make_unet(preset, 5, 8)
    x = torch.randn(3, 5, 12, 12)
    t = torch.tensor([5, 400, 999])
    ref = net.forward_conv(x, t)
    fast = net(x, t).sample
    assert fast.shape == ref.shape and torch.allclose(fast, ref, atol=1e-5)
    g_ref = torch.autograd.grad(ref.square().sum(), net.inp.weight)[0]
    g_fast = torch.autograd.grad(net(x, t).sample.square().sum(), net.inp.weight)[0]
    assert torch.allclose(g_fast, g_ref, rtol=1e-4, atol=1e-5)
    with torch.inference_mode():
        cl = net(x.contiguous(memory_format=torch.channels_last), torch.tensor(999)).sample
        assert torch.allclose(cl, net.forward_conv(x, torch.tensor(999)), atol=1e-5)


@pytest.mark.parametrize("boundary,padding", [("periodic", "circular"), ("zero-flux", "replicate")])
def test_neighbour_means_carry_a_diffusion_grids_coupling(boundary, padding):
    """``cell-nbr``'s extra channels hold what the coupling is made of: on a diffusion plant, ``W y`` equals
    ``4 c (neighbour_mean(y) - y)`` to 1e-9, for both boundaries; and a cell's output depends on its neighbours."""
    from datagen import make_plant
    from diffusion.cellnet import neighbour_mean

    plant = make_plant("diffusion", 6, "first-order", rng=0, boundary=boundary)
    y = np.random.default_rng(1).standard_normal((2, 6, 6))
    Wy = np.stack([np.asarray(plant.W @ v.ravel()).reshape(6, 6) for v in y])
    nb = neighbour_mean(torch.from_numpy(y)[:, None], padding)[:, 0].numpy()
    np.testing.assert_allclose(Wy, 4 * plant.coupling * (nb - y), atol=1e-9)
    torch.manual_seed(0)
    net = make_unet("cell-nbr", 5, 6)
    x = torch.zeros(1, 5, 6, 6)
    x2 = x.clone()
    x2[0, 2, 0, 1] = 1.0  # the right-hand neighbour of cell (0, 0)
    with torch.no_grad():
        d = (net(x2, torch.tensor(10)).sample - net(x, torch.tensor(10)).sample).abs()[0].sum(0)
    assert d[0, 0] > 0 and d[3, 3] == 0


def test_grid_moments_hold_the_five_channel_limits_inner_products():
    """``cell-global``'s extra channels are the grid means of every channel and every product of two, the same in
    every cell; so the inner products of the five-channel limit (``<s - c s_prev, s_next - c s>``) are linear in
    them; and any cell's change moves every cell's output."""
    from diffusion.cellnet import grid_moments

    x = torch.from_numpy(np.random.default_rng(3).standard_normal((2, 5, 4, 6)))
    m = grid_moments(x)
    assert m.shape == (2, 5 + 15, 4, 6) and torch.equal(m[:, :, 0, 0], m[:, :, 3, 5])
    flat = x.reshape(2, 5, -1).numpy()
    pairs = [(i, j) for i in range(5) for j in range(i, 5)]
    want = np.concatenate([flat.mean(2), np.stack([(flat[:, i] * flat[:, j]).mean(1) for i, j in pairs], 1)], 1)
    np.testing.assert_allclose(m[:, :, 0, 0].numpy(), want, atol=1e-12)
    c, (sp, s, sn) = 0.9, (1, 2, 4)
    inner = ((flat[:, s] - c * flat[:, sp]) * (flat[:, sn] - c * flat[:, s])).mean(1)
    k = {p: 5 + n for n, p in enumerate(pairs)}
    lin = m[:, k[(s, sn)], 0, 0] - c * m[:, k[(s, s)], 0, 0] - c * m[:, k[(sp, sn)], 0, 0] + c * c * m[:, k[(sp, s)], 0, 0]
    np.testing.assert_allclose(lin.numpy(), inner, atol=1e-12)
    torch.manual_seed(0)
    net = make_unet("cell-global", 5, 6)
    x = torch.zeros(1, 5, 6, 6)
    x2 = x.clone()
    x2[0, 2, 5, 5] = 1.0  # the far corner
    with torch.no_grad():
        d = (net(x2, torch.tensor(10)).sample - net(x, torch.tensor(10)).sample).abs()[0].sum(0)
    assert d[0, 0] > 0


def test_init_noise_zero_is_one_deterministic_point_estimate(run_dir):
    """``init_noise=0``: DDIM starts at the prior's mean, so the action no longer depends on the seed, and k samples
    agree (to the rounding of a larger batch); ``init_noise`` outside [0, 1] is refused."""
    x = np.random.default_rng(0).standard_normal((2, 8, 8)).astype(np.float32) * 0.3
    acts = [DiffusionController.from_pretrained(run_dir, init_noise=0.0, seed=s, samples=k).act(x, 0 * x, x, x)
            for s, k in ((0, 1), (7, 1), (3, 5))]
    assert np.array_equal(acts[0], acts[1]) and np.allclose(acts[0], acts[2], atol=1e-5)  # k x B: another GEMM shape
    noisy = [DiffusionController.from_pretrained(run_dir, seed=s).act(x, 0 * x, x, x) for s in (0, 7)]
    assert not np.array_equal(noisy[0], noisy[1])
    with pytest.raises(InputError, match="init_noise"):
        DiffusionController.from_pretrained(run_dir, init_noise=1.5)
