"""DDPM training of a UNet on dataset windows in the three modes of DESIGN §5.

    python -m diffusion train --data data/x.h5 --mode fixed-target --preset tiny --steps 2000 --out runs/x
    python -m diffusion train --out runs/x --steps 4000 --resume          # continue exactly where it stopped
    accelerate launch -m diffusion train --data data/x.h5 ... --out runs/x  # same code on GPUs (or --cpu)

    from diffusion.train import TrainConfig, train
    result = train(TrainConfig(data="data/x.h5", out="runs/x", steps=2000))

Read top to bottom, as cleanrl: ``setup(cfg) -> TrainState`` (checks, accelerate, data, models, resume),
``train_step(state, batch)`` (one optimiser step), ``validate(state)``, ``log(state, ...)``, ``save(state)``
(checkpoint and run directory) and ``train(cfg)``, the loop. Each step draws a batch (a deterministic
function of seed and step: epoch e = step // steps_per_epoch uses permutation(seed, e)), normalises it per
channel, noises it with ``conditioning_input`` (diffusion.conditioning), predicts the noise and takes the
MSE on the loss channels of the mode (eq. 14 of 2006.11239, masked). AdamW, gradient clipping, diffusers
``EMAModel``; the run directory holds the EMA weights. run.json's ``complete`` turns true only with the
last step's save, so a half-trained run is never mistaken for a finished one.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from datagen.errors import InputError
from datagen.provenance import package_versions, source_state
from datagen.threads import resolve_threads, torch_threads

from .checkpoint import load_checkpoint, save_checkpoint
from .conditioning import conditioning_input, known_mask, loss_mask, masked_mse
from .data import StepBatchSampler, WindowData, load_data, rank_seed, stack_batch
from .presets import make_unet
from .run import clear_run, save_run, training_plants, trim_metrics
from .stop import StopOnSignal
from .train_config import TrainConfig, check_config, check_out, lr_factor, resume_config

__all__ = ["TrainConfig", "TrainResult", "TrainState", "NonFiniteLoss", "StepBatchSampler", "diffusion_loss",
           "setup", "train_step", "validate", "save", "train", "resume_config"]


class NonFiniteLoss(InputError):
    """The loss became NaN or Inf; training stopped and the last good checkpoint was kept (exit code 2)."""


@dataclass(frozen=True)
class TrainResult:
    """What ``train`` did: final step, last losses, throughput (steps/s over the loop; median step time)."""

    run_dir: Path
    step: int
    start_step: int
    train_loss: float | None
    val_loss: float | None
    steps_per_s: float
    step_seconds_median: float
    step_cpu_seconds_median: float
    data_wait_share: float
    seconds: float
    main_process: bool = True
    threads: int | None = None


def prediction_target(scheduler, x0, noise, timesteps):
    """What the UNet learns to output for ``x_t = sqrt(abar) x0 + sqrt(1 - abar) noise``, by the scheduler's
    ``prediction_type``: the noise, ``x0``, or ``v = sqrt(abar) noise - sqrt(1 - abar) x0``."""
    kind = scheduler.config.prediction_type
    if kind == "epsilon":
        return noise
    if kind == "sample":
        return x0
    if kind == "v_prediction":
        return scheduler.get_velocity(x0, noise, timesteps)
    raise ValueError(f"unknown prediction_type {kind!r}")


def diffusion_loss(unet, x0, noise, timesteps, known, mode, scheduler, generator=None, *, max_ratio=0.5,
                   clean_share=0.0):
    """Training loss of one batch: MSE between ``unet``'s output and ``prediction_target`` (the noise by
    default) on the loss channels.

    x0, noise: (B, C, N, N) normalised windows and standard normal noise; timesteps (B,) long; known (C,)
    bool. The input is ``conditioning_input`` of the mode; the loss is on ``loss_mask(known, mode)``.
    """
    x_in = conditioning_input(x0, noise, timesteps, known, mode, scheduler, generator, max_ratio=max_ratio,
                              clean_share=clean_share)
    target = prediction_target(scheduler, x0, noise, timesteps)
    return masked_mse(unet(x_in, timesteps).sample, target, loss_mask(known, mode))


def _val_batches(cfg, data: WindowData, mean, std, known, scheduler, device):
    """Fixed validation inputs (x_in, t, target) at random t as in training, drawn once from a generator of
    their own, in batches of ``cfg.batch_size``."""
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
    target = prediction_target(scheduler, x0, noise, t)
    return [tuple(v[i:i + cfg.batch_size].to(device) for v in (x_in, t, target)) for i in range(0, len(x0), cfg.batch_size)]


@dataclass
class TrainState:
    """Everything the loop carries: the config, accelerate, data, models and optimiser, and the counters."""

    cfg: TrainConfig
    out: Path
    accelerator: Any
    data: WindowData
    known: tuple[str, ...]
    lmask: torch.Tensor
    kmask: torch.Tensor
    unet: Any
    ema_unet: Any
    ema: Any
    optimizer: Any
    lr_sched: Any
    scheduler: Any
    gen: torch.Generator
    mean: torch.Tensor
    std: torch.Tensor
    val: list
    batches: Any
    start: int
    seconds0: float
    cpu0: float
    threads: int | None
    stop: StopOnSignal | None = None
    bar: Any = None
    metrics: Any = None
    writer: Any = None
    last_good: int | None = None
    train_loss: float | None = None
    val_loss: float | None = None
    loss_sum: Any = None
    loss_n: int = 0
    t_start: float = field(default_factory=time.perf_counter)
    c_start: float = field(default_factory=time.process_time)
    step_times: list = field(default_factory=list)
    step_cpu: list = field(default_factory=list)
    waits: list = field(default_factory=list)

    @property
    def ckpt(self) -> Path:
        return self.out / "checkpoint"

    def seconds(self) -> tuple[float, float]:
        """(wall, CPU) seconds of training so far, the resumed run's included."""
        return self.seconds0 + time.perf_counter() - self.t_start, self.cpu0 + time.process_time() - self.c_start


