"""DDPM training of a UNet on dataset windows in the three modes of DESIGN §5.

    python -m diffusion train --data data/x.h5 --mode fixed-target --preset tiny --steps 2000 --out runs/x
    python -m diffusion train --out runs/x --steps 4000 --resume          # continue exactly where it stopped
    accelerate launch -m diffusion train --data data/x.h5 ... --out runs/x  # same code on GPUs (or --cpu)

    from diffusion.train import TrainConfig, train
    result = train(TrainConfig(data="data/x.h5", out="runs/x", steps=2000))

Each step draws a batch (a deterministic function of seed and step: epoch e = step // steps_per_epoch uses
permutation(seed, e)), normalises it per channel, noises it with ``conditioning_input`` (diffusion.conditioning),
predicts the noise and takes the MSE on the loss channels of the mode (eq. 14 of 2006.11239, masked).
AdamW, gradient clipping, diffusers ``EMAModel``; the run directory holds the EMA weights.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch

from datagen.outputs import check_output_parent
from datagen.errors import InputError
from datagen.provenance import git_commit, package_versions
from datagen.threads import resolve_threads, torch_threads

from .checkpoint import load_checkpoint, save_checkpoint
from .data import TARGETS, StepBatchSampler, WindowData, load_data, stack_batch
from .presets import PRESETS, make_unet
from .conditioning import MODES, conditioning_input, known_mask, loss_mask
from .run import BETA_SCHEDULES, read_run_json, save_run
from .stop import StopOnSignal

__all__ = ["TrainConfig", "TrainResult", "NonFiniteLoss", "StepBatchSampler", "diffusion_loss", "train", "resume_config"]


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
    grad_clip: float = 1.0
    """Clip the gradient's global norm to this (0: no clipping)."""
    num_train_timesteps: int = 1000
    """DDPMScheduler training steps."""
    beta_schedule: str = "linear"
    """DDPMScheduler beta schedule (``linear``, ``scaled_linear``, ``squaredcos_cap_v2``)."""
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


class NonFiniteLoss(InputError):
    """The loss became NaN or Inf; training stopped and the last good checkpoint was kept (exit code 2)."""


@dataclass(frozen=True)
class TrainResult:
    """What ``train`` did: final step, last losses (val_x0_mse: see ``_val_loss``), throughput (steps/s over the loop; median step time)."""

    run_dir: Path
    step: int
    start_step: int
    train_loss: float | None
    val_loss: float | None
    val_x0_mse: float | None
    steps_per_s: float
    step_seconds_median: float
    step_cpu_seconds_median: float
    data_wait_share: float
    seconds: float
    main_process: bool = True
    threads: int | None = None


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
    _check_config(stored)
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    if overrides.get("known") is not None:
        overrides["known"] = tuple(overrides["known"])
    for key, value in overrides.items():
        before = tuple(run_json.get("known") or ()) if key == "known" else getattr(stored, key, None)
        if key not in RESUMABLE_CHANGES and key != "out" and before != value:
            raise InputError(f"{out} was trained with {key.replace('_', '-')}={before!r}, not {value!r}; "
                             f"drop that option to resume, or start a new run")
    return replace(stored, **{k: v for k, v in overrides.items() if k in RESUMABLE_CHANGES}, out=str(out), resume=True)


def _check_config(cfg: TrainConfig) -> None:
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
    if cfg.beta_schedule not in BETA_SCHEDULES:
        raise InputError(f"unknown beta schedule {cfg.beta_schedule!r}; schedules are {','.join(BETA_SCHEDULES)}")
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


