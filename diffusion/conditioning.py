"""How the known channels x0_K condition the UNet, in training and in sampling (DESIGN §5), defined once.

    from diffusion.conditioning import conditioning_input, make_conditioning
    x_in = conditioning_input(x0, noise, t, known, "fixed-target", scheduler, gen)  # training input of a mode
    cond = make_conditioning("replacement", x0, known, scheduler, gen, mode=run.mode, config=sampler_config)
    x_in = cond.network_input(x_t, t)        # the one method every conditioning shares, at each reverse step

Training (``conditioning_input``): the network input of each mode, masked loss on ``loss_mask``.

Sampling: one object per algorithm, all with ``network_input(x_t, t) -> x_in`` (what the UNet sees at
level t), ``levels(n_steps)`` (the order of reverse and forward steps) and ``restore(x)`` (the known channels
put back exactly at the end). Only the *network input* carries the known channels; the scheduler's output
for them is never read, so they are restored from x0 when the chain ends.

- ``Unconditional`` (``none``): the input is x_t itself.
- ``Trained`` (fixed-target / noisy-target models): the known channels enter clean, as in training.
- ``Replacement`` (any model, e.g. ``full``): the known channels of the input are a fresh forward-noised copy
  x_t^K ~ q(x_t | x_0), eq. (4) of 2006.11239 (RePaint 2201.09865 Alg. 1 line 5).
- ``RePaint``: resampling over another conditioning (2201.09865 Alg. 1 lines 3-9 and §4.2 "jumps").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from datagen.errors import InputError

if TYPE_CHECKING:  # diffusers is imported where it is used, so the CLI starts fast
    from diffusers import DDPMScheduler

__all__ = [
    "MODES",
    "CONDITIONINGS",
    "known_mask",
    "loss_mask",
    "known_timesteps",
    "conditioning_input",
    "masked_mse",
    "repaint_levels",
    "resolve_conditioning",
    "Unconditional",
    "Trained",
    "Replacement",
    "RePaint",
    "make_conditioning",
]

MODES = ("full", "fixed-target", "noisy-target")
"""Training modes of DESIGN §5."""

CONDITIONINGS = ("auto", "trained", "replacement", "none")
"""Sampling conditionings a user may ask for (``auto`` is resolved by ``resolve_conditioning``)."""


def known_mask(channels: tuple[str, ...] | list[str], known) -> torch.Tensor:
    """(C,) bool, True for the channels of ``channels`` named in ``known``; unknown names raise InputError."""
    unknown = [k for k in known if k not in channels]
    if unknown:
        raise InputError(f"unknown channel {unknown[0]!r}; channels are {','.join(channels)}")
    return torch.tensor([c in known for c in channels], dtype=torch.bool)


def loss_mask(known: torch.Tensor, mode: str) -> torch.Tensor:
    """(C,) bool: channels that carry the loss. ``full``: all; the other modes: the unknown ones."""
    _check_mode(mode)
    return torch.ones_like(known) if mode == "full" else ~known


def _check_mode(mode: str) -> None:
    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r}; modes are {','.join(MODES)}")


def known_timesteps(timesteps: torch.Tensor, max_ratio: float, generator: torch.Generator | None = None) -> torch.Tensor:
    """Noise level of the known channels in ``noisy-target``: t_k = floor(r * t), r ~ U(0, max_ratio) per sample.

    (B,) long, same device as ``timesteps``; t_k = 0 means *clean* (see ``conditioning_input``).
    """
    r = torch.rand(timesteps.shape, generator=generator, device=timesteps.device) * max_ratio
    return torch.floor(r * timesteps.to(r.dtype)).long()


def conditioning_input(
    x0: torch.Tensor,
    noise: torch.Tensor,
    timesteps: torch.Tensor,
    known: torch.Tensor,
    mode: str,
    scheduler: DDPMScheduler,
    generator: torch.Generator | None = None,
    *,
    x_t: torch.Tensor | None = None,
    max_ratio: float | None = None,
    clean_share: float = 0.0,
) -> torch.Tensor:
    """Network input ``x_in`` (B, C, N, N) at noise level ``timesteps`` for a training ``mode``.

    Parameters
    ----------
    x0 : (B, C, N, N) clean *normalised* windows. With ``x_t`` given only the known channels are read.
    noise : (B, C, N, N) standard normal; forward-noises x0 by ``scheduler.add_noise`` (eq. 4 of 2006.11239).
    timesteps : (B,) long scheduler indices t.
    known : (C,) bool, the known (conditioning) channels.
    mode : ``full`` | ``fixed-target`` | ``noisy-target``.
    scheduler : the run's ``DDPMScheduler`` (its ``alphas_cumprod``).
    generator : draws r in ``noisy-target`` (only there).
    x_t : sampling as trained (``Trained``): (B, C, N, N) current reverse-process sample; its unknown channels
        are used as they are. Training: None, and the unknown channels are ``add_noise(x0, noise, t)``.
    max_ratio : ``noisy-target`` r ~ U(0, max_ratio). None: 0.5 in training (x_t None), 0 at sampling.
    clean_share : ``noisy-target`` training: each sample's known channels are clean (r = 0) with this
        probability, so the clean level that sampling uses is trained a fixed share of the time (issue 12;
        with r ~ U(0, 0.5) alone, t_k = 0 happens only when floor(r t) = 0, ~1.5% of samples).

    Known channels are, by mode:
      - ``full``: ``add_noise(x0, noise, t)`` like the rest;
      - ``fixed-target``: ``x0``, clean, at every t;
      - ``noisy-target``: ``add_noise(x0, noise, t_k)`` with t_k = floor(r t), and clean where t_k = 0
        (r = 0 at sampling makes them clean, a level the training already saw).
    """
    _check_mode(mode)
    mask = known.to(x0.device).view(1, -1, 1, 1)
    noised = scheduler.add_noise(x0, noise, timesteps)
    unknown_part = noised if x_t is None else x_t
    if mode == "full":
        known_part = noised
    elif mode == "fixed-target":
        known_part = x0
    else:
        if max_ratio is None:
            max_ratio = 0.5 if x_t is None else 0.0
        t_k = known_timesteps(timesteps, max_ratio, generator)
        if clean_share > 0 and x_t is None:
            clean = torch.rand(timesteps.shape, generator=generator, device=timesteps.device) < clean_share
            t_k = torch.where(clean, torch.zeros_like(t_k), t_k)
        known_part = torch.where((t_k > 0).view(-1, 1, 1, 1), scheduler.add_noise(x0, noise, t_k), x0)
    return torch.where(mask, known_part, unknown_part)


def masked_mse(pred: torch.Tensor, noise: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the channels where ``mask`` (C,) is True (a weighted sum: no host sync)."""
    sq = torch.square(pred.float() - noise.float())
    w = mask.to(device=sq.device, dtype=sq.dtype).view(1, -1, 1, 1)
    return (sq * w).sum() / (w.sum() * sq.shape[0] * sq.shape[2] * sq.shape[3])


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


