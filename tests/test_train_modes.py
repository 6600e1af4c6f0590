"""The three training modes of DESIGN §5: what reaches the network, what carries the loss, that it learns."""

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler

from _tiny_data import write_tiny_dataset
from diffusion.data import load_data
from diffusion.presets import make_unet
from diffusion.conditioning import Replacement, conditioning_input, known_mask, known_timesteps, loss_mask
from diffusion.train import diffusion_loss

KNOWN = ("s_prev", "a_prev", "s", "s_next")


@pytest.fixture(scope="module")
def batch(tmp_path_factory):
    """A fixed normalised batch (16, 5, 8, 8), its noise and timesteps, the known mask, a scheduler."""
    d = load_data(write_tiny_dataset(tmp_path_factory.mktemp("m") / "m.h5", runs=6, steps=10, grid=8))
    x = d.train.__getitems__(np.arange(16))
    x0 = (x - torch.tensor(d.mean, dtype=torch.float32).view(1, -1, 1, 1)) / torch.tensor(d.std, dtype=torch.float32).view(1, -1, 1, 1)
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(x0.shape, generator=g)
    t = torch.randint(0, 1000, (16,), generator=g)
    return x0, noise, t, known_mask(d.channels, KNOWN), DDPMScheduler(num_train_timesteps=1000)


@pytest.mark.parametrize("mode", ["full", "fixed-target", "noisy-target"])
def test_each_mode_drives_the_loss_down_on_a_fixed_batch(batch, mode):
    x0, noise, t, known, sch = batch
    torch.manual_seed(0)
    unet = make_unet("tiny", 5, 8)
    opt = torch.optim.AdamW(unet.parameters(), lr=2e-3)
    losses = []
    for _ in range(20):
        loss = diffusion_loss(unet, x0, noise, t, known, mode, sch, torch.Generator().manual_seed(1))
        losses.append(loss.item())
        loss.backward()
        opt.step()
        opt.zero_grad()
    assert 0.7 < losses[0] < 1.5  # an untrained net predicts noise of unit variance badly
    assert losses[-1] < 0.25 * losses[0], losses


class _Spy(torch.nn.Module):
    """Wraps a UNet: records its input and adds ``shift`` to its output (to move one channel's prediction)."""

    def __init__(self, unet, shift=None):
        super().__init__()
        self.unet, self.shift, self.seen = unet, shift, None

    def forward(self, x, t):
        self.seen = x.detach().clone()
        out = self.unet(x, t)
        if self.shift is not None:
            out.sample = out.sample + self.shift
        return out


def test_fixed_target_known_channels_enter_clean_and_carry_no_loss(batch):
    x0, noise, t, known, sch = batch
    torch.manual_seed(0)
    unet = make_unet("tiny", 5, 8)
    hook_inputs = []
    handle = unet.register_forward_pre_hook(lambda mod, args: hook_inputs.append(args[0].detach().clone()))
    loss = diffusion_loss(unet, x0, noise, t, known, "fixed-target", sch)
    handle.remove()
    x_in = hook_inputs[0]
    assert torch.equal(x_in[:, known], x0[:, known])  # exactly clean, at every noise level
    a = ~known
    assert torch.allclose(x_in[:, a], sch.add_noise(x0, noise, t)[:, a])
    assert (x_in[:, a] - x0[:, a]).abs().mean() > 0.3
    # loss and gradient do not change when only the known channels' noise prediction changes
    loss.backward()
    grads = [p.grad.clone() for p in unet.parameters()]
    unet.zero_grad()
    shift = torch.zeros(1, 5, 1, 1)
    shift[0, known] = 3.0
    spy = _Spy(unet, shift)
    loss2 = diffusion_loss(spy, x0, noise, t, known, "fixed-target", sch)
    assert loss2.item() == pytest.approx(loss.item(), rel=1e-6)
    loss2.backward()
    for g1, p in zip(grads, unet.parameters()):
        torch.testing.assert_close(p.grad, g1, rtol=1e-5, atol=1e-7)
    # ... while in `full` the same shift costs ~9 (3^2) on 4 of 5 channels
    full = diffusion_loss(unet, x0, noise, t, known, "full", sch).item()
    full_shifted = diffusion_loss(spy, x0, noise, t, known, "full", sch).item()
    assert full_shifted - full > 5.0
    assert loss_mask(known, "full").all() and torch.equal(loss_mask(known, "noisy-target"), ~known)


