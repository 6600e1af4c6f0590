"""The training configuration: ``TrainConfig`` (one frozen dataclass, a docstring under each field), its
checks, and the config of a run being resumed (``resume_config``, ``check_resumable``).

    from diffusion.train_config import TrainConfig, resume_config
    cfg = resume_config("runs/x", {"steps": 4000})       # the stored config, resume=True, steps changed
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch

from datagen.errors import InputError
from datagen.outputs import check_output_parent

from .conditioning import MODES
from .data import TARGETS, check_first_weight
from .presets import PRESETS
from .run import BETA_SCHEDULES, PREDICTIONS, read_run_json

__all__ = ["TrainConfig", "RESUMABLE_CHANGES", "LR_SCHEDULES", "check_lr_schedule", "lr_factor", "resume_config", "check_resumable",
           "check_config", "check_out"]

LR_SCHEDULES = ("constant", "cosine")
"""``TrainConfig.lr_schedule`` values."""


def check_lr_schedule(schedule: str) -> None:
    """``InputError`` unless ``schedule`` is one of ``LR_SCHEDULES``."""
    if schedule not in LR_SCHEDULES:
        raise InputError(f"unknown lr schedule {schedule!r}; schedules are {','.join(LR_SCHEDULES)}")


def lr_factor(step: int, steps: int, warmup: int, schedule: str) -> float:
    """The multiple of ``lr`` at optimiser step ``step`` (0-based) of ``steps``: linear warm-up over ``warmup``
    steps, then 1 (``constant``) or half a cosine from 1 down to 0 at ``steps`` (``cosine``)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    if schedule == "cosine":
        span = max(1, steps - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, (step - warmup) / span)))
    return 1.0


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; stored in run.json["config"]."""

    data: str = ""
    """Dataset file (HDF5 schema 1 or 2, DESIGN §3)."""
    out: str = "runs/x"
    """Run directory to write (DESIGN §4 layout); must not hold a run unless ``resume``."""
    mode: str = "fixed-target"
    """``full`` | ``fixed-target`` | ``noisy-target`` (DESIGN §5)."""
    preset: str = "tiny"
    """UNet preset (diffusion.presets): ``tiny`` | ``small`` | ``paper``."""
    steps: int = 1000
    """Optimiser steps in total (a resumed run continues up to this number)."""
    known: tuple[str, ...] | None = None
    """Known (conditioning) channels; None = every channel but ``a`` (history channels included)."""
    batch_size: int = 64
    """Windows per step and process."""
    lr: float = 1e-4
    """AdamW learning rate (constant after ``lr_warmup_steps``)."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    lr_warmup_steps: int = 0
    """Linear learning-rate warm-up from 0 over this many steps."""
    lr_schedule: str = "constant"
    """After the warm-up: ``constant`` (``lr`` to the end) or ``cosine`` (half a cosine from ``lr`` down to 0 at
    ``steps``: a function of the step and ``steps``, so a run resumed with the same ``steps`` continues its curve
    exactly; one resumed with more steps goes on from the stretched curve's value at its step, which for a run
    near its end is a warm restart)."""
    grad_clip: float = 1.0
    """Clip the gradient's global norm to this (0: no clipping)."""
    num_train_timesteps: int = 1000
    """DDPMScheduler training steps."""
    beta_schedule: str = "linear"
    """DDPMScheduler beta schedule (``linear``, ``scaled_linear``, ``squaredcos_cap_v2``)."""
    prediction: str = "epsilon"
    """What the UNet predicts: ``epsilon`` (the noise, DDPM's eq. 14), ``sample`` (x0 itself) or ``v_prediction``
    (Salimans & Ho 2022); the run's ``scheduler/`` records it as ``prediction_type`` and the samplers follow it."""
    ema_decay: float = 0.9999
    """EMAModel's maximum decay; its default warm-up (1+k)/(10+k) makes it ~0.99 after 1000 steps."""
    noisy_target_max_ratio: float = 0.5
    """``noisy-target``: known channels noised to t_k = floor(r t), r ~ U(0, this)."""
    noisy_target_clean_share: float = 0.5
    """``noisy-target``: share of samples whose known channels stay clean (r = 0), the level sampling uses."""
    checkpoint_every: int = 500
    """Write checkpoint/ and the run directory every this many steps (and at the end)."""
    val_every: int = 100
    """Validation loss (EMA weights, fixed noise) every this many steps and at the end; 0: only at the end."""
    val_windows: int = 256
    """At most this many validation windows (evenly spaced over the validation runs)."""
    log_every: int = 10
    """One metrics.jsonl line (mean train loss since the last one) every this many steps."""
    val_fraction: float = 0.1
    """Share of runs held out for validation (split by run)."""
    target: str = "auto"
    """What channel ``s_next`` holds: ``s_next`` | ``setpoint`` | ``mix`` | ``auto`` (setpoint if the file has them)."""
    history: int = 0
    """Extra history steps H: channels s_prev2, a_prev2, ... (windows start at t = 1 + H)."""
    opening: bool = False
    """With H > 0, windows start at t = 1: the steps before a run's start hold its s_0 and a zero action, as the
    controller fills them at an episode's first H calls (``diffusion.data.load_data``)."""
    first_weight: int = 1
    """Each training run's first window (the controller's first call when H = 0 or with ``opening``) this many
    times per epoch, the others once; validation and normalisation unweighted (``diffusion.data.load_data``)."""
    seed: int = 0
    """Seeds the weights, the split, the data order and the noise."""
    device: str = "auto"
    """``auto`` (accelerate's choice, honours ``accelerate launch --cpu``) | ``cpu`` | ``cuda``."""
    mixed_precision: str = "no"
    """Accelerate mixed precision: ``no`` | ``fp16`` | ``bf16``."""
    num_workers: int = 0
    """DataLoader worker processes (0: load in the training process)."""
    in_memory: str = "auto"
    """``auto`` (load files under 1 GiB) | ``yes`` | ``no`` (read windows lazily from HDF5)."""
    tensorboard: bool = False
    """Also log to <out>/tensorboard (needs the ``tensorboard`` package)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    resume: bool = False
    """Continue the run in ``out`` from its checkpoint (see ``resume_config``)."""
    overwrite: bool = False
    """Write into an ``out`` that exists and is not empty (a run there is replaced: its files are deleted)."""
    threads: int | None = None
    """torch threads on CPU; None: the toolkit's choice for ``batch_size × N²`` pixels per step
    (``datagen.threads.torch_threads_for``: one thread on a 2-core machine)."""


RESUMABLE_CHANGES = {"steps", "checkpoint_every", "val_every", "log_every", "device", "num_workers", "in_memory",
                     "tensorboard", "progress", "resume", "mixed_precision", "overwrite", "threads"}
"""Fields a resumed run may change; the others must equal those the run was started with."""


def _check_types(d: dict, where: str) -> None:
    """InputError unless every TrainConfig field in ``d`` has its field's type (a config read from run.json)."""
    for f in fields(TrainConfig):
        if f.name not in d:
            continue
        v, default = d[f.name], f.default
        if f.name == "known":
            ok = v is None or (isinstance(v, (list, tuple)) and all(isinstance(c, str) for c in v))
        elif f.name == "threads":
            ok = v is None or (isinstance(v, int) and not isinstance(v, bool))
        elif isinstance(default, bool):
            ok = isinstance(v, bool)
        elif isinstance(default, int):
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif isinstance(default, float):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool)
        else:
            ok = isinstance(v, str)
        if not ok:
            raise InputError(f"{where}: config field {f.name}={v!r} is not a valid {f.name.replace('_', '-')} "
                             f"(expected like {default!r}); the run's run.json was edited or damaged")