def _accelerator(cfg: TrainConfig):
    from accelerate import Accelerator

    has_accelerator = torch.cuda.is_available() or bool(getattr(torch, "accelerator", None) and torch.accelerator.is_available())
    # cpu=True also when there is no accelerator: accelerate then runs torchrun-launched processes as MULTI_CPU (gloo)
    accelerator = Accelerator(cpu=cfg.device == "cpu" or not has_accelerator, mixed_precision=cfg.mixed_precision)
    if (accelerator.num_processes == 1 and os.environ.get("ACCELERATE_USE_CPU", "").lower() == "true"
            and "MASTER_ADDR" in os.environ and "WORLD_SIZE" not in os.environ):
        # `accelerate launch --cpu --num_processes N` (N > 1) without --mpirun_hostfile starts one process
        warnings.warn("accelerate launch --cpu started ONE process (its launcher needs --mpirun_hostfile for more); "
                      "for N CPU processes use: accelerate launch --multi_gpu --num_processes N", stacklevel=3)
    return accelerator


def setup(cfg: TrainConfig, stack: contextlib.ExitStack) -> TrainState:
    """Check ``cfg``, build accelerate, the data, the UNet, its EMA and optimiser, resume from the checkpoint
    when ``cfg.resume``, open the logs; what must be closed or restored is registered on ``stack``."""
    from diffusers import DDPMScheduler
    from diffusers.training_utils import EMAModel
    from tqdm.auto import tqdm

    check_config(cfg)
    out = Path(cfg.out)
    check_out(cfg, out)
    accelerator = _accelerator(cfg)
    device = accelerator.device
    data = load_data(cfg.data, history=cfg.history, target=cfg.target, val_fraction=cfg.val_fraction,
                     seed=cfg.seed, in_memory={"auto": "auto", "yes": True, "no": False}[cfg.in_memory],
                     opening=cfg.opening, first_weight=cfg.first_weight)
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
    lr_sched = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda k: lr_factor(k, cfg.steps, cfg.lr_warmup_steps, cfg.lr_schedule))
    scheduler = DDPMScheduler(num_train_timesteps=cfg.num_train_timesteps, beta_schedule=cfg.beta_schedule,
                              prediction_type=cfg.prediction)
    unet, optimizer = accelerator.prepare(unet, optimizer)
    ema.to(device)
    gen = torch.Generator(device).manual_seed(rank_seed(cfg.seed, accelerator.process_index))
    mean = torch.tensor(data.mean, dtype=torch.float32)
    std = torch.tensor(data.std, dtype=torch.float32)
    val = _val_batches(cfg, data, mean, std, kmask, scheduler, device)

    start, seconds0, cpu0 = 0, 0.0, 0.0
    if cfg.resume:
        start, seconds0, cpu0 = load_checkpoint(accelerator, out / "checkpoint", unet, ema, optimizer, lr_sched, gen)
        if start >= cfg.steps:
            raise InputError(f"{out} is already at step {start}; resume with --steps larger than {start}")
        # the checkpoint holds the lr of the curve it was saved under; with a schedule of its own length (cosine)
        # and more --steps, the resumed step must run on the new curve (no-op when nothing changed)
        now = [b * lr_factor(start, cfg.steps, cfg.lr_warmup_steps, cfg.lr_schedule) for b in lr_sched.base_lrs]
        for group, lr in zip(optimizer.param_groups, now):
            group["lr"] = lr
        lr_sched._last_lr = now
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create the run folder {str(out)!r}: {exc.strerror}") from None
    if accelerator.is_main_process:
        if cfg.overwrite and not cfg.resume:
            clear_run(out)
        trim_metrics(out / "metrics.jsonl", start)
    sampler = StepBatchSampler(len(data.train), cfg.batch_size, cfg.seed, start, accelerator.process_index,
                               accelerator.num_processes)
    loader = torch.utils.data.DataLoader(data.train, batch_sampler=sampler, collate_fn=stack_batch,
                                         num_workers=cfg.num_workers, pin_memory=device.type == "cuda")
    state = TrainState(cfg, out, accelerator, data, known, lmask.to(device), kmask.to(device), unet, ema_unet, ema,
                       optimizer, lr_sched, scheduler, gen, mean.to(device).view(1, -1, 1, 1),
                       std.to(device).view(1, -1, 1, 1), val, iter(loader), start, seconds0, cpu0, threads,
                       last_good=start if cfg.resume else None, loss_sum=torch.zeros((), device=device))
    stack.callback(_close, state)
    main = accelerator.is_main_process
    if cfg.tensorboard and main:
        from torch.utils.tensorboard import SummaryWriter  # check_out checked it imports

        state.writer = SummaryWriter(str(out / "tensorboard"))
    state.bar = tqdm(total=cfg.steps, initial=start, desc=f"train {cfg.mode}", dynamic_ncols=True,
                     disable=not (cfg.progress and main))
    state.metrics = open(out / "metrics.jsonl", "a") if main else None
    state.stop = StopOnSignal().install()  # SIGINT/SIGTERM: finish the step, save a checkpoint, exit 130/143
    state.t_start, state.c_start = time.perf_counter(), time.process_time()
    return state