class Unconditional:
    """No known channels: the network sees x_t itself (ancestral sampling, Alg. 2 of 2006.11239).

    Parameters
    ----------
    x0 : (B, C, N, N) float32, normalised; the known channels (``known``) are the ones read.
    known : (C,) bool on x0's device.
    scheduler : the run's training ``DDPMScheduler`` (``add_noise``, ``alphas_cumprod``).
    generator : the one ``torch.Generator`` of the sampling loop; every draw comes from it.
    """

    name = "none"

    def __init__(self, x0: torch.Tensor, known: torch.Tensor, scheduler, generator: torch.Generator | None = None):
        self.x0, self.known, self.scheduler, self.generator = x0, known, scheduler, generator

    def _noise(self) -> torch.Tensor:
        return torch.randn(self.x0.shape, generator=self.generator, device=self.x0.device, dtype=torch.float32)

    def network_input(self, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """(B, C, N, N) input of the UNet at reverse level ``t`` ((B,) long) given the current sample x_t."""
        return x_t

    def levels(self, n_steps: int) -> list[int]:
        """Levels visited, 0 (x_T) ... ``n_steps`` (x_0): one denoising step each (see ``repaint_levels``)."""
        return list(range(n_steps + 1))

    def restore(self, x: torch.Tensor) -> torch.Tensor:
        """The final sample with the known channels equal to x0 exactly (none for ``Unconditional``)."""
        return torch.where(self.known.view(1, -1, 1, 1), self.x0, x)


class Trained(Unconditional):
    """Sampling as the model was trained (fixed-target, noisy-target): the known channels enter the network
    clean at every level, the input ``conditioning_input(..., x_t=x_t)`` of training (noisy-target at
    r = 0, i.e. t_k = 0, clean; DESIGN §5). The UNet's prediction for the unknown channels is then the
    conditional one it learned, eps(x_t^U, x0_K, t) in eq. (14) of 2006.11239 with the masked loss."""

    name = "trained"

    def __init__(self, x0, known, scheduler, generator=None, *, mode: str):
        super().__init__(x0, known, scheduler, generator)
        self.mode = mode

    def network_input(self, x_t, t):
        # one noise draw per step although fixed-target does not read it: the generator advances the same way
        # for every trained mode (and as the samples of earlier versions did, so a seed keeps its samples)
        return conditioning_input(self.x0, self._noise(), t, self.known, self.mode, self.scheduler, self.generator,
                                  x_t=x_t)


class Replacement(Unconditional):
    """Replacement for any model (e.g. ``full``): the known channels of the network input are a fresh
    forward-noised copy at the level of the step, x_t^K ~ q(x_t | x_0) = N(sqrt(abar_t) x0_K, (1 - abar_t) I),
    eq. (4) of 2006.11239 (RePaint 2201.09865 Alg. 1 line 5; Song et al. 2011.13456 App. I.2 "imputation").
    The unknown channels are x_t as the reverse process left them."""

    name = "replacement"

    def network_input(self, x_t, t):
        known_part = self.scheduler.add_noise(self.x0, self._noise(), t)
        return torch.where(self.known.view(1, -1, 1, 1), known_part, x_t)


class RePaint:
    """RePaint resampling (2201.09865 Alg. 1 lines 3-9, §4.2 "jumps") over another conditioning ``inner``:
    every ``jump_length`` levels the chain goes back ``jump_length`` levels by forward noising (the loop's
    ``x_{t+1} ~ N(sqrt(1 - beta) x_t, beta I)`` between levels) and denoises again, ``resample`` passes in
    all (1 = none), harmonising the generated channels with the known ones. The network input is ``inner``'s."""

    def __init__(self, inner: Unconditional, jump_length: int = 1, resample: int = 1):
        self.inner, self.jump_length, self.resample = inner, int(jump_length), int(resample)
        self.name = inner.name

    def network_input(self, x_t, t):
        return self.inner.network_input(x_t, t)

    def levels(self, n_steps: int) -> list[int]:
        return repaint_levels(n_steps, self.jump_length, self.resample)

    def restore(self, x):
        return self.inner.restore(x)


def make_conditioning(conditioning: str, x0: torch.Tensor, known: torch.Tensor, scheduler, generator=None, *,
                      mode: str = "full", jump_length: int = 1, resample: int = 1):
    """The conditioning object for a resolved ``conditioning`` (``trained`` | ``replacement`` | ``none``),
    wrapped in ``RePaint`` when ``resample`` > 1. ``mode``: the run's training mode (``trained`` only)."""
    if conditioning == "trained":
        cond = Trained(x0, known, scheduler, generator, mode=mode)
    elif conditioning == "replacement":
        cond = Replacement(x0, known, scheduler, generator)
    elif conditioning == "none":
        cond = Unconditional(x0, known, scheduler, generator)
    else:
        raise ValueError(f"conditioning must be resolved, got {conditioning!r}")
    return RePaint(cond, jump_length, resample) if resample > 1 else cond
