"""Distil a trained run into a one-pass student that returns the teacher's median action (issue 13).

    python -m diffusion distill --model runs/x --data data/x.h5 --steps 2000 --out runs/x-student
    python -m diffusion distill --out runs/x-student --steps 4000 --resume        # continues exactly

    from diffusion import DiffusionController
    ctrl = DiffusionController.from_pretrained("runs/x-student")   # the student's defaults: DDIM, 1 step, k = 1

Method: **one-step distillation of the teacher's sampler output** (Luhman & Luhman 2021, *Knowledge
Distillation in Iterative Generative Models for Improved Sampling Speed*, arXiv:2101.02388), with the
teacher's *k-sample median* as the target. Their objective trains a student f_s to map the noise x_T in one
pass to the sample the teacher's deterministic DDIM sampler makes from the same x_T,

    L_student = E_{x_T} || f_s(x_T) - DDIM_teacher(x_T) ||^2.

Here the teacher's controller output is the per-cell median of k DDIM samples, which depends on the known
channels c (s_prev, a_prev, s, s_next of a window, fixed-target / noisy-target conditioning) and on k noise
draws, not on one x_T. So the target is the teacher's median action and the student sees a fresh x_T:

    L = E_{c, x_T} sum_{unknown channels} || f_s([c, x_T], T - 1) - median_j DDIM_K(c, x_T^(j)) ||^2,   j = 1..k,

with known channels clean in the input, as the teacher was trained (``diffusion.conditioning.conditioning_input``
at t = T - 1 with the unknown channels = x_T, exactly the teacher's first sampling input). The student
predicts x0 directly: its ``scheduler/`` is the teacher's with ``prediction_type="sample"``, so one DDIM
step from t = T - 1 (trailing spacing) to abar = 1 returns the student's output unchanged, and the ordinary
sampling loop (``diffusion.sample.sample``) runs it in ONE network pass. This is neither consistency
distillation (Song et al. 2023; Prasad et al. 2024, Consistency Policy) nor progressive distillation
(Salimans & Ho 2022): it answers both of issue 13's first items at once (one pass, and the median of k
samples at the cost of one) because the target is deterministic given the conditioning; it does not keep a
diverse sampler. The regression learns the conditional mean of the teacher's median over its noise draws.

Procedure: the teacher labels a fixed pool of ``pool`` training windows and ``val_windows`` validation
windows of ``--data`` once (median of ``teacher_samples`` samples of ``teacher_sampler``-``teacher_steps``,
one seeded generator; stored in ``<out>/distill_targets.safetensors``, hash in ``distill_targets.json``),
then the student (initialised from the teacher's weights, ``init="teacher"``) is trained on the pool with
the trainer's pieces: AdamW, gradient clipping, ``EMAModel``, ``StepBatchSampler`` order, checkpoints and
exact resume (``diffusion.checkpoint``), ``metrics.jsonl``, atomic run files (``diffusion.run.save_run``).
Normalisation is the teacher's (run.json ``norm``), not refitted.

The output is an ordinary run folder: ``unet/`` (EMA weights), ``scheduler/``, ``run.json`` with the
teacher's channels/known/norm, ``teacher`` (path, weights hash, its sampler), ``sampling`` (the student's
defaults, read by ``DiffusionController.from_pretrained``) and ``distill`` (method, validation numbers).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from datagen.errors import InputError
from datagen.outputs import atomic_path, write_json
from datagen.provenance import package_versions, source_state

from .checkpoint import load_checkpoint, save_checkpoint
from .conditioning import conditioning_input, loss_mask, masked_mse, resolve_conditioning
from .data import StepBatchSampler, load_data, rank_seed
from .distill_config import RESUMABLE_CHANGES, DistillConfig, check_distill_config, resume_distill_config
from .run import _sha256, load_run, read_run_json, save_run, trim_metrics
from .sample import SamplerConfig, make_scheduler, sample

__all__ = ["DistillConfig", "DistillResult", "distill", "resume_distill_config", "METHOD",
           "STUDENT_SAMPLING", "student_input"]

METHOD = "median-regression"
"""run.json ``distill.method``: one-step regression onto the teacher's k-sample median (module docstring)."""

