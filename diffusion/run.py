"""The trained-run directory and the network input of each training mode (DESIGN §4-§5).

    from diffusion.run import load_run, conditioning_input
    run = load_run("runs/x")                 # .unet (EMA weights, eval mode), .scheduler, .config, ...
    x0 = run.normalize(windows)              # (B, C, N, N) raw -> normalised, channels as run.channels
    x_in = conditioning_input(x0, noise, t, run.known_mask, run.mode, run.scheduler, x_t=x_t)
    eps = run.unet(x_in, t).sample           # noise prediction for all C channels

Layout (no pickle anywhere; safetensors for weights)::

    <run>/unet/config.json + diffusion_pytorch_model.safetensors   UNet2DModel.save_pretrained, EMA weights
    <run>/scheduler/scheduler_config.json                          DDPMScheduler.save_pretrained
    <run>/run.json       run_schema 1: mode, channels, known, grid, preset, norm, target, step_p95, ...
    <run>/metrics.jsonl  <run>/checkpoint/   (written by diffusion.train)

``run.json["weights_sha256"]`` is the SHA-256 of the weights file; ``load_run`` refuses a file that
does not match it (safetensors itself would load flipped bytes silently).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from datagen.schema import InputError, atomic_path

if TYPE_CHECKING:  # diffusers is imported where it is used, so the CLI starts fast
    from diffusers import DDPMScheduler, UNet2DModel

__all__ = [
    "MODES",
    "RUN_SCHEMA",
    "WEIGHTS",
    "TrainedRun",
    "known_mask",
    "loss_mask",
    "known_timesteps",
    "conditioning_input",
    "save_run",
    "load_run",
    "write_json",
    "replace_dir",
    "recover_dir",
]

MODES = ("full", "fixed-target", "noisy-target")
"""Training modes of DESIGN §5."""

RUN_SCHEMA = 1
WEIGHTS = "diffusion_pytorch_model.safetensors"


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
    if mode not in MODES + ("replace",):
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
    """Network input ``x_in`` (B, C, N, N) at noise level ``timesteps`` for ``mode``; shared by training and sampling.

    Parameters
    ----------
    x0 : (B, C, N, N) clean *normalised* windows. With ``x_t`` given only the known channels are read.
    noise : (B, C, N, N) standard normal; forward-noises x0 by ``scheduler.add_noise`` (eq. 4 of 2006.11239).
    timesteps : (B,) long scheduler indices t.
    known : (C,) bool, the known (conditioning) channels.
    mode : ``full`` | ``fixed-target`` | ``noisy-target`` | ``replace`` (= ``full``; the name sampling uses
        for replacement conditioning of any model).
    scheduler : the run's ``DDPMScheduler`` (its ``alphas_cumprod``).
    generator : draws r in ``noisy-target`` (only there).
    x_t : sampling: (B, C, N, N) current reverse-process sample; its unknown channels are used as they are.
        Training: None, and the unknown channels are ``add_noise(x0, noise, t)``.
    max_ratio : ``noisy-target`` r ~ U(0, max_ratio). None: 0.5 in training (x_t None), 0 at sampling.
    clean_share : ``noisy-target`` training: each sample's known channels are clean (r = 0) with this
        probability, so the clean level that sampling uses is trained a fixed share of the time (issue 12;
        with r ~ U(0, 0.5) alone, t_k = 0 happens only when floor(r t) = 0, ~1.5% of samples).

    Known channels are, by mode:
      - ``full`` / ``replace``: ``add_noise(x0, noise, t)`` like the rest (replacement at sampling time);
      - ``fixed-target``: ``x0``, clean, at every t;
      - ``noisy-target``: ``add_noise(x0, noise, t_k)`` with t_k = floor(r t), and clean where t_k = 0
        (r = 0 at sampling makes them clean, a level the training already saw).
    """
    _check_mode(mode)
    mask = known.to(x0.device).view(1, -1, 1, 1)
    noised = scheduler.add_noise(x0, noise, timesteps)
    unknown_part = noised if x_t is None else x_t
    if mode in ("full", "replace"):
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


def write_json(path: Path, obj) -> None:
    """Write ``obj`` as JSON to ``path`` atomically (temporary name, then ``os.replace``)."""
    tmp = atomic_path(path)
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, path)


def replace_dir(tmp: Path, final: Path) -> None:
    """Put the finished folder ``tmp`` at ``final`` (the old one, if any, is removed afterwards).

    A process killed between the two renames leaves no ``final`` but ``.<name>.old.<pid>``, the previous
    complete version; ``recover_dir`` puts it back.
    """
    old = final.with_name(f".{final.name}.old.{os.getpid()}")
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def recover_dir(final: Path) -> None:
    """If ``final`` is missing because ``replace_dir`` was killed between its renames, restore the previous
    version (``.<name>.old.<pid>``, the newest if several); it is the one run.json's weights hash names."""
    if final.exists():
        return
    olds = sorted(final.parent.glob(f".{final.name}.old.*"), key=lambda p: p.stat().st_mtime)
    if olds and olds[-1].is_dir():
        os.replace(olds[-1], final)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_run(run_dir: str | os.PathLike, unet: UNet2DModel, scheduler: DDPMScheduler, meta: dict) -> Path:
    """Write ``unet`` (pass the EMA weights), ``scheduler`` and ``run.json`` (``meta`` + run_schema + hash)."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    for name, obj in (("unet", unet), ("scheduler", scheduler)):
        tmp = run_dir / f".{name}.tmp.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            obj.save_pretrained(tmp, **({"safe_serialization": True} if name == "unet" else {}))
        except Exception as exc:
            shutil.rmtree(tmp, ignore_errors=True)  # no partial folder left behind (e.g. on a full disk)
            from .checkpoint import write_error

            raise write_error(exc, run_dir / name, sum(p.numel() * p.element_size() for p in unet.parameters())) from None
        replace_dir(tmp, run_dir / name)
    meta = {"run_schema": RUN_SCHEMA, **meta, "weights_sha256": _sha256(run_dir / "unet" / WEIGHTS)}
    write_json(run_dir / "run.json", meta)
    return run_dir


@dataclass
class TrainedRun:
    """A loaded run: the EMA UNet in eval mode, its scheduler, run.json, and the channel normalisation."""

    path: Path
    unet: UNet2DModel
    scheduler: DDPMScheduler
    config: dict
    mean: torch.Tensor  # (C,) float32
    std: torch.Tensor  # (C,) float32

    @property
    def mode(self) -> str:
        return self.config["mode"]

    @property
    def channels(self) -> tuple[str, ...]:
        return tuple(self.config["channels"])

    @property
    def known(self) -> tuple[str, ...]:
        return tuple(self.config["known"])

    @property
    def known_mask(self) -> torch.Tensor:
        """(C,) bool over ``channels``."""
        return known_mask(self.channels, self.known)

    @property
    def device(self) -> torch.device:
        return next(self.unet.parameters()).device

    def to(self, device) -> "TrainedRun":
        self.unet.to(device)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, N, N) raw units -> (x - mean[c]) / std[c]."""
        return (x - self.mean.to(x).view(1, -1, 1, 1)) / self.std.to(x).view(1, -1, 1, 1)

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        """Inverse of ``normalize``."""
        return x * self.std.to(x).view(1, -1, 1, 1) + self.mean.to(x).view(1, -1, 1, 1)