def _config_from_dict(d: dict, where: str = "run.json") -> TrainConfig:
    if not isinstance(d, dict):
        raise InputError(f"{where}: 'config' is not a JSON object; the run's run.json was edited or damaged")
    names = {f.name for f in fields(TrainConfig)}
    d = {k: v for k, v in d.items() if k in names}
    d.setdefault("noisy_target_clean_share", 0.0)  # runs from before issue 12 trained without clean samples
    _check_types(d, where)
    if d.get("known") is not None:
        d["known"] = tuple(d["known"])
    return TrainConfig(**d)


def resume_config(out: str | os.PathLike, overrides: dict | None = None) -> TrainConfig:
    """The config of the run in ``out`` with ``overrides`` applied, ``resume=True``.

    Overriding a field outside ``RESUMABLE_CHANGES`` with a different value raises ``InputError``.
    """
    run_json = read_run_json(Path(out))
    stored = _config_from_dict(run_json.get("config"), str(Path(out) / "run.json"))
    check_config(stored)
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    if overrides.get("known") is not None:
        overrides["known"] = tuple(overrides["known"])
    for key, value in overrides.items():
        before = tuple(run_json.get("known") or ()) if key == "known" else getattr(stored, key, None)
        if key not in RESUMABLE_CHANGES and key != "out" and before != value:
            raise InputError(f"{out} was trained with {key.replace('_', '-')}={before!r}, not {value!r}; "
                             f"drop that option to resume, or start a new run")
    return replace(stored, **{k: v for k, v in overrides.items() if k in RESUMABLE_CHANGES}, out=str(out), resume=True)