STUDENT_SAMPLING = {"sampler": "ddim", "steps": 1, "samples": 1}
"""The student's defaults, stored as run.json ``sampling``: one DDIM step from t = T - 1 = one UNet pass."""

TARGETS_FILE = "distill_targets.safetensors"
_LABEL_CHUNK = 128  # windows per teacher call (times k rows); fixed so that the labels are the same bytes


@dataclass(frozen=True)
class DistillResult:
    run_dir: Path
    step: int
    start_step: int
    train_loss: float | None
    val_loss: float | None
    val_action_mae: float | None
    label_seconds: float
    steps_per_s: float


def student_input(x0: torch.Tensor, x_T: torch.Tensor, known: torch.Tensor, mode: str, scheduler) -> tuple[torch.Tensor, torch.Tensor]:
    """(x_in, t): the network input of the student, = the teacher's first sampling input at t = T - 1.

    x0: (B, C, N, N) normalised windows (only the known channels are read); x_T: (B, C, N, N) standard normal.
    """
    T = int(scheduler.config.num_train_timesteps)
    t = torch.full((x0.shape[0],), T - 1, dtype=torch.long, device=x0.device)
    return conditioning_input(x0, x_T, t, known, mode, scheduler, x_t=x_T, max_ratio=0.0), t


def _label(teacher, windows: torch.Tensor, kmask: torch.Tensor, cfg: DistillConfig, gen: torch.Generator,
           progress: bool, desc: str) -> torch.Tensor:
    """Per-cell median (over ``teacher_samples`` samples) of the teacher's normalised windows, (M, C, N, N)."""
    from tqdm.auto import tqdm

    scfg = SamplerConfig(sampler=cfg.teacher_sampler, steps=cfg.teacher_steps)
    sched = make_scheduler(dict(teacher.scheduler.config), scfg)
    cond = resolve_conditioning("auto", teacher.mode, teacher.known, teacher.known)
    k, out = cfg.teacher_samples, []
    for lo in tqdm(range(0, len(windows), _LABEL_CHUNK), desc=desc, disable=not progress, dynamic_ncols=True):
        x0 = teacher.normalize(windows[lo:lo + _LABEL_CHUNK].to(teacher.device))
        B = x0.shape[0]
        x = sample(teacher.unet, teacher.scheduler, x0.repeat(k, 1, 1, 1), kmask, mode=teacher.mode, config=scfg,
                   conditioning=cond, generator=gen, sampling_scheduler=sched)
        out.append(x.reshape(k, B, *x.shape[1:]).median(dim=0).values.cpu())  # the controller's median (lower middle)
    return torch.cat(out) if out else torch.empty(0, *windows.shape[1:])


def _with_requests(windows: torch.Tensor, teacher, share: float, seed: int) -> torch.Tensor:
    """``windows`` (raw units) with the ``s_next`` channel of a seeded ``share`` of them replaced by per-cell
    requests ``s + U(-1, 1) * step_p95`` (``DistillConfig.requests``)."""
    if share <= 0 or len(windows) == 0:
        return windows
    ch = list(teacher.channels)
    if "s_next" not in ch or "s" not in ch:
        raise InputError(f"requests needs a teacher with channels s and s_next, got {','.join(ch)}")
    lim = teacher.config.get("step_p95")
    if not lim:
        raise InputError("requests needs the teacher's step_p95 (run.json), which this teacher lacks")
    rng = np.random.default_rng([seed, 0xD3])
    pick = rng.random(len(windows)) < share
    out = windows.clone()
    i, j = ch.index("s_next"), ch.index("s")
    u = torch.from_numpy(rng.uniform(-1.0, 1.0, (int(pick.sum()),) + tuple(windows.shape[2:]))).to(windows.dtype)
    out[torch.from_numpy(pick), i] = windows[torch.from_numpy(pick), j] + float(lim) * u
    return out