def read_run_json(run_dir: Path) -> dict:
    """run.json of ``run_dir``, checked for its schema; InputError when absent or unreadable."""
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such run directory")
    path = run_dir / "run.json"
    if not path.is_file():
        raise InputError(f"{run_dir}: not a training run (no run.json); train one with `python -m diffusion train`")
    try:
        config = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable ({exc})") from None
    if not isinstance(config, dict) or config.get("run_schema") != RUN_SCHEMA:
        raise InputError(f"{path}: run_schema {config.get('run_schema') if isinstance(config, dict) else None}, "
                         f"this code reads {RUN_SCHEMA}")
    return config


def load_run(run_dir: str | os.PathLike, device: str | torch.device = "cpu") -> TrainedRun:
    """Load a run directory written by ``save_run``; InputError for a missing, foreign or tampered run."""
    run_dir = Path(run_dir)
    config = read_run_json(run_dir)
    for name in ("unet", "scheduler"):
        recover_dir(run_dir / name)
    weights = run_dir / "unet" / WEIGHTS
    if not weights.is_file():
        raise InputError(f"{weights}: missing; the run has no model weights")
    if config.get("weights_sha256") != _sha256(weights):
        raise InputError(f"{weights}: does not match the weights_sha256 in run.json (modified or truncated)")
    from diffusers import DDPMScheduler, UNet2DModel

    try:
        unet = UNet2DModel.from_pretrained(run_dir / "unet", use_safetensors=True)
        scheduler = DDPMScheduler.from_pretrained(run_dir / "scheduler")
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{run_dir}: cannot load the model ({' '.join(str(exc).split())[:200]})") from None
    _check_consistent(run_dir, config, unet)
    unet.to(device).eval()
    norm = config["norm"]
    mean = torch.tensor(norm["mean"], dtype=torch.float32)
    std = torch.tensor(norm["std"], dtype=torch.float32)
    return TrainedRun(run_dir, unet, scheduler, config, mean, std)


def _check_consistent(run_dir: Path, config: dict, unet) -> None:
    """InputError when run.json (not covered by the weights hash) disagrees with itself or with the UNet."""
    where = run_dir / "run.json"
    missing = [k for k in ("mode", "channels", "known", "grid", "norm") if k not in config]
    if missing:
        raise InputError(f"{where}: no {missing[0]!r} entry; not a complete training run")
    if config["mode"] not in MODES:
        raise InputError(f"{where}: unknown mode {config['mode']!r}; modes are {','.join(MODES)}")
    channels, C = list(config["channels"]), int(unet.config.in_channels)
    if len(channels) != C or int(unet.config.out_channels) != C:
        raise InputError(f"{where}: {len(channels)} channels {','.join(channels)}, but the UNet has {C}")
    bad = [k for k in config["known"] if k not in channels]
    if bad:
        raise InputError(f"{where}: known channel {bad[0]!r} is not one of the channels {','.join(channels)}")
    norm = config["norm"]
    if not all(isinstance(norm.get(k), list) and len(norm[k]) == C for k in ("mean", "std")):
        raise InputError(f"{where}: norm mean/std must hold {C} numbers, one per channel")
    if not all(v > 0 for v in norm["std"]):
        raise InputError(f"{where}: norm std must be > 0")
    size = unet.config.sample_size
    size = size[0] if isinstance(size, (list, tuple)) else size
    if int(config["grid"]) != int(size):
        raise InputError(f"{where}: grid {config['grid']}, but the UNet was built for {size}x{size}")
