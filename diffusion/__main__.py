"""Command line of stage 2: ``python -m diffusion {train,sample,distill} ...`` (DESIGN §4).

    python -m diffusion train --data data/x.h5 --mode fixed-target --preset tiny --steps 2000 --out runs/x
    python -m diffusion train --out runs/x --steps 4000 --resume

Sub-commands register themselves: ``add_train_parser`` here, and ``diffusion.sample_cli.add_parser`` when
that module exists. Each sets ``func`` (args -> exit code). Exit codes: 0 ok, 2 bad input (one line), 1 other.
"""

from __future__ import annotations

import argparse
import importlib
import os
import importlib.util

from datagen.cli_errors import run_cli
from datagen.outputs import claim_output
from datagen.schema import parse_channels
from datagen.errors import InputError

from .data import TARGETS
from .presets import PRESETS
from .run import PREDICTIONS
from .conditioning import MODES
from .train_config import LR_SCHEDULES

__all__ = ["main", "build_parser", "add_train_parser", "OneLineParser"]


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are ``InputError``: one line on stderr and exit code 2."""

    def error(self, message: str):
        raise InputError(f"{self.prog}: {message} (see --help)")

_TRAIN_FIELDS = ("data", "mode", "preset", "steps", "known", "batch_size", "lr", "checkpoint_every", "val_every",
                 "val_fraction", "target", "history", "opening", "first_weight", "seed", "device", "num_workers", "lr_warmup_steps", "lr_schedule",
                 "num_train_timesteps", "beta_schedule", "prediction", "ema_decay", "grad_clip", "noisy_target_max_ratio",
                 "noisy_target_clean_share",
                 "mixed_precision", "in_memory", "log_every", "threads")


def add_train_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``train``: options default to None so that ``--resume`` can tell what was given."""
    p = subparsers.add_parser("train", help="train a UNet DDPM on a dataset's windows",
                              description="Train a UNet DDPM on a dataset's windows (DESIGN §5); writes a run directory.")
    p.add_argument("--data", help="dataset file (HDF5 schema 1 or 2)")
    p.add_argument("--out", required=True, help="run directory to write (e.g. runs/x)")
    p.add_argument("--mode", choices=MODES, help="training mode (default fixed-target)")
    p.add_argument("--preset", choices=tuple(PRESETS),
                   help="network preset (default tiny; cell: a per-cell MLP denoiser, not a UNet; cell-nbr: the same fed its 4 neighbours' means, for diffusion-coupled grids; cell-global: fed the grid's moments, for mimo grids)")
    p.add_argument("--steps", type=int, help="optimiser steps in total (default 1000)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="write into an --out that exists and is not empty (a run there is deleted first)")
    p.add_argument("--known", help="known channels, comma-separated (default: all but a)")
    p.add_argument("--batch-size", type=int, help="windows per step and process (default 64)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 1e-4)")
    p.add_argument("--lr-warmup-steps", type=int, help="linear warm-up steps (default 0)")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES,
                   help="after the warm-up: constant lr, or half a cosine down to 0 at --steps (default constant)")
    p.add_argument("--checkpoint-every", type=int, help="checkpoint every K steps (default 500)")
    p.add_argument("--val-every", type=int, help="validation loss every K steps (default 100; 0: at the end)")
    p.add_argument("--log-every", type=int, help="metrics line every K steps (default 10)")
    p.add_argument("--val-fraction", type=float, help="share of runs held out (default 0.1)")
    p.add_argument("--target", choices=TARGETS, help="what channel s_next holds (default auto)")
    p.add_argument("--history", type=int, help="extra history steps as channels (default 0)")
    p.add_argument("--opening", action="store_true", default=None,
                   help="with --history: also train on each run's first H windows, the steps before its start "
                        "filled as the controller fills them (s_0, a zero action)")
    p.add_argument("--first-weight", type=int,
                   help="each training run's first window (the controller's first call when H = 0 or with --opening) "
                        "this many times per epoch (default 1)")
    p.add_argument("--seed", type=int, help="seed (default 0)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="device (default auto)")
    p.add_argument("--mixed-precision", choices=("no", "fp16", "bf16"), help="accelerate mixed precision")
    p.add_argument("--num-workers", type=int, help="DataLoader workers (default 0)")
    p.add_argument("--in-memory", choices=("auto", "yes", "no"), help="hold the dataset in memory (default auto)")
    p.add_argument("--num-train-timesteps", type=int, help="DDPM steps (default 1000)")
    p.add_argument("--beta-schedule", help="DDPM beta schedule (default linear)")
    p.add_argument("--prediction", choices=PREDICTIONS,
                   help="what the UNet predicts: epsilon (the noise), sample (x0) or v_prediction (default epsilon)")
    p.add_argument("--ema-decay", type=float, help="EMA maximum decay (default 0.9999)")
    p.add_argument("--grad-clip", type=float, help="gradient norm clip (default 1.0; 0 off)")
    p.add_argument("--noisy-target-max-ratio", type=float, help="noisy-target r ~ U(0, this) (default 0.5)")
    p.add_argument("--noisy-target-clean-share", type=float,
                   help="noisy-target: share of samples trained with clean known channels (default 0.5)")
    p.add_argument("--tensorboard", action="store_true", help="also log to <out>/tensorboard")
    p.add_argument("--threads", type=int, help="torch threads on CPU (default: the toolkit's choice, printed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_train_command)
    return p


def _train_command(args) -> int:
    from .train import TrainConfig, resume_config, train

    given = {name: getattr(args, name) for name in _TRAIN_FIELDS if getattr(args, name) is not None}
    if "known" in given:
        given["known"] = parse_known(given["known"])
    if args.tensorboard:
        given["tensorboard"] = True
    if args.no_progress:
        given["progress"] = False
    if args.overwrite:
        given["overwrite"] = True
    if not args.resume and "data" not in given:
        raise InputError("--data is required (unless --resume)")
    # one writer per run folder (the main process holds the lock; accelerate's other ranks share it)
    with claim_output(args.out, lock=os.environ.get("RANK", "0") == "0"):
        cfg = resume_config(args.out, given) if args.resume else TrainConfig(out=args.out, **given)
        r = train(cfg)
    if not r.main_process:
        return 0
    fmt = lambda v: "n/a" if v is None else f"{v:.4g}"  # noqa: E731
    print(f"{r.run_dir}: {cfg.mode} {cfg.preset}, steps {r.start_step}->{r.step}, train loss {fmt(r.train_loss)}, "
          f"val loss {fmt(r.val_loss)}, {r.steps_per_s:.2f} steps/s, data wait {100 * r.data_wait_share:.1f}%"
          + (f", {r.threads} torch thread{'s' if r.threads != 1 else ''}" if r.threads else ""))
    return 0


def parse_known(spec: str) -> tuple[str, ...]:
    """``--known``: window channels via ``parse_channels``; history names (s_prevK, a_prevK) pass through."""
    names = [c.strip() for c in spec.split(",") if c.strip() and c.strip() != "none"]
    history = [c for c in names if c[:6] in ("s_prev", "a_prev") and c[6:].isdigit()]
    return parse_channels([c for c in names if c not in history]) + tuple(history)


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="python -m diffusion", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="{train,sample,distill}", parser_class=OneLineParser)
    add_train_parser(sub)
    for name in ("diffusion.sample_cli", "diffusion.distill_cli"):
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name).add_parser(sub)
    return parser


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    """Entry point (console script ``setpoint-diffusion``)."""
    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
