"""The configuration of a distillation (``python -m diffusion distill``, ``diffusion.distill``): one frozen
dataclass, its checks, and the config of a student being resumed.

    from diffusion.distill_config import DistillConfig, resume_distill_config
    cfg = resume_distill_config("runs/x-student", {"steps": 4000})
"""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch

from datagen.errors import InputError

from .run import read_run_json
from .sample import SamplerConfig

__all__ = ["DistillConfig", "RESUMABLE_CHANGES", "check_distill_config", "resume_distill_config"]


@dataclass(frozen=True)
class DistillConfig:
    """Everything a distillation depends on; stored in run.json["config"] (``kind`` = "distill")."""

    model: str = ""
    """Teacher run directory (``python -m diffusion train --out``)."""
    data: str = ""
    """Dataset whose windows the teacher labels (HDF5 schema 1); usually the teacher's training file."""
    out: str = "runs/x-student"
    """Student run directory to write."""
    steps: int = 1000
    """Student optimiser steps in total."""
    teacher_sampler: str = "ddim"
    """The teacher's sampler for the targets."""
    teacher_steps: int = 10
    """The teacher's denoising steps for the targets."""
    teacher_samples: int = 5
    """k: the target is the per-cell median of k teacher samples (the teacher's controller with samples=k)."""
    pool: int = 4096
    """Training windows the teacher labels (evenly spaced over a seeded permutation of the training runs' windows)."""
    val_windows: int = 256
    """Validation windows the teacher labels (evenly spaced over the held-out runs)."""
    requests: float = 0.0
    """Share of the pool (and of the validation windows) whose known ``s_next`` is replaced by a request
    ``s_t + U(-1, 1) * step_p95``, drawn independently per cell: the range of next states a controller with the
    reference governor asks for. Training runs' next states are smooth in space and small steps; per-cell and
    fast setpoints ask for others, where a student labelled only on training windows has never seen the teacher.
    0: the training windows as they are."""
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 1e-2
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    """EMAModel's maximum decay (lower than training's: a distillation is short)."""
    init: str = "teacher"
    """``teacher``: start from the teacher's weights; ``random``: a fresh UNet of the same preset."""
    checkpoint_every: int = 500
    val_every: int = 100
    log_every: int = 10
    val_fraction: float = 0.1
    """Share of runs held out (split by run with ``seed``; use the teacher's seed and fraction on its own file)."""
    seed: int = 0
    device: str = "auto"
    progress: bool = True
    resume: bool = False
    kind: str = "distill"


RESUMABLE_CHANGES = {"steps", "checkpoint_every", "val_every", "log_every", "device", "progress", "resume"}


def check_distill_config(cfg: DistillConfig) -> None:
    """InputError naming the first field of ``cfg`` that is out of range."""
    for name in ("steps", "batch_size", "checkpoint_every", "log_every", "teacher_steps", "teacher_samples", "pool"):
        if getattr(cfg, name) < 1:
            raise InputError(f"{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    for name in ("val_every", "grad_clip", "weight_decay", "val_windows"):
        if getattr(cfg, name) < 0:
            raise InputError(f"{name.replace('_', '-')} must be >= 0, got {getattr(cfg, name)}")
    if not 0 <= cfg.requests <= 1:
        raise InputError(f"requests must be in [0, 1], got {cfg.requests}")
    if not cfg.lr > 0:
        raise InputError(f"lr must be > 0, got {cfg.lr}")
    if not 0 <= cfg.ema_decay <= 1:
        raise InputError(f"ema-decay must be in [0, 1], got {cfg.ema_decay}")
    if not 0 <= cfg.val_fraction < 1:
        raise InputError(f"val-fraction must be in [0, 1), got {cfg.val_fraction}")
    if cfg.init not in ("teacher", "random"):
        raise InputError(f"init must be teacher or random, got {cfg.init!r}")
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise InputError(f"unknown device {cfg.device!r}; use auto, cpu or cuda")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda, but torch sees no CUDA device")
    SamplerConfig(sampler=cfg.teacher_sampler, steps=cfg.teacher_steps)  # InputError for a bad sampler


def _config_from_dict(d: dict) -> DistillConfig:
    names = {f.name for f in fields(DistillConfig)}
    return DistillConfig(**{k: v for k, v in d.items() if k in names})


def resume_distill_config(out: str | os.PathLike, overrides: dict | None = None) -> DistillConfig:
    """The stored config of the student in ``out`` with ``overrides`` (only ``RESUMABLE_CHANGES`` may differ)."""
    stored_json = read_run_json(Path(out))
    if stored_json.get("config", {}).get("kind") != "distill":
        raise InputError(f"{out} is not a distilled run (no distill config in run.json); use `python -m diffusion train --resume`")
    stored = _config_from_dict(stored_json["config"])
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    for key, value in overrides.items():
        if key not in RESUMABLE_CHANGES and key != "out" and getattr(stored, key, None) != value:
            raise InputError(f"{out} was distilled with {key.replace('_', '-')}={getattr(stored, key, None)!r}, "
                             f"not {value!r}; drop that option to resume, or start a new run")
    return replace(stored, **{k: v for k, v in overrides.items() if k in RESUMABLE_CHANGES}, out=str(out), resume=True)