def _close(state: TrainState) -> None:
    state.batches = None  # ends DataLoader workers
    if state.stop is not None:
        state.stop.restore()
    for f in (state.bar, state.metrics, state.writer):
        if f is not None:
            f.close()


def train_step(state: TrainState, batch: torch.Tensor) -> None:
    """One optimiser step on ``batch`` ((B, C, N, N) raw windows): masked MSE of the prediction, AdamW, clipping, EMA."""
    cfg, device = state.cfg, state.accelerator.device
    x0 = (batch.to(device, non_blocking=True) - state.mean) / state.std
    noise = torch.randn(x0.shape, generator=state.gen, device=device)
    t = torch.randint(0, cfg.num_train_timesteps, (x0.shape[0],), generator=state.gen, device=device)
    loss = diffusion_loss(state.unet, x0, noise, t, state.kmask, cfg.mode, state.scheduler, state.gen,
                          max_ratio=cfg.noisy_target_max_ratio, clean_share=cfg.noisy_target_clean_share)
    state.accelerator.backward(loss)
    if cfg.grad_clip > 0 and state.accelerator.sync_gradients:
        state.accelerator.clip_grad_norm_(state.unet.parameters(), cfg.grad_clip)
    state.optimizer.step()
    state.lr_sched.step()
    state.optimizer.zero_grad(set_to_none=True)
    state.ema.step(state.unet.parameters())
    state.loss_sum += loss.detach()
    state.loss_n += 1