def _pool_windows(data, cfg: DistillConfig) -> tuple[torch.Tensor, torch.Tensor]:
    n = min(cfg.pool, len(data.train))
    perm = np.random.default_rng([cfg.seed, 0xD1]).permutation(len(data.train))
    idx = np.sort(perm[np.unique(np.linspace(0, len(perm) - 1, n).round().astype(np.int64))])
    train = data.train.__getitems__(idx)
    val = torch.empty(0, *train.shape[1:])
    if data.val is not None and cfg.val_windows > 0:
        m = min(cfg.val_windows, len(data.val))
        vidx = np.unique(np.linspace(0, len(data.val) - 1, m).round().astype(np.int64))
        val = data.val.__getitems__(vidx)
    return train.float(), val.float()


def _targets(out: Path, teacher, data, kmask, cfg: DistillConfig, resume: bool) -> tuple[dict, float]:
    """The labelled pool: {"train_windows", "train_target", "val_windows", "val_target"} (CPU tensors) and the
    seconds spent labelling (0 when read back from ``<out>/distill_targets.safetensors`` on resume)."""
    from safetensors.torch import load_file, save_file

    path, meta_path = out / TARGETS_FILE, out / "distill_targets.json"
    if resume:
        if not path.is_file() or not meta_path.is_file():
            raise InputError(f"{out}: cannot resume, missing {TARGETS_FILE}")
        if json.loads(meta_path.read_text()).get("sha256") != _sha256(path):
            raise InputError(f"{path}: does not match the sha256 in distill_targets.json (modified or truncated)")
        return load_file(path), 0.0
    t0 = time.perf_counter()
    train_w, val_w = _pool_windows(data, cfg)
    train_w = _with_requests(train_w, teacher, cfg.requests, cfg.seed)
    val_w = _with_requests(val_w, teacher, cfg.requests, cfg.seed + 1)
    gen = torch.Generator(teacher.device).manual_seed(rank_seed(cfg.seed, 0xD2))
    tensors = {
        "train_windows": train_w.contiguous(),
        "train_target": _label(teacher, train_w, kmask, cfg, gen, cfg.progress, "teacher labels").contiguous(),
        "val_windows": val_w.contiguous(),
        "val_target": _label(teacher, val_w, kmask, cfg, gen, cfg.progress, "teacher labels (val)").contiguous(),
    }
    seconds = time.perf_counter() - t0
    tmp = atomic_path(path)
    try:
        save_file(tensors, str(tmp))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    write_json(meta_path, {"sha256": _sha256(path), "pool": len(train_w), "val_windows": len(val_w),
                           "label_seconds": round(seconds, 3), "teacher_sampler": cfg.teacher_sampler,
                           "teacher_steps": cfg.teacher_steps, "teacher_samples": cfg.teacher_samples})
    return tensors, seconds


@torch.no_grad()
def _validate(model, teacher, tensors, kmask, lmask, mode, scheduler, seed, a_idx) -> tuple[float | None, float | None]:
    """(val_loss, val_action_mae): the loss on the validation pool (fixed x_T) and the mean |a_student - a_teacher|
    in raw action units after clipping both to [-1, 1] (what a controller would emit)."""
    w = tensors["val_windows"]
    if len(w) == 0:
        return None, None
    device = next(model.parameters()).device
    g = torch.Generator().manual_seed(seed + 104729)
    total = mae = 0.0
    for lo in range(0, len(w), 256):
        x0 = teacher.normalize(w[lo:lo + 256]).to(device)
        target = tensors["val_target"][lo:lo + 256].to(device)
        x_in, t = student_input(x0, torch.randn(x0.shape, generator=g).to(device), kmask, mode, scheduler)
        pred = model(x_in, t).sample.float()
        total += float(masked_mse(pred, target, lmask)) * len(x0)
        a_s = teacher.denormalize(pred)[:, a_idx].clamp(-1, 1)
        a_t = teacher.denormalize(target)[:, a_idx].clamp(-1, 1)
        mae += float((a_s - a_t).abs().mean()) * len(x0)
    return total / len(w), mae / len(w)


