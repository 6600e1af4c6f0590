"""``python -m diffusion sample``: generate windows with a trained model, conditioned on known channels.

    python -m diffusion sample --model runs/x --data data/y.h5 --known s_prev,a_prev,s,s_next \\
        --sampler ddim --steps 10 --out s.h5                       # one generated window per window of y.h5
    python -m diffusion sample --model runs/x --known none --count 256 --out u.h5   # unconditional

The output HDF5 holds ``generated`` (M, C, N, N) float32 in raw units beside ``windows`` (the true ones,
when ``--data`` is given) and ``index`` ((M, 2) int32 run and step t of each window), channels as the
model's ``channels``; root attributes record the settings (model, sampler, steps, known, seed,
conditioning, ...) and provenance (config, versions, git commit). Generated action channels are clipped to
[-1, 1] (actions are bounded, DESIGN §2). Written to a temporary name, then renamed.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from datagen.outputs import (FailSafeFile, atomic_path, check_finite, check_output_parent, claim_output, make_parents,
                             write_failure)
from datagen.errors import InputError
from datagen.metrics import action_corr, action_precision
from datagen.provenance import provenance

from .conditioning import CONDITIONINGS
from .sample import SAMPLERS

__all__ = ["SampleFileConfig", "sample_file", "add_parser", "main"]


@dataclass(frozen=True)
class SampleFileConfig:
    """Settings of one ``diffusion sample`` run."""

    model: str
    """Run directory (``python -m diffusion train --out``)."""
    out: str
    """Output HDF5 path."""
    data: str | None = None
    """Schema-1 dataset whose windows are conditioned on; optional with ``known="none"``."""
    known: str = "auto"
    """Comma-separated known channel names, ``none``, or ``auto`` (every model channel but ``a``)."""
    sampler: str = "ddim"
    """``ddim`` or ``ddpm``."""
    steps: int | None = None
    """Denoising steps; None: 10 for DDIM, the full schedule for DDPM."""
    count: int | None = None
    """Unconditional: how many windows to generate (required with ``known="none"`` and no data)."""
    seed: int = 0
    """Seeds the torch Generator all noise comes from (same seed and batch size, same bytes)."""
    conditioning: str = "auto"
    """``auto``, ``trained``, ``replacement`` (``none`` is implied by ``known="none"``)."""
    limit: int | None = None
    """Use only the first K windows of the data."""
    target: str = "s_next"
    """What the true windows' ``s_next`` channel holds: ``s_next`` (achieved) or ``setpoint``."""
    batch_size: int = 256
    """Windows sampled at once."""
    eta: float = 0.0
    """DDIM eta."""
    jump_length: int = 1
    """RePaint jump length."""
    resample: int = 1
    """RePaint resample count (1 = off)."""
    device: str = "cpu"
    """Torch device (``cpu``, ``cuda``, ``cuda:1``, ...)."""
    overwrite: bool = False
    """Replace an existing output file (never the ``data`` file itself)."""


def _check_device(spec: str) -> None:
    import torch

    try:
        dev = torch.device(spec)
    except (RuntimeError, TypeError, ValueError):
        raise InputError(f"unknown device {spec!r}; use cpu, cuda or cuda:N") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"--device {spec}, but torch sees no CUDA device")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise InputError(f"--device {spec}, but torch sees {torch.cuda.device_count()} CUDA device(s)")
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"device {spec!r} is not supported; use cpu, cuda or cuda:N")


def check_sample_output(cfg: "SampleFileConfig") -> Path:
    """InputError unless ``cfg.out`` may be written: not a folder, not the ``--data`` file, not an existing
    file without ``overwrite``, in a folder that exists or can be created. No side effect."""
    out = Path(cfg.out)
    if out.is_dir():
        raise InputError(f"output {cfg.out!r} is a folder; give a file name")
    if cfg.data is not None and out.exists() and Path(cfg.data).exists() and out.samefile(cfg.data):
        raise InputError(f"--out {cfg.out!r} is the --data file; pick another output")
    if out.exists() and not cfg.overwrite:
        raise InputError(f"output {cfg.out!r} exists; pass --overwrite to replace it")
    check_output_parent(out)
    return out


