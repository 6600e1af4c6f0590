"""The sampling loop (diffusion.sample) against exact Gaussian noise predictors, and its schedules.

For per-pixel Gaussian windows x0 ~ N(0, cov) the noise predictor E[eps | x_t] is known in closed form,
so a correct DDPM loop must reproduce cov, a correct ``trained`` conditioning the exact conditional
N(m, V), and replacement conditioning is known to be approximate (RePaint, 2201.09865) until resampling
harmonises it. Numbers below were measured with these seeds (B = 128, N = 4, 2048 pixels per channel):
DDPM unconditional cov [[0.97, 0.88], [0.88, 0.98]] for [[1, 0.9], [0.9, 1]]; trained conditional corr
0.907, residual std 0.420 (exact 0.436); replacement corr 0.752 without and 0.900 with resampling (r=5).
"""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from diffusers import DDPMScheduler

from datagen.errors import InputError
from diffusion.conditioning import repaint_levels, resolve_conditioning
from diffusion.sample import SamplerConfig, make_scheduler, sample

RHO = 0.9
COV = torch.tensor([[1.0, RHO], [RHO, 1.0]])
KNOWN = torch.tensor([True, False])  # channel 0 known, channel 1 generated
EXACT_STD = (1 - RHO**2) ** 0.5


class GaussianEps(torch.nn.Module):
    """Exact noise predictor for x0 ~ N(0, cov) per pixel (channels mixed), optionally given clean known channels.

    Unknown channels U given known K: x_U | x_K ~ N(m, V), m = S_UK S_KK^-1 x_K; with x_U,t = sqrt(a) x_U +
    sqrt(1-a) eps, E[eps | x_U,t, x_K] = sqrt(1-a) (a V + (1-a) I)^-1 (x_U,t - sqrt(a) m).
    """

    def __init__(self, scheduler, cov, known=None):
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(()))  # the loop reads the device from a parameter
        self.ac = scheduler.alphas_cumprod.double()
        self.cov = cov.double()
        self.known = torch.zeros(cov.shape[0], dtype=torch.bool) if known is None else known

    def forward(self, x, t):
        a = self.ac[int(t)]
        xd = x.double().permute(0, 2, 3, 1)
        K, U, S = self.known, ~self.known, self.cov
        eps = torch.zeros_like(xd)
        if K.any():
            G = S[U][:, K] @ torch.linalg.inv(S[K][:, K])
            m, V = xd[..., K] @ G.T, S[U][:, U] - G @ S[K][:, U]
        else:
            m, V = torch.zeros_like(xd[..., U]), S
        P = torch.linalg.inv(a * V + (1 - a) * torch.eye(int(U.sum()), dtype=torch.float64))
        eps[..., U] = (1 - a).sqrt() * (xd[..., U] - a.sqrt() * m) @ P.T
        return SimpleNamespace(sample=eps.permute(0, 3, 1, 2).float())


@pytest.fixture(scope="module")
def sched():
    # 200 steps (beta_end 0.1 so that abar_T ~ 4e-5, pure noise at T) keeps full-schedule DDPM fast.
    return DDPMScheduler(num_train_timesteps=200, beta_end=0.1)


@pytest.fixture(scope="module")
def x0():
    return torch.randn(128, 2, 4, 4, generator=torch.Generator().manual_seed(0))


def _cond_stats(x0, x):
    k, u = x0[:, 0].ravel(), x[:, 1].ravel()
    return float(torch.corrcoef(torch.stack([k, u]))[0, 1]), float((u - RHO * k).std())


def test_ddpm_reproduces_the_data_covariance(sched):
    x = sample(GaussianEps(sched, COV), sched, None, None, config=SamplerConfig("ddpm"), conditioning="none",
               generator=torch.Generator().manual_seed(1), shape=(128, 2, 4, 4))
    cov = torch.cov(x.permute(1, 0, 2, 3).reshape(2, -1))
    torch.testing.assert_close(cov, COV, atol=0.06, rtol=0)


@pytest.mark.parametrize("mode", ["fixed-target", "noisy-target"])
def test_trained_conditioning_gives_the_exact_conditional(sched, x0, mode):
    x = sample(GaussianEps(sched, COV, KNOWN), sched, x0, KNOWN, mode=mode, config=SamplerConfig("ddpm"),
               conditioning="trained", generator=torch.Generator().manual_seed(1))
    assert torch.equal(x[:, 0], x0[:, 0])  # known channel returned exactly
    corr, resid = _cond_stats(x0, x)
    assert abs(corr - RHO) < 0.02
    assert abs(resid - EXACT_STD) < 0.03


def test_replacement_is_approximate_and_resampling_harmonises(sched, x0):
    full = GaussianEps(sched, COV)
    stats = {}
    for r in (1, 5):
        cfg = SamplerConfig("ddpm", jump_length=1, resample=r)
        x = sample(full, sched, x0, KNOWN, mode="full", config=cfg, conditioning="replacement",
                   generator=torch.Generator().manual_seed(1))
        assert torch.equal(x[:, 0], x0[:, 0])
        stats[r] = _cond_stats(x0, x)
    assert stats[1][0] < 0.82  # plain replacement under-uses the known channel (measured 0.75)
    assert abs(stats[5][0] - RHO) < 0.03  # RePaint resampling recovers the conditional (measured 0.90)
    assert abs(stats[5][1] - EXACT_STD) < 0.04


