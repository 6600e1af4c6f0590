"""The ``distill`` sub-command of ``python -m diffusion``: arguments to a ``DistillConfig``, one call of
``diffusion.distill.distill``, a one-line summary.

    python -m diffusion distill --model runs/x --data data/x.h5 --steps 2000 --out runs/x-student
"""

from __future__ import annotations

import argparse

from datagen.errors import InputError

from .distill import distill
from .distill_config import DistillConfig, resume_distill_config

__all__ = ["add_parser"]

_FIELDS = ("model", "data", "steps", "teacher_sampler", "teacher_steps", "teacher_samples", "pool", "val_windows", "requests",
           "batch_size", "lr", "ema_decay", "init", "checkpoint_every", "val_every", "log_every", "val_fraction",
           "seed", "device")


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``distill`` on the ``python -m diffusion`` parser."""
    p = subparsers.add_parser("distill", help="distil a trained run into a one-pass student",
                              description="Distil a trained fixed-target/noisy-target run into a student that "
                                          "returns the teacher's k-sample median action in one UNet pass (issue 13).")
    p.add_argument("--model", help="teacher run directory")
    p.add_argument("--data", help="dataset whose windows the teacher labels (HDF5 schema 1)")
    p.add_argument("--out", required=True, help="student run directory to write")
    p.add_argument("--steps", type=int, help="student optimiser steps in total (default 1000)")
    p.add_argument("--resume", action="store_true", help="continue the student in --out from its checkpoint")
    p.add_argument("--teacher-sampler", choices=("ddim", "ddpm"), help="teacher sampler for the targets (default ddim)")
    p.add_argument("--teacher-steps", type=int, help="teacher denoising steps (default 10)")
    p.add_argument("--teacher-samples", type=int, help="k: median of k teacher samples (default 5)")
    p.add_argument("--pool", type=int, help="training windows the teacher labels (default 4096)")
    p.add_argument("--val-windows", type=int, help="validation windows the teacher labels (default 256)")
    p.add_argument("--requests", type=float,
                   help="share of labelled windows whose s_next is a per-cell request s + U(-1, 1) step_p95 "
                        "(default 0: the data's own next states)")
    p.add_argument("--batch-size", type=int, help="windows per step (default 64)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 1e-4)")
    p.add_argument("--ema-decay", type=float, help="EMA maximum decay (default 0.999)")
    p.add_argument("--init", choices=("teacher", "random"), help="student initial weights (default teacher)")
    p.add_argument("--checkpoint-every", type=int, help="checkpoint every K steps (default 500)")
    p.add_argument("--val-every", type=int, help="validation every K steps (default 100; 0: at the end)")
    p.add_argument("--log-every", type=int, help="metrics line every K steps (default 10)")
    p.add_argument("--val-fraction", type=float, help="share of runs held out (default 0.1)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="device (default auto)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_command)
    return p


def _command(args) -> int:
    given = {name: getattr(args, name) for name in _FIELDS if getattr(args, name) is not None}
    if args.no_progress:
        given["progress"] = False
    if args.resume:
        cfg = resume_distill_config(args.out, given)
    else:
        for name in ("model", "data"):
            if name not in given:
                raise InputError(f"--{name} is required (unless --resume)")
        cfg = DistillConfig(out=args.out, **given)
    r = distill(cfg)
    fmt = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
    print(f"{r.run_dir}: student of {cfg.model} ({cfg.teacher_sampler}-{cfg.teacher_steps}, median of "
          f"{cfg.teacher_samples}), steps {r.start_step}->{r.step}, train loss {fmt(r.train_loss)}, val loss "
          f"{fmt(r.val_loss)}, val |a - a_teacher| {fmt(r.val_action_mae)}, labels {r.label_seconds:.1f} s, "
          f"{r.steps_per_s:.2f} steps/s")
    return 0