def _masked_mse(pred: torch.Tensor, noise: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the channels where ``mask`` (C,) is True (a weighted sum: no host sync)."""
    sq = torch.square(pred.float() - noise.float())
    w = mask.to(device=sq.device, dtype=sq.dtype).view(1, -1, 1, 1)
    return (sq * w).sum() / (w.sum() * sq.shape[0] * sq.shape[2] * sq.shape[3])


def diffusion_loss(unet, x0, noise, timesteps, known, mode, scheduler, generator=None, *, max_ratio=0.5,
                   clean_share=0.0):
    """Training loss of one batch: MSE between ``unet``'s noise prediction and ``noise`` on the loss channels.

    x0, noise: (B, C, N, N) normalised windows and standard normal noise; timesteps (B,) long; known (C,)
    bool. The input is ``conditioning_input`` of the mode; the loss is on ``loss_mask(known, mode)``.
    """
    x_in = conditioning_input(x0, noise, timesteps, known, mode, scheduler, generator, max_ratio=max_ratio,
                              clean_share=clean_share)
    return _masked_mse(unet(x_in, timesteps).sample, noise, loss_mask(known, mode))


def _val_batches(cfg, data: WindowData, mean, std, known, scheduler, device):
    """Fixed validation inputs, drawn once from a generator of their own.

    Per batch: (x_in, t, noise) at random t as in training, and (x_top, x0) at t = T - 1, the pure-noise
    level, where only the known channels can tell the network anything about x0.
    """
    if data.val is None:
        return []
    n = min(cfg.val_windows, len(data.val))
    idx = np.unique(np.linspace(0, len(data.val) - 1, n).round().astype(np.int64))
    x0 = (data.val.__getitems__(idx) - mean.view(1, -1, 1, 1)) / std.view(1, -1, 1, 1)
    g = torch.Generator().manual_seed(cfg.seed + 104729)
    noise = torch.randn(x0.shape, generator=g)
    t = torch.randint(0, cfg.num_train_timesteps, (len(x0),), generator=g)
    x_in = conditioning_input(x0, noise, t, known, cfg.mode, scheduler, g, max_ratio=cfg.noisy_target_max_ratio,
                              clean_share=cfg.noisy_target_clean_share)
    top = torch.full_like(t, cfg.num_train_timesteps - 1)
    x_top = conditioning_input(x0, noise, top, known, cfg.mode, scheduler, g, max_ratio=0.0)  # as sampling does
    out = []
    for i in range(0, len(x0), cfg.batch_size):
        out.append(tuple(v[i:i + cfg.batch_size].to(device) for v in (x_in, t, noise, x_top, top, x0)))
    return out


@torch.no_grad()
def _val_loss(model, batches, mask, scheduler) -> tuple[float | None, float | None]:
    """(val_loss, val_x0_mse): the training loss on the fixed batches, and the MSE (normalised units, loss
    channels) of the one-step x0 prediction from t = T - 1, x0_hat = (x_t - sqrt(1 - abar) eps) / sqrt(abar)
    (eq. 15 of 2006.11239): how well the known channels alone determine the unknown ones. The first is
    dominated by easy denoising at small t; the second is what a controller sampling from noise relies on."""
    if not batches:
        return None, None
    total, total_x0, count = 0.0, 0.0, 0
    for x_in, t, noise, x_top, top, x0 in batches:
        total += float(_masked_mse(model(x_in, t).sample, noise, mask)) * len(x_in)
        abar = scheduler.alphas_cumprod.to(x0.device)[top].view(-1, 1, 1, 1)
        x0_hat = (x_top - (1 - abar).sqrt() * model(x_top, top).sample) / abar.sqrt()
        total_x0 += float(_masked_mse(x0_hat, x0, mask)) * len(x_in)
        count += len(x_in)
    return total / count, total_x0 / count


def _rank_seed(seed: int, rank: int) -> int:
    return int(np.random.SeedSequence([seed, rank, 0x7A]).generate_state(1)[0])


def _meta(cfg: TrainConfig, data: WindowData, known: tuple[str, ...], step: int, train_loss, val_loss,
          val_x0_mse) -> dict:
    """run.json content (DESIGN §4 / contract run_schema 1) besides run_schema and the weights hash."""
    return {
        "mode": cfg.mode, "channels": list(data.channels), "known": list(known), "grid": data.grid,
        "preset": cfg.preset, "norm": {"mean": data.mean.tolist(), "std": data.std.tolist()},
        "target": data.target, "noisy_target_max_ratio": cfg.noisy_target_max_ratio,
        "noisy_target_clean_share": cfg.noisy_target_clean_share, "step_p95": data.step_p95,
        "history": cfg.history, "seed": cfg.seed, "step": step, "train_loss": train_loss, "val_loss": val_loss,
        "val_x0_mse": val_x0_mse,
        "data": {"path": data.path, "runs": data.info.runs, "steps": data.info.steps, "grid": data.grid,
                 "train_windows": len(data.train), "val_runs": data.val_runs.tolist(),
                 # generation seed, topology, family and plant hashes: evaluation refuses these plants
                 **_training_plants(data.path)},
        "config": asdict(cfg),
        "versions": package_versions(), "git_commit": git_commit(),
    }


def _training_plants(path) -> dict:
    """``dataset_fingerprint`` of the training file, under run.json's ``data`` (held-out guard, issue 11)."""
    from datagen.fingerprint import dataset_fingerprint

    fp = dataset_fingerprint(path)
    return {"generation_seed": fp["seed"], "topology": fp["topology"], "family": fp["family"],
            "plant_hashes": fp["plant_hashes"]}


def _trim_metrics(path: Path, step: int) -> None:
    """Keep the metrics lines up to ``step`` (a resumed run rewrites what came after its checkpoint)."""
    if not path.is_file():
        return
    keep = []
    for i, ln in enumerate(path.read_text().splitlines()):
        try:
            rec = json.loads(ln) if ln.strip() else None
            if rec is not None and not (isinstance(rec, dict) and isinstance(rec.get("step"), int)):
                raise ValueError("no integer 'step'")
        except ValueError as exc:
            raise InputError(f"{path}: line {i + 1} is not a metrics record ({exc}); fix or delete that line") from None
        if rec is not None and rec["step"] <= step:
            keep.append(ln)
    path.write_text("".join(ln + "\n" for ln in keep))


def _clear_run(out: Path) -> None:
    """``--overwrite`` of a folder holding a run: delete the run's files, so nothing of it is mixed in."""
    import shutil

    for name in ("run.json", "metrics.jsonl"):
        (out / name).unlink(missing_ok=True)
    for name in ("checkpoint", "unet", "scheduler", "tensorboard"):
        shutil.rmtree(out / name, ignore_errors=True)


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or with ``cfg.resume`` continue) a run; writes ``cfg.out`` and returns a ``TrainResult``.

    On CPU the loop runs with ``cfg.threads`` torch threads (None: ``datagen.threads.torch_threads_for``
    of the step's pixels); the previous thread count is restored afterwards.
    Raises ``InputError`` for bad input and ``NonFiniteLoss`` (an InputError) when the loss turns NaN/Inf.
    """
    with contextlib.ExitStack() as stack:
        return _train(cfg, stack)


def _train(cfg: TrainConfig, stack: contextlib.ExitStack) -> TrainResult:
    from accelerate import Accelerator
    from diffusers import DDPMScheduler
    from diffusers.training_utils import EMAModel
    from tqdm.auto import tqdm

    _check_config(cfg)
    out = Path(cfg.out)
    if cfg.resume:
        stored = _config_from_dict(read_run_json(out).get("config"), str(out / "run.json"))
        for f in fields(TrainConfig):
            if f.name not in RESUMABLE_CHANGES | {"out"} and getattr(stored, f.name) != getattr(cfg, f.name):
                raise InputError(f"{out} was trained with {f.name}={getattr(stored, f.name)!r}, "
                                 f"not {getattr(cfg, f.name)!r}; use resume_config to resume it")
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
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            raise InputError("--tensorboard needs the tensorboard package: pip install 'setpoint-diffusion[tensorboard]'") from None

    has_accelerator = torch.cuda.is_available() or bool(getattr(torch, "accelerator", None) and torch.accelerator.is_available())
    # cpu=True also when there is no accelerator: accelerate then runs torchrun-launched processes as MULTI_CPU (gloo)
    accelerator = Accelerator(cpu=cfg.device == "cpu" or not has_accelerator, mixed_precision=cfg.mixed_precision)
    device = accelerator.device
    if (accelerator.num_processes == 1 and os.environ.get("ACCELERATE_USE_CPU", "").lower() == "true"
            and "MASTER_ADDR" in os.environ and "WORLD_SIZE" not in os.environ):
        # `accelerate launch --cpu --num_processes N` (N > 1) without --mpirun_hostfile starts one process
        warnings.warn("accelerate launch --cpu started ONE process (its launcher needs --mpirun_hostfile for more); "
                      "for N CPU processes use: accelerate launch --multi_gpu --num_processes N", stacklevel=2)
    data = load_data(cfg.data, history=cfg.history, target=cfg.target, val_fraction=cfg.val_fraction,
                     seed=cfg.seed, in_memory={"auto": "auto", "yes": True, "no": False}[cfg.in_memory])
    threads = None
    if device.type == "cpu":
        threads = resolve_threads(cfg.threads, cfg.batch_size * data.grid * data.grid)
        stack.enter_context(torch_threads(threads))
    known = tuple(cfg.known) if cfg.known is not None else tuple(c for c in data.channels if c != "a")
    kmask = known_mask(data.channels, known)
    lmask = loss_mask(kmask, cfg.mode)
    if not lmask.any():
        raise InputError(f"every channel is known in mode {cfg.mode}; leave at least one unknown (e.g. --known s_prev,a_prev,s,s_next)")

    torch.manual_seed(cfg.seed)
    unet = make_unet(cfg.preset, len(data.channels), data.grid)
    ema_unet = make_unet(cfg.preset, len(data.channels), data.grid).to(device).eval()  # holds EMA weights for val/saving
    ema = EMAModel(unet.parameters(), decay=cfg.ema_decay, foreach=True)
    optimizer = torch.optim.AdamW(unet.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = cfg.lr_warmup_steps
    lr_sched = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: min(1.0, (k + 1) / warm) if warm > 0 else 1.0)
    scheduler = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule)
    unet, optimizer = accelerator.prepare(unet, optimizer)
    ema.to(device)
    gen = torch.Generator(device).manual_seed(_rank_seed(cfg.seed, accelerator.process_index))
    mean = torch.tensor(data.mean, dtype=torch.float32)
    std = torch.tensor(data.std, dtype=torch.float32)
    val = _val_batches(cfg, data, mean, std, kmask, scheduler, device)
    mean_d, std_d = mean.to(device).view(1, -1, 1, 1), std.to(device).view(1, -1, 1, 1)
    kmask_d, lmask_d = kmask.to(device), lmask.to(device)

    ckpt, metrics_path = out / "checkpoint", out / "metrics.jsonl"
    start, seconds0, cpu0 = 0, 0.0, 0.0
    if cfg.resume:
        start, seconds0, cpu0 = load_checkpoint(accelerator, ckpt, unet, ema, optimizer, lr_sched, gen)
        if start >= cfg.steps:
            raise InputError(f"{out} is already at step {start}; resume with --steps larger than {start}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the run folder {str(out)!r}: {exc.strerror}") from None
    if accelerator.is_main_process:
        if cfg.overwrite and not cfg.resume:
            _clear_run(out)
        _trim_metrics(metrics_path, start)
    sampler = StepBatchSampler(len(data.train), cfg.batch_size, cfg.seed, start, accelerator.process_index,
                               accelerator.num_processes)
    loader = torch.utils.data.DataLoader(data.train, batch_sampler=sampler, collate_fn=stack_batch,
                                         num_workers=cfg.num_workers, pin_memory=device.type == "cuda")
    writer = None
    if cfg.tensorboard and accelerator.is_main_process:
        writer = SummaryWriter(str(out / "tensorboard"))

    bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.mode}", dynamic_ncols=True,
               disable=not (cfg.progress and accelerator.is_main_process))
    metrics = open(metrics_path, "a") if accelerator.is_main_process else None
    t_start, c_start = time.perf_counter(), time.process_time()
    step_times, step_cpu, waits = [], [], []
    loss_sum, loss_n = torch.zeros((), device=device), 0
    train_loss = val_loss = val_x0 = None
    last_good = start if cfg.resume else None
    step = start
    it = iter(loader)
    stop = StopOnSignal().install()  # SIGINT/SIGTERM: finish the step, save a checkpoint, exit 130/143
    try:
        for step in range(start, cfg.steps):
            t0, c0 = time.perf_counter(), time.process_time()
            raw = next(it)
            t1 = time.perf_counter()
            x0 = (raw.to(device, non_blocking=True) - mean_d) / std_d
            noise = torch.randn(x0.shape, generator=gen, device=device)
            t = torch.randint(0, cfg.num_train_timesteps, (x0.shape[0],), generator=gen, device=device)
            loss = diffusion_loss(unet, x0, noise, t, kmask_d, cfg.mode, scheduler, gen, max_ratio=cfg.noisy_target_max_ratio,
                                  clean_share=cfg.noisy_target_clean_share)
            accelerator.backward(loss)
            if cfg.grad_clip > 0 and accelerator.sync_gradients:
                accelerator.clip_grad_norm_(unet.parameters(), cfg.grad_clip)
            optimizer.step()
            lr_sched.step()
            optimizer.zero_grad(set_to_none=True)
            ema.step(unet.parameters())
            loss_sum += loss.detach()
            loss_n += 1
            done = step + 1
            step_times.append(time.perf_counter() - t0)
            step_cpu.append(time.process_time() - c0)
            waits.append(t1 - t0)
            is_last = done == cfg.steps
            do_val = is_last or (cfg.val_every > 0 and done % cfg.val_every == 0)
            stop_now = stop.requested(accelerator)
            do_ckpt = is_last or done % cfg.checkpoint_every == 0 or stop_now
            if not (is_last or do_val or do_ckpt or done % cfg.log_every == 0):
                continue
            mean_loss = float(accelerator.reduce(loss_sum, "mean")) / loss_n
            loss_sum, loss_n = torch.zeros((), device=device), 0
            if not math.isfinite(mean_loss):
                kept = (f"the last good checkpoint (step {last_good}) is kept in {ckpt}" if last_good is not None
                        else "no checkpoint had been written yet")
                raise NonFiniteLoss(f"training loss became {mean_loss} by step {done}; stopped, {kept}; "
                                    f"lower --lr or check the data")
            train_loss = mean_loss
            if do_val and accelerator.is_main_process:
                ema.copy_to(ema_unet.parameters())
                val_loss, val_x0 = _val_loss(ema_unet, val, lmask_d, scheduler)
            seconds = seconds0 + time.perf_counter() - t_start
            cpu_seconds = cpu0 + time.process_time() - c_start
            lr = lr_sched.get_last_lr()[0]
            if metrics is not None:
                row = {"step": done, "train_loss": train_loss, "val_loss": val_loss if do_val else None,
                       "val_x0_mse": val_x0 if do_val else None, "lr": lr, "seconds": round(seconds, 3),
                       "cpu_seconds": round(cpu_seconds, 3)}
                metrics.write(json.dumps(row) + "\n")
                metrics.flush()
                if writer is not None:
                    writer.add_scalar("train_loss", train_loss, done)
                    writer.add_scalar("lr", lr, done)
                    if do_val and val_loss is not None:
                        writer.add_scalar("val_loss", val_loss, done)
                        writer.add_scalar("val_x0_mse", val_x0, done)
            bar.set_postfix(loss=f"{train_loss:.4g}", **({"val": f"{val_loss:.4g}"} if val_loss is not None else {}))
            if do_ckpt:
                save_checkpoint(accelerator, ckpt, unet, ema, optimizer, lr_sched, gen, done, seconds, cpu_seconds)
                if accelerator.is_main_process:
                    ema.copy_to(ema_unet.parameters())
                    save_run(out, ema_unet, scheduler, _meta(cfg, data, known, done, train_loss, val_loss, val_x0))
                accelerator.wait_for_everyone()
                last_good = done
            bar.update(done - bar.n)
            if stop_now:
                raise stop.interrupted(done, ckpt, out)
    finally:
        stop.restore()
        bar.close()
        del it
        if metrics is not None:
            metrics.close()
        if writer is not None:
            writer.close()
    loop = time.perf_counter() - t_start
    n = cfg.steps - start
    timed = step_times[1:] or step_times  # the first step pays for warm-up
    return TrainResult(
        run_dir=out, step=cfg.steps, start_step=start, train_loss=train_loss, val_loss=val_loss, val_x0_mse=val_x0,
        steps_per_s=n / loop if loop > 0 else float("nan"),
        step_seconds_median=float(np.median(timed)) if timed else float("nan"),
        step_cpu_seconds_median=float(np.median(step_cpu[1:] or step_cpu)) if step_cpu else float("nan"),
        data_wait_share=float(np.sum(waits[1:] or waits) / max(np.sum(timed), 1e-12)) if timed else 0.0,
        seconds=seconds0 + loop, main_process=accelerator.is_main_process, threads=threads,
    )