def test_ddim_conditional_mean_is_right(sched, x0):
    # DDIM-10 is a coarse ODE solver: the conditional mean is right, the spread is smaller than exact
    # (measured residual std 0.32 vs 0.44); the controller uses the mean/median, not the spread.
    x = sample(GaussianEps(sched, COV, KNOWN), sched, x0, KNOWN, mode="fixed-target",
               config=SamplerConfig("ddim", steps=10), conditioning="trained", generator=torch.Generator().manual_seed(1))
    u, k = x[:, 1].ravel(), x0[:, 0].ravel()
    slope = float((u * k).sum() / (k * k).sum())
    assert abs(slope - RHO) < 0.03
    assert 0.2 < float((u - RHO * k).std()) < EXACT_STD + 0.02


def test_seeded_and_batched(sched, x0):
    model = GaussianEps(sched, COV, KNOWN)
    cfg = SamplerConfig("ddim", steps=5, eta=1.0)
    run = lambda seed, x: sample(model, sched, x, KNOWN, mode="fixed-target", config=cfg, conditioning="trained",
                                 generator=torch.Generator().manual_seed(seed))
    a, b, c = run(3, x0), run(3, x0), run(4, x0)
    assert a.shape == x0.shape and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert not torch.allclose(a[:, 1], c[:, 1])


def test_repaint_levels():
    assert repaint_levels(4) == [0, 1, 2, 3, 4]
    # jump 1, resample 2 (Alg. 1 with U = 2): each inner level is redone once
    assert repaint_levels(3, 1, 2) == [0, 1, 0, 1, 2, 1, 2, 3]
    path = repaint_levels(10, 2, 3)
    denoise = sum(b == a + 1 for a, b in zip(path, path[1:]))
    assert path[0] == 0 and path[-1] == 10 and all(abs(b - a) == 1 for a, b in zip(path, path[1:]))
    assert denoise == 10 + 2 * 2 * 4  # jumps at levels 2, 4, 6, 8, two extra passes of two levels each


def test_make_scheduler(sched):
    ddim = make_scheduler(dict(sched.config), SamplerConfig("ddim", steps=10))
    assert len(ddim.timesteps) == 10 and int(ddim.timesteps[0]) == 199  # trailing: starts at pure noise
    assert not ddim.config.clip_sample  # normalised data exceed [-1, 1]
    ddpm = make_scheduler(dict(sched.config), SamplerConfig("ddpm"))
    assert len(ddpm.timesteps) == 200 and not ddpm.config.clip_sample
    with pytest.raises(InputError, match="exceeds"):
        make_scheduler(dict(sched.config), SamplerConfig("ddim", steps=500))


def test_config_and_conditioning_errors():
    with pytest.raises(InputError, match="unknown sampler"):
        SamplerConfig("euler")
    with pytest.raises(InputError, match="steps"):
        SamplerConfig("ddim", steps=0)
    known = ("s_prev", "a_prev", "s", "s_next")
    assert resolve_conditioning("auto", "fixed-target", known, known) == "trained"
    assert resolve_conditioning("auto", "full", known, known) == "replacement"
    assert resolve_conditioning("auto", "fixed-target", ("s",), known) == "replacement"
    assert resolve_conditioning("auto", "full", (), known) == "none"
    with pytest.raises(InputError, match="replacement"):
        resolve_conditioning("trained", "full", known, known)
    with pytest.raises(InputError, match="unknown conditioning"):
        resolve_conditioning("magic", "full", known, known)


class _AsPrediction(torch.nn.Module):
    """The exact noise predictor re-expressed as a network trained for ``kind`` (x0 or v instead of the noise)."""

    def __init__(self, eps_model, scheduler, kind):
        super().__init__()
        self.eps_model, self.ac, self.kind = eps_model, scheduler.alphas_cumprod.double(), kind
        self.dummy = torch.nn.Parameter(torch.zeros(()))

    def forward(self, x, t):
        a = self.ac[int(t)]
        eps = self.eps_model(x, t).sample.double()
        x0 = (x.double() - (1 - a).sqrt() * eps) / a.sqrt()
        out = x0 if self.kind == "sample" else a.sqrt() * eps - (1 - a).sqrt() * x0
        return SimpleNamespace(sample=out.float())


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
@pytest.mark.parametrize("kind", ["sample", "v_prediction"])
def test_a_network_trained_for_x0_or_v_samples_what_the_noise_predictor_samples(sched, x0, kind, sampler):
    # The samplers follow the run's prediction_type: the same exact model, parametrised three ways, draws the
    # same conditional windows (same seed) to float tolerance.
    eps_model = GaussianEps(sched, COV, KNOWN)
    other = DDPMScheduler.from_config(sched.config, prediction_type=kind)
    cfg = SamplerConfig(sampler, steps=10 if sampler == "ddim" else None)
    run = lambda model, s: sample(model, s, x0, KNOWN, mode="fixed-target", config=cfg, conditioning="trained",
                                  generator=torch.Generator().manual_seed(2))
    ref, got = run(eps_model, sched), run(_AsPrediction(eps_model, sched, kind), other)
    torch.testing.assert_close(got, ref, atol=2e-4, rtol=0)
    assert float((ref[:, 1] - x0[:, 1]).abs().mean()) > 0.1  # a real sample, not a copy of x0