def _known(spec: str, channels: tuple[str, ...]) -> tuple[str, ...]:
    if spec == "auto":
        return tuple(c for c in channels if c != "a")
    names = [c.strip() for c in spec.split(",") if c.strip() and c.strip() != "none"]
    bad = [c for c in names if c not in channels]
    if bad:
        raise InputError(f"unknown channel {bad[0]!r}; the model's channels are {','.join(channels)}")
    return tuple(c for c in channels if c in names)


def sample_file(cfg: SampleFileConfig, progress: bool = False) -> dict:
    """Generate windows as ``cfg`` says and write them to ``cfg.out``; returns a summary dict."""
    import h5py

    from .data import load_data
    from .run import load_run
    from .conditioning import resolve_conditioning
    from .sample import SamplerConfig, generate_windows, make_scheduler

    if cfg.batch_size < 1:
        raise InputError(f"batch size must be >= 1, got {cfg.batch_size}")
    for name in ("count", "limit"):
        if getattr(cfg, name) is not None and getattr(cfg, name) < 1:
            raise InputError(f"--{name} must be >= 1, got {getattr(cfg, name)}")
    if not (isinstance(cfg.eta, (int, float)) and np.isfinite(cfg.eta) and 0 <= cfg.eta <= 1):
        raise InputError(f"--eta must be a finite number in [0, 1], got {cfg.eta!r}")
    if not 0 <= cfg.seed < 2**63:
        raise InputError(f"--seed must be in [0, 2**63 - 1], got {cfg.seed}")
    _check_device(cfg.device)
    out = check_sample_output(cfg)  # before minutes of sampling
    run = load_run(cfg.model, device=cfg.device)
    channels, grid = tuple(run.config["channels"]), int(run.config["grid"])
    known = _known(cfg.known, channels)
    conditioning = resolve_conditioning(cfg.conditioning, run.mode, known, run.known)
    scfg = SamplerConfig(sampler=cfg.sampler, steps=cfg.steps, eta=cfg.eta, jump_length=cfg.jump_length,
                         resample=cfg.resample)
    steps = len(make_scheduler(dict(run.scheduler.config), scfg).timesteps)

    true = index = None
    if cfg.data is not None:
        data = load_data(cfg.data, history=int(run.config.get("history", 0)), target=cfg.target, val_fraction=0.0)
        if data.grid != grid:
            raise InputError(f"{cfg.data} has grid {data.grid}; the model was trained on {grid}x{grid}")
        ds = data.train
        M = len(ds)
        for lim in (cfg.limit, cfg.count):
            M = min(M, lim) if lim is not None else M
        r, t = ds.index(np.arange(M))
        true, index = ds.gather(r, t).astype(np.float32), np.stack([r, t], 1).astype(np.int32)
    elif known:
        raise InputError(f"known channels {','.join(known)} need --data; use --known none for unconditional samples")
    else:
        if cfg.count is None:
            raise InputError("unconditional sampling (--known none) without --data needs --count M")
        M = cfg.count

    C = len(channels)
    need = (2 if true is not None else 1) * M * C * grid * grid * 4 + (1 << 20)  # uncompressed: an upper bound
    make_parents(out)
    tmp = atomic_path(out)
    free = shutil.disk_usage(tmp.parent).free
    if free < need:  # before sampling (exit 1, like a disk that fills while writing)
        raise OSError(errno.ENOSPC, f"output folder has {free / 2**20:.1f} MiB free; the samples need up to "
                      f"{need / 2**20:.1f} MiB; no file was written", str(out))
    t0 = time.perf_counter()
    generated = generate_windows(run, true, known, config=scfg, conditioning=conditioning, seed=cfg.seed,
                                 count=M, batch_size=cfg.batch_size, progress=progress)
    seconds = time.perf_counter() - t0

    settings = {
        "model": str(cfg.model),
        "data": "" if cfg.data is None else str(cfg.data),
        "sampler": cfg.sampler,
        "steps": steps,
        "known": ",".join(known) or "none",
        "seed": int(cfg.seed),
        "conditioning": conditioning,
        "conditioning_requested": cfg.conditioning,
        "mode": run.mode,
        "channels": json.dumps(list(channels)),
        "target": cfg.target if cfg.data is not None else "",
        "eta": float(cfg.eta),
        "jump_length": int(cfg.jump_length),
        "resample": int(cfg.resample),
        "batch_size": int(cfg.batch_size),
        "actions_clipped": 1,
        "N": grid,
    }
    check_finite("generated", generated, str(out))
    try:
        raw = FailSafeFile(tmp)  # HDF5 never sees a failed write (datagen.outputs.FailSafeFile)
        with h5py.File(raw, "w") as f:
            f.create_dataset("generated", data=generated, compression="gzip", shuffle=True)
            if true is not None:
                f.create_dataset("windows", data=true, compression="gzip", shuffle=True)
                f.create_dataset("index", data=index)
            f.attrs.update(provenance(cfg.seed, asdict(cfg)))
            f.attrs.update(settings)
        raw.close()
        if raw.failed is not None:
            raise write_failure(raw.failed, out, need, "no file was written")
        try:
            os.replace(tmp, out)
        except OSError as exc:
            raise write_failure(exc, out) from None
    finally:
        if tmp.exists():
            tmp.unlink()
    summary = {**settings, "windows": M, "seconds": seconds, "out": str(out)}
    if true is not None and "a" in channels and "a" not in known:
        ia = channels.index("a")
        a_hat, a = generated[:, ia].ravel(), true[:, ia].ravel()
        summary["corr_a"] = action_corr(a_hat, a)
        summary["precision5_a"] = action_precision(a_hat, a)
    return summary


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``sample`` sub-command to ``subparsers`` (of ``python -m diffusion``)."""
    p = subparsers.add_parser("sample", help="generate windows with a trained model", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)
    p.set_defaults(func=_run)
    return p


def _arguments(p: argparse.ArgumentParser) -> None:
    d = SampleFileConfig(model="", out="")
    p.add_argument("--model", required=True, help="run directory written by `diffusion train`")
    p.add_argument("--data", default=None, help="dataset (schema 1 or 2) whose windows to condition on")
    p.add_argument("--known", default=d.known,
                   help="comma-separated known channels, 'none' (unconditional) or 'auto' (all but a; default)")
    p.add_argument("--sampler", choices=SAMPLERS, default=d.sampler)
    p.add_argument("--steps", type=int, default=None, help="denoising steps (default: 10 for ddim, full for ddpm)")
    p.add_argument("--out", required=True, help="output HDF5 file")
    p.add_argument("--count", type=int, default=None, help="windows to generate (unconditional) or at most")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--conditioning", choices=[c for c in CONDITIONINGS if c != "none"], default=d.conditioning)
    p.add_argument("--limit", type=int, default=None, help="use only the first K windows of --data")
    p.add_argument("--target", choices=("s_next", "setpoint"), default=d.target,
                   help="what the true windows' s_next channel holds (default: the achieved s_{t+1})")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--eta", type=float, default=d.eta, help="DDIM eta (0: deterministic)")
    p.add_argument("--jump-length", type=int, default=d.jump_length, help="RePaint jump length")
    p.add_argument("--resample", type=int, default=d.resample, help="RePaint resample count (1: off)")
    p.add_argument("--device", default=d.device, help="torch device: cpu, cuda or cuda:N")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (never --data)")


def _run(args: argparse.Namespace) -> int:
    cfg = SampleFileConfig(
        model=args.model, out=args.out, data=args.data, known=args.known, sampler=args.sampler, steps=args.steps,
        count=args.count, seed=args.seed, conditioning=args.conditioning, limit=args.limit, target=args.target,
        batch_size=args.batch_size, eta=args.eta, jump_length=args.jump_length, resample=args.resample,
        device=args.device, overwrite=args.overwrite,
    )
    check_sample_output(cfg)  # before a folder or lock is created
    with claim_output(cfg.out):  # one writer per output file
        s = sample_file(cfg, progress=True)
    line = (f"wrote {s['out']}: {s['windows']} windows, {s['sampler']} {s['steps']} steps, known {s['known']}, "
            f"conditioning {s['conditioning']}, {s['seconds']:.1f} s")
    if "corr_a" in s:
        line += f"; a: corr {s['corr_a']:.3f}, precision@5% {s['precision5_a']:.3f}"
    print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Stand-alone entry (``python -m diffusion.sample_cli``); exit 2 with one line on bad input."""
    from datagen.cli_errors import run_cli

    def _main(argv):
        parser = argparse.ArgumentParser(prog="python -m diffusion.sample_cli", description=__doc__,
                                         formatter_class=argparse.RawDescriptionHelpFormatter)
        _arguments(parser)
        return _run(parser.parse_args(argv))

    return run_cli(_main, argv)


if __name__ == "__main__":
    raise SystemExit(main())
