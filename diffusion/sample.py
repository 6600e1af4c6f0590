"""Conditional sampling of windows from a trained UNet DDPM, over diffusers schedulers (DESIGN §5).

We write the loop ourselves: diffusers' DDPM image pipeline clamps its output to [0, 1] and knows nothing of
known channels. The loop works on *normalised* tensors (B, C, N, N), channels as the run's ``channels``.

Samplers:

- ``ddpm``: ancestral sampling, eq. (6)-(7) of 2006.11239, over the full training schedule by default
  (``DDPMScheduler``; ``steps`` smaller than the schedule gives diffusers' strided DDPM).
- ``ddim``: eq. (12) of 2010.02502 with ``eta`` (0 = deterministic given x_T) over ``steps`` timesteps,
  ``DDIMScheduler.from_config`` of the stored scheduler config. Timesteps are spaced "trailing" by
  default (2305.08891, Table 2: with few steps the first step then starts at t = T - 1, pure noise).

Conditioning on the known channels x0_K:

- ``trained`` (fixed-target / noisy-target models): the known channels enter the network clean at every
  step, as in training (noisy-target samples with r = 0, i.e. clean), and are held clean in x_t.
- ``replacement`` (any model, e.g. ``full``): after every step the known channels of x_t are overwritten with
  a fresh forward-noised copy, x_t^K ~ q(x_t | x_0) = N(sqrt(abar_t) x0_K, (1 - abar_t) I), eq. (4) of
  2006.11239 (RePaint 2201.09865 Alg. 1 line 5; the final level is x0_K itself).
- ``none``: unconditional generation.

RePaint-style resampling (2201.09865 Alg. 1 lines 3-9 and §4.2 "jumps"): every ``jump_length`` levels the
chain goes back ``jump_length`` levels by forward noising, x_{t+1} ~ N(sqrt(1 - beta) x_t, beta I) level by
level, and denoises again; ``resample`` is the number of passes (1 = no resampling). It harmonises the
generated channels with the (replaced) known ones.

Scheduler clipping: diffusers' default ``clip_sample=True`` clamps the predicted x0 to [-1, 1], which is
wrong for per-channel normalised data (|x| > 1 is common); we turn it off unless asked.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from datagen.errors import InputError

from .run import conditioning_input

__all__ = [
    "SAMPLERS",
    "CONDITIONINGS",
    "SamplerConfig",
    "make_scheduler",
    "repaint_levels",
    "resolve_conditioning",
    "sample",
    "generate_windows",
]

SAMPLERS = ("ddim", "ddpm")
CONDITIONINGS = ("auto", "trained", "replacement", "none")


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


def repaint_levels(n_steps: int, jump_length: int = 1, resample: int = 1) -> list[int]:
    """The sequence of levels the RePaint chain visits, 0 (x_T) ... n_steps (x_0).

    Level i is the sample before the i-th denoising step; +1 is a denoising step, -1 a forward-noising
    step. After every ``jump_length`` levels (not at the last) the chain goes back ``jump_length`` levels
    ``resample - 1`` times (2201.09865 §4.2; with ``jump_length=1`` this is Alg. 1 with U = resample).
    """
    jumps = {lvl: resample - 1 for lvl in range(jump_length, n_steps, jump_length)}
    lvl, path = 0, [0]
    while lvl < n_steps:
        lvl += 1
        path.append(lvl)
        if jumps.get(lvl, 0) > 0:
            jumps[lvl] -= 1
            for _ in range(jump_length):
                lvl -= 1
                path.append(lvl)
    return path


def resolve_conditioning(conditioning: str, mode: str, known: tuple[str, ...], trained_known: tuple[str, ...]) -> str:
    """Resolve ``auto`` and check the choice: returns ``trained``, ``replacement`` or ``none``.

    ``auto`` is ``none`` when nothing is known, ``trained`` when the model was trained with exactly these
    known channels (fixed-target, noisy-target), else ``replacement``. ``trained`` on a ``full`` model or
    with other known channels than in training raises ``InputError``.
    """
    if conditioning not in CONDITIONINGS:
        raise InputError(f"unknown conditioning {conditioning!r}; choose one of {', '.join(CONDITIONINGS)}")
    if not known:
        return "none"
    if conditioning == "none":
        raise InputError("conditioning 'none' with known channels; use --known none for unconditional samples")
    matches = mode in ("fixed-target", "noisy-target") and set(known) == set(trained_known)
    if conditioning == "auto":
        return "trained" if matches else "replacement"
    if conditioning == "trained" and not matches:
        raise InputError(
            f"conditioning 'trained' needs a fixed-target or noisy-target model trained with known channels "
            f"{','.join(known)}; this model is {mode!r} with known {','.join(trained_known) or 'none'}; "
            f"use conditioning 'replacement'"
        )
    return conditioning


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
        The run's training mode; used by ``trained`` conditioning (``diffusion.run.conditioning_input``).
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
        x0 = torch.zeros(shape, device=device)
        conditioning = "none"
    x0 = x0.to(device=device, dtype=torch.float32)
    B, C = x0.shape[:2]
    if known_mask is None or not bool(known_mask.any()):
        conditioning = "none"
    if conditioning == "none":
        known_mask = torch.zeros(C, dtype=torch.bool)
    known_mask = known_mask.to(device)
    # Network input per step, shared with training: trained -> the run's mode with the known channels
    # clean (noisy-target at r = 0); replacement -> "replace": known channels = add_noise(x0, fresh noise, t),
    # i.e. x_t^K ~ q(x_t | x_0), eq. (4) of 2006.11239 (RePaint 2201.09865 Alg. 1 line 5). The scheduler's
    # output for the known channels is never used: they are rebuilt from x0 at every step.
    cond_mode = {"trained": mode, "replacement": "replace"}.get(conditioning)

    sched = sampling_scheduler if sampling_scheduler is not None else make_scheduler(dict(scheduler.config), config)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=config.unet_dtype == "bfloat16")
    timesteps = sched.timesteps
    K = len(timesteps)
    abar_all = sched.alphas_cumprod.to(device=device, dtype=torch.float32)
    # abar of each level: level i holds x at timesteps[i]; level K is x_0 (abar = 1).
    abar = torch.cat([abar_all[timesteps.long()], torch.ones(1, device=device)])
    step_kw = {"eta": config.eta} if config.sampler == "ddim" else {}

    def randn():
        return torch.randn(x0.shape, generator=generator, device=device, dtype=torch.float32)

    x = randn() * sched.init_noise_sigma
    path = repaint_levels(K, config.jump_length, config.resample)
    for prev, lvl in zip(path[:-1], path[1:]):
        if lvl == prev + 1:
            t = timesteps[prev]
            if cond_mode is None:
                x_in = x
            else:
                t_b = t.to(device).long().expand(B)
                x_in = conditioning_input(x0, randn(), t_b, known_mask, cond_mode, scheduler, generator, x_t=x)
            with autocast:
                out = unet(x_in, t).sample.float()
            x = sched.step(out, t, x, generator=generator, **step_kw).prev_sample
        else:
            # Go back one level: q(x_lvl | x_prev) = N(sqrt(abar_lvl / abar_prev) x, (1 - ratio) I), the
            # forward process between two levels (RePaint Alg. 1 line 8, generalised to strided steps).
            ratio = abar[lvl] / abar[prev]
            x = ratio.sqrt() * x + (1 - ratio).sqrt() * randn()
    if conditioning != "none":
        x = torch.where(known_mask.view(1, C, 1, 1), x0, x)
    return x.float()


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