@torch.no_grad()
def validate(state: TrainState) -> float | None:
    """The training loss of the EMA weights on the fixed validation batches (None without validation runs)."""
    if not state.val:
        return None
    state.ema.copy_to(state.ema_unet.parameters())
    total, count = 0.0, 0
    for x_in, t, target in state.val:
        total += float(masked_mse(state.ema_unet(x_in, t).sample, target, state.lmask)) * len(x_in)
        count += len(x_in)
    return total / count


def _mean_loss(state: TrainState, done: int) -> float:
    """Mean train loss since the last call (all processes); NonFiniteLoss when it is NaN or Inf."""
    mean_loss = float(state.accelerator.reduce(state.loss_sum, "mean")) / state.loss_n
    state.loss_sum, state.loss_n = torch.zeros((), device=state.accelerator.device), 0
    if not math.isfinite(mean_loss):
        kept = (f"the last good checkpoint (step {state.last_good}) is kept in {state.ckpt}"
                if state.last_good is not None else "no checkpoint had been written yet")
        raise NonFiniteLoss(f"training loss became {mean_loss} by step {done}; stopped, {kept}; "
                            f"lower --lr or check the data")
    return mean_loss


def log(state: TrainState, done: int, validated: bool) -> None:
    """One metrics.jsonl line (and TensorBoard scalars) for step ``done``; the progress bar's losses."""
    seconds, cpu_seconds = state.seconds()
    lr = state.lr_sched.get_last_lr()[0]
    if state.metrics is not None:
        row = {"step": done, "train_loss": state.train_loss, "val_loss": state.val_loss if validated else None,
               "lr": lr, "seconds": round(seconds, 3), "cpu_seconds": round(cpu_seconds, 3)}
        state.metrics.write(json.dumps(row) + "\n")
        state.metrics.flush()
    if state.writer is not None:
        state.writer.add_scalar("train_loss", state.train_loss, done)
        state.writer.add_scalar("lr", lr, done)
        if validated and state.val_loss is not None:
            state.writer.add_scalar("val_loss", state.val_loss, done)
    state.bar.set_postfix(loss=f"{state.train_loss:.4g}",
                          **({"val": f"{state.val_loss:.4g}"} if state.val_loss is not None else {}))


def save(state: TrainState, done: int) -> None:
    """Checkpoint (all processes) and the run directory with the EMA weights (main process) at step ``done``;
    run.json's ``complete`` is true only at the last step."""
    seconds, cpu_seconds = state.seconds()
    acc = state.accelerator
    save_checkpoint(acc, state.ckpt, state.unet, state.ema, state.optimizer, state.lr_sched, state.gen, done,
                    seconds, cpu_seconds)
    if acc.is_main_process:
        state.ema.copy_to(state.ema_unet.parameters())
        save_run(state.out, state.ema_unet, state.scheduler, _meta(state, done, complete=done == state.cfg.steps))
    acc.wait_for_everyone()
    state.last_good = done


