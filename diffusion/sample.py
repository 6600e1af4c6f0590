"""Conditional sampling of windows from a trained UNet DDPM, over diffusers schedulers (DESIGN §5).

We write the loop ourselves: diffusers' DDPM image pipeline clamps its output to [0, 1] and knows nothing of
known channels. The loop works on *normalised* tensors (B, C, N, N), channels as the run's ``channels``.

Samplers:

- ``ddpm``: ancestral sampling, eq. (6)-(7) of 2006.11239, over the full training schedule by default
  (``DDPMScheduler``; ``steps`` smaller than the schedule gives diffusers' strided DDPM).
- ``ddim``: eq. (12) of 2010.02502 with ``eta`` (0 = deterministic given x_T) over ``steps`` timesteps,
  ``DDIMScheduler.from_config`` of the stored scheduler config. Timesteps are spaced "trailing" by
  default (2305.08891, Table 2: with few steps the first step then starts at t = T - 1, pure noise).

Conditioning on the known channels x0_K (``diffusion.conditioning``: one object per algorithm): only the
*network input* carries them, clean (``trained``, as the model was trained) or forward-noised to the step's
level (``replacement``, any model); the scheduler's output for the known channels is never read, and they
are restored exactly from x0 when the chain ends. ``none``: unconditional generation. RePaint-style
resampling (2201.09865 Alg. 1 lines 3-9, §4.2 "jumps"; ``resample`` > 1) goes back ``jump_length`` levels by
forward noising, x_{t+1} ~ N(sqrt(1 - beta) x_t, beta I) level by level, and denoises again.

Scheduler clipping: diffusers' default ``clip_sample=True`` clamps the predicted x0 to [-1, 1], which is
wrong for per-channel normalised data (|x| > 1 is common); we turn it off unless asked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from datagen.errors import InputError

from .conditioning import make_conditioning, resolve_conditioning

__all__ = [
    "SAMPLERS",
    "SamplerConfig",
    "make_scheduler",
    "sample",
    "generate_windows",
]

SAMPLERS = ("ddim", "ddpm")


@dataclass(frozen=True)
class SamplerConfig:
    """How to sample; defaults are the controller's (DDIM, 10 steps, deterministic given the noise)."""

    sampler: str = "ddim"
    """``ddim`` (few steps, eq. 12 of 2010.02502) or ``ddpm`` (ancestral, eq. 6-7 of 2006.11239)."""
    steps: int | None = None
    """Denoising steps; None: 10 for ``ddim``, the full training schedule for ``ddpm``."""
    eta: float = 0.0
    """DDIM stochasticity (eq. 16 of 2010.02502): 0 deterministic, 1 DDPM-like."""
    timestep_spacing: str = "trailing"
    """DDIM timestep spacing (``trailing``, ``leading`` or ``linspace``, as diffusers)."""
    jump_length: int = 1
    """RePaint jump length j: levels gone back per resampling jump."""
    resample: int = 1
    """RePaint resample count r: passes over each jump (1 = no resampling)."""
    clip_sample: float | None = None
    """Clamp the predicted x0 to [-c, c] in normalised units at each step; None: no clamping."""
    init_noise: float = 1.0
    """Scale of the starting noise x_T. 1 samples the model's distribution. 0 starts deterministic DDIM (eta 0)
    at the prior's mean, which the probability-flow ODE carries to the conditional mean where the model's
    distribution of a is Gaussian: one deterministic point estimate instead of a median of k samples."""
    unet_dtype: str = "float32"
    """``float32``, or ``bfloat16``: the UNet runs under ``torch.autocast`` (about 1.5x faster on CPUs with
    AMX/AVX-512 bf16; noise prediction relative error ~1%); the sampler arithmetic stays float32."""

    def __post_init__(self):
        if self.sampler not in SAMPLERS:
            raise InputError(f"unknown sampler {self.sampler!r}; choose one of {', '.join(SAMPLERS)}")
        if self.steps is not None and int(self.steps) < 1:
            raise InputError(f"steps must be >= 1, got {self.steps}")
        if int(self.jump_length) < 1 or int(self.resample) < 1:
            raise InputError("jump_length and resample must be >= 1")
        if self.eta < 0:
            raise InputError(f"eta must be >= 0, got {self.eta}")
        if not 0.0 <= self.init_noise <= 1.0:
            raise InputError(f"init_noise must be in [0, 1], got {self.init_noise}")
        if self.unet_dtype not in ("float32", "bfloat16"):
            raise InputError(f"unet_dtype must be float32 or bfloat16, got {self.unet_dtype!r}")