def test_noisy_target_noises_known_channels_less(batch):
    x0, noise, _, known, sch = batch
    t = torch.full((16,), 800)
    x_in = conditioning_input(x0, noise, t, known, "noisy-target", sch, torch.Generator().manual_seed(2))
    err = (x_in - x0).abs().mean(dim=(0, 2, 3))
    assert err[known].max() < 0.6 * err[~known].min(), err
    # t_k = floor(r t), r ~ U(0, 0.5): never above t/2, mean t/4
    tk = known_timesteps(torch.full((20000,), 800), 0.5, torch.Generator().manual_seed(3))
    assert tk.max() <= 400 and tk.float().mean().item() == pytest.approx(200, rel=0.03)
    # known channels enter exactly at level t_k (clean where t_k = 0), the unknown ones at t
    g = torch.Generator().manual_seed(4)
    tk = known_timesteps(t, 0.5, g)
    x_in = conditioning_input(x0, noise, t, known, "noisy-target", sch, torch.Generator().manual_seed(4))
    torch.testing.assert_close(x_in[:, known], sch.add_noise(x0, noise, tk)[:, known])
    torch.testing.assert_close(x_in[:, ~known], sch.add_noise(x0, noise, t)[:, ~known])
    # the loss is on the unknown channel only, as in fixed-target
    torch.manual_seed(0)
    unet = make_unet("tiny", 5, 8)
    shift = torch.zeros(1, 5, 1, 1)
    shift[0, known] = 3.0
    a = diffusion_loss(unet, x0, noise, t, known, "noisy-target", sch, torch.Generator().manual_seed(5)).item()
    b = diffusion_loss(_Spy(unet, shift), x0, noise, t, known, "noisy-target", sch, torch.Generator().manual_seed(5)).item()
    assert a == pytest.approx(b, rel=1e-6)


def test_sampling_inputs_of_the_shared_helper(batch):
    """At sampling (x_t given) the unknown channels pass through; known ones: clean, or noised (replace)."""
    x0, noise, t, known, sch = batch
    x_t = torch.randn_like(x0)
    for mode in ("fixed-target", "noisy-target"):
        x_in = conditioning_input(x0, noise, t, known, mode, sch, x_t=x_t)
        assert torch.equal(x_in[:, known], x0[:, known]) and torch.equal(x_in[:, ~known], x_t[:, ~known])
    x_in = Replacement(x0, known, sch, torch.Generator().manual_seed(6)).network_input(x_t, t)
    torch.testing.assert_close(x_in[:, known], sch.add_noise(x0, torch.randn(x0.shape, generator=torch.Generator().manual_seed(6)), t)[:, known])
    assert torch.equal(x_in[:, ~known], x_t[:, ~known])


def test_noisy_target_trains_the_clean_level_a_fixed_share_of_the_time(batch):
    """Issue 12: sampling feeds the known channels clean; with clean_share the training sees that level often."""
    x0, noise, _, known, sch = batch
    t = torch.full((16,), 800)
    shares = []
    for share in (0.0, 0.5):
        clean = 0
        for seed in range(40):
            x_in = conditioning_input(x0, noise, t, known, "noisy-target", sch, torch.Generator().manual_seed(seed),
                                      clean_share=share)
            clean += int((x_in[:, known] == x0[:, known]).flatten(1).all(dim=1).sum())
        shares.append(clean / (40 * 16))
    assert shares[0] < 0.02 and shares[1] == pytest.approx(0.5, abs=0.08), shares
    from diffusion.train import TrainConfig

    assert TrainConfig().noisy_target_clean_share == 0.5


@pytest.mark.parametrize("kind", ["epsilon", "sample", "v_prediction"])
def test_the_loss_is_zero_for_the_exact_prediction_of_its_type_and_learns(batch, kind):
    # A network that outputs exactly what --prediction names has zero loss on the a channel; the tiny UNet
    # drives the loss of each type down on a fixed batch.
    x0, noise, t, known, _ = batch
    sch = DDPMScheduler(num_train_timesteps=1000, prediction_type=kind)
    abar = sch.alphas_cumprod[t].view(-1, 1, 1, 1)
    exact = {"epsilon": noise, "sample": x0, "v_prediction": abar.sqrt() * noise - (1 - abar).sqrt() * x0}[kind]

    class Exact(torch.nn.Module):
        def forward(self, x, tt):
            return type("Out", (), {"sample": exact})()

    assert diffusion_loss(Exact(), x0, noise, t, known, "fixed-target", sch).item() < 1e-10
    torch.manual_seed(0)
    unet = make_unet("tiny", 5, 8)
    opt = torch.optim.AdamW(unet.parameters(), lr=2e-3)
    losses = []
    for _ in range(20):
        loss = diffusion_loss(unet, x0, noise, t, known, "fixed-target", sch)
        losses.append(loss.item())
        loss.backward()
        opt.step()
        opt.zero_grad()
    assert losses[-1] < 0.5 * losses[0], losses