def _meta(cfg, teacher, tensors, step, train_loss, val_loss, val_mae, label_seconds) -> dict:
    tc = teacher.config
    keep = ("mode", "channels", "known", "grid", "preset", "norm", "target", "noisy_target_max_ratio", "step_p95", "history")
    return {
        **{k: tc[k] for k in keep if k in tc},
        "seed": cfg.seed, "step": step, "complete": step == cfg.steps, "train_loss": train_loss, "val_loss": val_loss,
        "sampling": dict(STUDENT_SAMPLING),
        "teacher": {"path": str(teacher.path), "weights_sha256": tc.get("weights_sha256"), "step": tc.get("step"),
                    "sampler": cfg.teacher_sampler, "steps": cfg.teacher_steps, "samples": cfg.teacher_samples},
        # the teacher's training plants and the labelled file's: evaluation refuses these plants (issue 11)
        "data": _student_plants(tc, cfg.data),
        "distill": {"method": METHOD, "pool": int(len(tensors["train_windows"])),
                    "val_windows": int(len(tensors["val_windows"])), "val_action_mae": val_mae,
                    "label_seconds": label_seconds, "data": cfg.data},
        "config": asdict(cfg),
        "versions": package_versions(), **source_state(),
    }


def _student_plants(teacher_config: dict, data_path: str) -> dict:
    """run.json ``data`` of a student: what its teacher trained on, plus the plants of the file it was distilled on.

    The student learnt from the teacher (whose weights it starts from) and from windows of ``data_path``, so the
    held-out guard (``eval.study.check_heldout``, ``eval.evaluate.training_overlap``) must refuse both: the
    teacher's ``data`` fields are kept as they are (``path``, ``grid``, ``generation_seed``, ``topology``,
    ``family``) and ``plant_hashes`` is the union of the teacher's and the distillation file's.
    """
    from datagen.fingerprint import dataset_fingerprint

    td = {k: v for k, v in (teacher_config.get("data") or {}).items() if k != "val_runs"}
    fp = dataset_fingerprint(data_path)
    hashes = list(dict.fromkeys([*(td.get("plant_hashes") or []), *fp["plant_hashes"]]))
    return {**td, "plant_hashes": hashes,
            "distill_data": {"path": str(data_path), "generation_seed": fp["seed"], "topology": fp["topology"],
                             "family": fp["family"], "N": fp["N"], "plants": len(fp["plant_hashes"])}}


def _check_out(cfg: DistillConfig, out: Path) -> None:
    if not cfg.resume and ((out / "run.json").exists() or (out / "checkpoint").exists()):
        raise InputError(f"{out} already holds a run; add --resume to continue it, or pick another --out")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} is a file; a run is a folder")
    if out.is_dir():
        if not os.access(out, os.W_OK):
            raise InputError(f"output folder {str(out)!r} is not writable")
    else:
        from datagen.outputs import check_output_parent

        check_output_parent(out)  # missing parents are created (make_parents) once the teacher and data load