def make_scheduler(scheduler_config: dict, config: SamplerConfig) -> DDPMScheduler | DDIMScheduler:
    """A scheduler for ``config.sampler`` from the stored (DDPM) scheduler config, timesteps set.

    Parameters
    ----------
    scheduler_config : dict
        The training scheduler's config (``DDPMScheduler.config``); beta schedule and prediction type
        are taken from it.
    config : SamplerConfig
    """
    T = int(scheduler_config["num_train_timesteps"])
    clip = {"clip_sample": config.clip_sample is not None, "thresholding": False}
    if config.clip_sample is not None:
        clip["clip_sample_range"] = float(config.clip_sample)
    if config.sampler == "ddim":
        steps = 10 if config.steps is None else int(config.steps)
        sched = DDIMScheduler.from_config(scheduler_config, timestep_spacing=config.timestep_spacing, **clip)
    else:
        steps = T if config.steps is None else int(config.steps)
        sched = DDPMScheduler.from_config(scheduler_config, **clip)
    if steps > T:
        raise InputError(f"steps ({steps}) exceeds the model's {T} training timesteps")
    sched.set_timesteps(steps)
    return sched


@torch.inference_mode()
def sample(
    unet,
    scheduler: DDPMScheduler,
    x0: torch.Tensor | None,
    known_mask: torch.Tensor | None,
    *,
    mode: str = "full",
    config: SamplerConfig = SamplerConfig(),
    conditioning: str = "replacement",
    generator: torch.Generator | None = None,
    shape: tuple[int, ...] | None = None,
    sampling_scheduler=None,
) -> torch.Tensor:
    """Generate normalised windows, conditioned on known channels.

    Parameters
    ----------
    unet : diffusers.UNet2DModel
        Predicts the noise (or what ``prediction_type`` says) for all C channels.
    scheduler : DDPMScheduler
        The run's training scheduler (its config and ``alphas_cumprod``).
    x0 : (B, C, N, N) float tensor or None
        Normalised windows, channels as the run's; only the known channels are read. None: unconditional.
    known_mask : (C,) bool tensor or None
        True for the known channels.
    mode : str
        The run's training mode; used by ``trained`` conditioning (``diffusion.conditioning.conditioning_input``).
    config : SamplerConfig
    conditioning : {"trained", "replacement", "none"}
        Already resolved (see ``resolve_conditioning``).
    generator : torch.Generator
        All randomness (x_T, DDPM noise, replacement noise, resampling noise) comes from it.
    shape : tuple, optional
        (B, C, N, N) for unconditional sampling when ``x0`` is None.
    sampling_scheduler : optional
        ``make_scheduler(scheduler.config, config)`` made once by a caller that samples often (the
        controller); diffusers' schedulers keep no state between ``step`` calls, so one can be reused.

    Returns
    -------
    (B, C, N, N) float32 tensor, normalised; the known channels equal ``x0`` exactly.
    """
    if conditioning not in ("trained", "replacement", "none"):
        raise ValueError(f"conditioning must be resolved, got {conditioning!r}")
    device = next(unet.parameters()).device
    if x0 is None:
        if shape is None:
            raise ValueError("give x0 or shape")
        x0, conditioning = torch.zeros(shape, device=device), "none"
    x0 = x0.to(device=device, dtype=torch.float32)
    if known_mask is None or not bool(known_mask.any()) or conditioning == "none":
        conditioning, known_mask = "none", torch.zeros(x0.shape[1], dtype=torch.bool)
    cond = make_conditioning(conditioning, x0, known_mask.to(device), scheduler, generator, mode=mode,
                             jump_length=config.jump_length, resample=config.resample)
    sched = sampling_scheduler if sampling_scheduler is not None else make_scheduler(dict(scheduler.config), config)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.unet_dtype == "bfloat16")
    timesteps = sched.timesteps
    # abar of each level: level i holds x at timesteps[i]; level K is x_0 (abar = 1).
    abar_all = sched.alphas_cumprod.to(device=device, dtype=torch.float32)
    abar = torch.cat([abar_all[timesteps.long()], torch.ones(1, device=device)])
    step_kw = {"eta": config.eta} if config.sampler == "ddim" else {}

    def randn():
        return torch.randn(x0.shape, generator=generator, device=device, dtype=torch.float32)

    x = randn() * (sched.init_noise_sigma * config.init_noise)
    path = cond.levels(len(timesteps))
    for prev, lvl in zip(path[:-1], path[1:]):
        if lvl == prev + 1:  # one reverse step from the level of timesteps[prev]
            t = timesteps[prev]
            x_in = cond.network_input(x, t.to(device).long().expand(x0.shape[0]))
            with autocast:
                out = unet(x_in, t).sample.float()
            x = sched.step(out, t, x, generator=generator, **step_kw).prev_sample
        else:  # back one level: q(x_lvl | x_prev) = N(sqrt(abar_lvl / abar_prev) x, (1 - ratio) I), RePaint
            ratio = abar[lvl] / abar[prev]  # Alg. 1 line 8, generalised to strided steps
            x = ratio.sqrt() * x + (1 - ratio).sqrt() * randn()
    return cond.restore(x).float()