def _meta(state: TrainState, step: int, complete: bool) -> dict:
    """run.json content (DESIGN §4 / contract run_schema 1) besides run_schema and the weights hash."""
    cfg, data = state.cfg, state.data
    return {
        "mode": cfg.mode, "channels": list(data.channels), "known": list(state.known), "grid": data.grid,
        "preset": cfg.preset, "norm": {"mean": data.mean.tolist(), "std": data.std.tolist()},
        "target": data.target, "noisy_target_max_ratio": cfg.noisy_target_max_ratio,
        "noisy_target_clean_share": cfg.noisy_target_clean_share, "step_p95": data.step_p95,
        "history": cfg.history, "seed": cfg.seed, "step": step, "complete": complete,
        "train_loss": state.train_loss, "val_loss": state.val_loss,
        "data": {"path": data.path, "runs": data.info.runs, "steps": data.info.steps, "grid": data.grid,
                 "train_windows": len(data.train_runs) * data.train.per_run,  # distinct windows, whatever first_weight
                 "val_runs": data.val_runs.tolist(),
                 # generation seed, topology, family and plant hashes: evaluation refuses these plants
                 **training_plants(data.path)},
        "config": asdict(cfg),
        "versions": package_versions(), **source_state(),
    }


def _result(state: TrainState) -> TrainResult:
    loop = time.perf_counter() - state.t_start
    n = state.cfg.steps - state.start
    timed = state.step_times[1:] or state.step_times  # the first step pays for warm-up
    cpu = state.step_cpu[1:] or state.step_cpu
    return TrainResult(
        run_dir=state.out, step=state.cfg.steps, start_step=state.start, train_loss=state.train_loss,
        val_loss=state.val_loss, steps_per_s=n / loop if loop > 0 else float("nan"),
        step_seconds_median=float(np.median(timed)) if timed else float("nan"),
        step_cpu_seconds_median=float(np.median(cpu)) if cpu else float("nan"),
        data_wait_share=float(np.sum(state.waits[1:] or state.waits) / max(np.sum(timed), 1e-12)) if timed else 0.0,
        seconds=state.seconds0 + loop, main_process=state.accelerator.is_main_process, threads=state.threads,
    )


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or with ``cfg.resume`` continue) a run; writes ``cfg.out`` and returns a ``TrainResult``.

    On CPU the loop runs with ``cfg.threads`` torch threads (None: ``datagen.threads.torch_threads_for``
    of the step's pixels); the previous thread count is restored afterwards.
    Raises ``InputError`` for bad input and ``NonFiniteLoss`` (an InputError) when the loss turns NaN/Inf.
    """
    with contextlib.ExitStack() as stack:
        state = setup(cfg, stack)
        for step in range(state.start, cfg.steps):
            t0, c0 = time.perf_counter(), time.process_time()
            batch = next(state.batches)
            t1 = time.perf_counter()
            train_step(state, batch)
            done = step + 1
            state.step_times.append(time.perf_counter() - t0)
            state.step_cpu.append(time.process_time() - c0)
            state.waits.append(t1 - t0)
            is_last = done == cfg.steps
            do_val = is_last or (cfg.val_every > 0 and done % cfg.val_every == 0)
            stop_now = state.stop.requested(state.accelerator)
            do_ckpt = is_last or done % cfg.checkpoint_every == 0 or stop_now
            if not (is_last or do_val or do_ckpt or done % cfg.log_every == 0):
                continue
            state.train_loss = _mean_loss(state, done)
            if do_val and state.accelerator.is_main_process:
                state.val_loss = validate(state)
            log(state, done, do_val)
            if do_ckpt:
                save(state, done)
            state.bar.update(done - state.bar.n)
            if stop_now:
                raise state.stop.interrupted(done, state.ckpt, state.out)
        return _result(state)