def check_config(cfg: TrainConfig) -> None:
    """InputError naming the first field of ``cfg`` that is out of range."""
    if cfg.mode not in MODES:
        raise InputError(f"unknown mode {cfg.mode!r}; modes are {','.join(MODES)}")
    if cfg.preset not in PRESETS:
        raise InputError(f"unknown preset {cfg.preset!r}; presets are {','.join(PRESETS)}")
    if cfg.target not in TARGETS:
        raise InputError(f"unknown target {cfg.target!r}; targets are {','.join(TARGETS)}")
    for name in ("steps", "batch_size", "checkpoint_every", "log_every", "num_train_timesteps"):
        if getattr(cfg, name) < 1:
            raise InputError(f"{name.replace('_', '-')} must be >= 1, got {getattr(cfg, name)}")
    for name in ("lr", "weight_decay", "grad_clip", "ema_decay", "noisy_target_max_ratio", "val_fraction"):
        if not math.isfinite(getattr(cfg, name)):
            raise InputError(f"{name.replace('_', '-')} must be a finite number, got {getattr(cfg, name)}")
    if not 0 < cfg.lr <= 1:
        raise InputError(f"lr must be > 0 and <= 1, got {cfg.lr}")
    check_lr_schedule(cfg.lr_schedule)
    check_first_weight(cfg.first_weight)
    if cfg.beta_schedule not in BETA_SCHEDULES:
        raise InputError(f"unknown beta schedule {cfg.beta_schedule!r}; schedules are {','.join(BETA_SCHEDULES)}")
    if cfg.prediction not in PREDICTIONS:
        raise InputError(f"unknown prediction {cfg.prediction!r}; predictions are {','.join(PREDICTIONS)}")
    if not 0 <= cfg.val_fraction < 1:
        raise InputError(f"val-fraction must be in [0, 1), got {cfg.val_fraction}")
    if cfg.threads is not None and cfg.threads < 1:
        raise InputError(f"threads must be >= 1, got {cfg.threads}")
    for name in ("num_workers", "val_every", "lr_warmup_steps", "grad_clip", "weight_decay", "history"):
        if getattr(cfg, name) < 0:
            raise InputError(f"{name.replace('_', '-')} must be >= 0, got {getattr(cfg, name)}")
    if cfg.val_windows < 1:
        raise InputError(f"val-windows must be >= 1, got {cfg.val_windows}")
    if not 0 <= cfg.ema_decay <= 1:
        raise InputError(f"ema-decay must be in [0, 1], got {cfg.ema_decay}")
    if not 0 <= cfg.noisy_target_clean_share <= 1:
        raise InputError(f"noisy-target clean share must be in [0, 1], got {cfg.noisy_target_clean_share}")
    if not 0 <= cfg.noisy_target_max_ratio <= 1:
        raise InputError(f"noisy-target max ratio must be in [0, 1], got {cfg.noisy_target_max_ratio}")
    if cfg.device not in ("auto", "cpu", "cuda"):
        raise InputError(f"unknown device {cfg.device!r}; use auto, cpu or cuda")
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise InputError("--device cuda, but torch sees no CUDA device")
    if cfg.in_memory not in ("auto", "yes", "no"):
        raise InputError(f"in-memory must be auto, yes or no, got {cfg.in_memory!r}")


def check_resumable(out: Path, cfg: TrainConfig) -> None:
    """InputError unless ``cfg`` (resuming the run in ``out``) equals its stored config outside
    ``RESUMABLE_CHANGES``."""
    stored = _config_from_dict(read_run_json(out).get("config"), str(out / "run.json"))
    for f in fields(TrainConfig):
        if f.name not in RESUMABLE_CHANGES | {"out"} and getattr(stored, f.name) != getattr(cfg, f.name):
            raise InputError(f"{out} was trained with {f.name}={getattr(stored, f.name)!r}, "
                             f"not {getattr(cfg, f.name)!r}; use resume_config to resume it")


def check_out(cfg: TrainConfig, out: Path) -> None:
    """InputError unless ``out`` may receive this run (resume, overwrite, a fresh or empty folder)."""
    if cfg.resume:
        check_resumable(out, cfg)
    elif not cfg.overwrite and ((out / "run.json").exists() or (out / "checkpoint").exists()):
        raise InputError(f"{out} already holds a run; add --resume to continue it, --overwrite to replace it, "
                         f"or pick another --out")
    elif not cfg.overwrite and out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir()):
        first = sorted(p.name for p in out.iterdir() if not p.name.startswith("."))[0]
        raise InputError(f"--out {str(out)!r} exists and is not a run (it holds {first!r}); pass --overwrite to "
                         f"write a run into it, or pick another --out")
    check_output_parent(out)  # missing folders are created below, once the input is checked
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} is a file; a run is a folder")
    if not os.access(out if out.is_dir() else out.parent, os.W_OK):
        raise InputError(f"output folder {str(out if out.is_dir() else out.parent)!r} is not writable")
    if cfg.tensorboard:
        try:
            from torch.utils.tensorboard import SummaryWriter  # noqa: F401
        except ImportError:
            raise InputError("--tensorboard needs the tensorboard package: pip install 'setpoint-diffusion[tensorboard]'") from None