def generate_windows(
    run,
    true: np.ndarray | None,
    known: tuple[str, ...],
    *,
    config: SamplerConfig = SamplerConfig(),
    conditioning: str = "auto",
    seed: int = 0,
    count: int | None = None,
    batch_size: int = 256,
    progress: bool = False,
) -> np.ndarray:
    """Raw-unit windows generated by a loaded run, batch by batch from one seeded generator.

    Parameters
    ----------
    run : ``diffusion.run.TrainedRun``
    true : (M, C, N, N) float32 raw windows, channels as ``run.channels``, or None (unconditional)
        Only the ``known`` channels are read.
    known : names of the known channels (``()``: unconditional, ``count`` windows).
    config : SamplerConfig
    conditioning : {"auto", "trained", "replacement"}
        Resolved with ``resolve_conditioning`` against the run's mode and trained known channels.
    seed : int
        Seeds the one ``torch.Generator`` all noise comes from (same seed and batch size, same bytes).
    count : int, optional
        Windows to generate when ``true`` is None.

    Returns
    -------
    (M, C, N, N) float32, raw units; generated action channels (``a``, ``a_prev*``) clipped to [-1, 1];
    known channels equal ``true``.
    """
    from tqdm import tqdm

    channels, grid = run.channels, int(run.config["grid"])
    cond = resolve_conditioning(conditioning, run.mode, tuple(known), run.known)
    M = len(true) if true is not None else int(count)
    C = len(channels)
    device = run.device
    mask = torch.tensor([c in known for c in channels])
    gen = torch.Generator(device).manual_seed(int(seed))
    out = np.empty((M, C, grid, grid), np.float32)
    for lo in tqdm(range(0, M, batch_size), disable=not progress, desc="sample", unit="batch"):
        hi = min(M, lo + batch_size)
        x0 = run.normalize(torch.from_numpy(true[lo:hi]).to(device)) if true is not None else None
        x = sample(run.unet, run.scheduler, x0, mask, mode=run.mode, config=config, conditioning=cond,
                   generator=gen, shape=(hi - lo, C, grid, grid))
        out[lo:hi] = run.denormalize(x).cpu().numpy()
        if true is not None:  # known channels exactly as given (not through normalise/de-normalise rounding)
            out[lo:hi, mask.numpy()] = true[lo:hi, mask.numpy()]
    actions = [i for i, c in enumerate(channels) if (c == "a" or c.startswith("a_prev")) and c not in known]
    out[:, actions] = np.clip(out[:, actions], -1.0, 1.0)
    return out