def distill(cfg: DistillConfig) -> DistillResult:
    """Distil (or with ``cfg.resume`` continue distilling) ``cfg.model`` into a student in ``cfg.out``."""
    from accelerate import Accelerator
    from diffusers import DDPMScheduler
    from diffusers.training_utils import EMAModel
    from tqdm.auto import tqdm

    from .presets import make_unet

    check_distill_config(cfg)
    out = Path(cfg.out)
    if cfg.resume:
        stored = resume_distill_config(out)
        for f in fields(DistillConfig):
            if f.name not in RESUMABLE_CHANGES | {"out"} and getattr(stored, f.name) != getattr(cfg, f.name):
                raise InputError(f"{out} was distilled with {f.name}={getattr(stored, f.name)!r}, not {getattr(cfg, f.name)!r}")
    _check_out(cfg, out)
    if Path(cfg.model).resolve() == out.resolve():
        raise InputError("--out must differ from --model (the teacher)")
    teacher = load_run(cfg.model)
    if teacher.config.get("sampling", {}).get("steps") == 1 and "teacher" in teacher.config:
        raise InputError(f"{cfg.model} is itself a distilled student; distil its teacher {teacher.config['teacher']['path']}")
    if teacher.mode not in ("fixed-target", "noisy-target"):
        raise InputError(f"{cfg.model} is a {teacher.mode!r} model; distill needs a fixed-target or noisy-target "
                         f"teacher (its known channels are conditioned as trained)")
    if "a" not in teacher.channels:
        raise InputError(f"{cfg.model} has no 'a' channel; not a controller model")
    if cfg.teacher_steps > int(teacher.scheduler.config.num_train_timesteps):
        raise InputError(f"teacher-steps ({cfg.teacher_steps}) exceeds the teacher's "
                         f"{teacher.scheduler.config.num_train_timesteps} training timesteps")
    tc = teacher.config
    data = load_data(cfg.data, history=int(tc.get("history", 0)), target=tc.get("target", "auto"),
                     val_fraction=cfg.val_fraction, seed=cfg.seed)
    if tuple(data.channels) != teacher.channels:
        raise InputError(f"{cfg.data} gives channels {','.join(data.channels)}; the teacher has {','.join(teacher.channels)}")
    if data.grid != int(tc["grid"]):
        raise InputError(f"{cfg.data} has grid {data.grid}x{data.grid}; the teacher was trained on {tc['grid']}x{tc['grid']}")
    if min(cfg.pool, len(data.train)) < cfg.batch_size:
        raise InputError(f"only {min(cfg.pool, len(data.train))} windows to label, fewer than one batch of "
                         f"{cfg.batch_size}; lower --batch-size or raise --pool")

    has_accelerator = torch.cuda.is_available()
    accelerator = Accelerator(cpu=cfg.device == "cpu" or not has_accelerator)
    if accelerator.num_processes != 1:
        raise InputError("distill runs in one process (the teacher labels are computed once); launch it without accelerate")
    device = accelerator.device
    teacher.to(device)
    kmask = teacher.known_mask
    lmask = loss_mask(kmask, teacher.mode)
    a_idx = teacher.channels.index("a")

    from datagen.outputs import make_parents

    make_parents(out / "run.json")  # the run folder and its missing parents (issue 20)
    tensors, label_seconds = _targets(out, teacher, data, kmask, cfg, cfg.resume)
    if cfg.resume:
        label_seconds = float(read_run_json(out).get("distill", {}).get("label_seconds", 0.0))

    torch.manual_seed(cfg.seed)
    C, grid = len(teacher.channels), int(tc["grid"])
    preset = tc.get("preset", "tiny")
    student = make_unet(preset, C, grid)
    if cfg.init == "teacher":
        student.load_state_dict(teacher.unet.state_dict())
    ema_unet = make_unet(preset, C, grid).to(device).eval()
    ema = EMAModel(student.parameters(), decay=cfg.ema_decay, foreach=True)
    optimizer = torch.optim.AdamW(student.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    lr_sched = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda k: 1.0)
    scheduler = DDPMScheduler.from_config(dict(teacher.scheduler.config), prediction_type="sample")
    student, optimizer = accelerator.prepare(student, optimizer)
    ema.to(device)
    gen = torch.Generator(device).manual_seed(rank_seed(cfg.seed, 0xD3))

    ckpt, metrics_path = out / "checkpoint", out / "metrics.jsonl"
    start, seconds0, cpu0 = 0, 0.0, 0.0
    if cfg.resume:
        start, seconds0, cpu0 = load_checkpoint(accelerator, ckpt, student, ema, optimizer, lr_sched, gen)
        if start >= cfg.steps:
            raise InputError(f"{out} is already at step {start}; resume with --steps larger than {start}")
    trim_metrics(metrics_path, start)
    pool_x0 = teacher.normalize(tensors["train_windows"]).to(device)
    pool_target = tensors["train_target"].to(device)
    kmask_d, lmask_d = kmask.to(device), lmask.to(device)
    batches = iter(StepBatchSampler(len(pool_x0), cfg.batch_size, cfg.seed, start))

    bar = tqdm(total=cfg.steps, initial=start, desc="distill", dynamic_ncols=True, disable=not cfg.progress)
    metrics = open(metrics_path, "a")
    t_start, c_start = time.perf_counter(), time.process_time()
    loss_sum, loss_n = torch.zeros((), device=device), 0
    train_loss = val_loss = val_mae = None
    last_good = start if cfg.resume else None
    try:
        for step in range(start, cfg.steps):
            idx = torch.as_tensor(next(batches), device=device)
            x0, target = pool_x0[idx], pool_target[idx]
            x_T = torch.randn(x0.shape, generator=gen, device=device)
            x_in, t = student_input(x0, x_T, kmask_d, teacher.mode, scheduler)
            loss = masked_mse(student(x_in, t).sample, target, lmask_d)
            accelerator.backward(loss)
            if cfg.grad_clip > 0:
                accelerator.clip_grad_norm_(student.parameters(), cfg.grad_clip)
            optimizer.step()
            lr_sched.step()
            optimizer.zero_grad(set_to_none=True)
            ema.step(student.parameters())
            loss_sum += loss.detach()
            loss_n += 1
            done = step + 1
            is_last = done == cfg.steps
            do_val = is_last or (cfg.val_every > 0 and done % cfg.val_every == 0)
            do_ckpt = is_last or done % cfg.checkpoint_every == 0
            if not (is_last or do_val or do_ckpt or done % cfg.log_every == 0):
                continue
            mean_loss = float(loss_sum) / loss_n
            loss_sum, loss_n = torch.zeros((), device=device), 0
            if not math.isfinite(mean_loss):
                from .train import NonFiniteLoss

                kept = (f"the last good checkpoint (step {last_good}) is kept in {ckpt}" if last_good is not None
                        else "no checkpoint had been written yet")
                raise NonFiniteLoss(f"distillation loss became {mean_loss} by step {done}; stopped, {kept}; lower --lr")
            train_loss = mean_loss
            if do_val:
                ema.copy_to(ema_unet.parameters())
                val_loss, val_mae = _validate(ema_unet, teacher, tensors, kmask_d, lmask_d, teacher.mode, scheduler,
                                              cfg.seed, a_idx)
            seconds = seconds0 + time.perf_counter() - t_start
            cpu_seconds = cpu0 + time.process_time() - c_start
            row = {"step": done, "train_loss": train_loss, "val_loss": val_loss if do_val else None,
                   "val_action_mae": val_mae if do_val else None, "seconds": round(seconds, 3),
                   "cpu_seconds": round(cpu_seconds, 3)}
            metrics.write(json.dumps(row) + "\n")
            metrics.flush()
            bar.set_postfix(loss=f"{train_loss:.4f}", **({"val_mae": f"{val_mae:.4f}"} if val_mae is not None else {}))
            if do_ckpt:
                save_checkpoint(accelerator, ckpt, student, ema, optimizer, lr_sched, gen, done, seconds, cpu_seconds)
                ema.copy_to(ema_unet.parameters())
                save_run(out, ema_unet, scheduler, _meta(cfg, teacher, tensors, done, train_loss, val_loss, val_mae,
                                                         label_seconds))
                last_good = done
            bar.update(done - bar.n)
    finally:
        bar.close()
        metrics.close()
    loop = time.perf_counter() - t_start
    return DistillResult(out, cfg.steps, start, train_loss, val_loss, val_mae, label_seconds,
                         (cfg.steps - start) / loop if loop > 0 else float("nan"))
