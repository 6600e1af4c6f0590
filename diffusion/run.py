"""The trained-run directory: writing, verifying and loading it (DESIGN §4). How known channels enter the
network is ``diffusion.conditioning``.

    from diffusion.run import load_run
    run = load_run("runs/x")                 # .unet (EMA weights, eval mode), .scheduler, .config, ...
    x0 = run.normalize(windows)              # (B, C, N, N) raw -> normalised, channels as run.channels

Layout (no pickle anywhere; safetensors for weights)::

    <run>/unet/config.json + diffusion_pytorch_model.safetensors   UNet2DModel.save_pretrained, EMA weights
    <run>/scheduler/scheduler_config.json                          DDPMScheduler.save_pretrained
    <run>/run.json       run_schema 1: mode, channels, known, grid, preset, norm, target, step_p95, ...
    <run>/metrics.jsonl  <run>/checkpoint/   (written by diffusion.train)

``run.json["weights_sha256"]`` is the SHA-256 of the weights file, ``run.json["files_sha256"]`` those of
``unet/config.json`` and ``scheduler/scheduler_config.json``, and ``run.json["run_sha256"]`` the SHA-256 of
run.json's own content (canonical JSON without that key: normalisation, channels, mode, ...). ``load_run``
refuses any file that does not match (safetensors would load flipped bytes silently; an edited
``beta_end``, norm or ``act_fn`` would give NaN or wrong actions), then checks every value's range. Runs
written before these two keys existed are checked by their weights hash and the ranges only.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from datagen.errors import InputError
from datagen.outputs import write_json

from .conditioning import MODES, known_mask

if TYPE_CHECKING:  # diffusers is imported where it is used, so the CLI starts fast
    from diffusers import DDPMScheduler, UNet2DModel

__all__ = [
    "RUN_SCHEMA",
    "WEIGHTS",
    "TrainedRun",
    "save_run",
    "load_run",
    "sign_run_json",
    "BETA_SCHEDULES",
    "PREDICTIONS",
    "replace_dir",
    "recover_dir",
    "trim_metrics",
    "clear_run",
    "training_plants",
    "cached_run_options",
]

BETA_SCHEDULES = ("linear", "scaled_linear", "squaredcos_cap_v2", "sigmoid")
PREDICTIONS = ("epsilon", "sample", "v_prediction")
"""What a UNet may be trained to predict (diffusers' ``prediction_type``): the noise, x0, or v = sqrt(abar) eps - sqrt(1 - abar) x0."""
"""``DDPMScheduler`` beta schedules a run may use."""

CONFIG_FILES = ("unet/config.json", "scheduler/scheduler_config.json")
"""Files of a run, besides the weights, whose SHA-256 run.json records."""

RUN_SCHEMA = 1
WEIGHTS = "diffusion_pytorch_model.safetensors"


def cached_run_options(out: str | os.PathLike) -> dict | None:
    """How a study's cache should (re)train the run folder ``out``: ``None`` when it holds a complete run.

    A killed training leaves ``run.json`` with ``"complete": false`` (and its checkpoint), so a folder with a
    run.json is not yet a trained model. Returns ``{}`` for a missing or empty folder, ``{"resume": True}`` for
    an interrupted run with a checkpoint, and ``{"overwrite": True}`` for one without (it restarts).
    """
    out = Path(out)
    rj = out / "run.json"
    if rj.exists():
        try:
            if json.loads(rj.read_text()).get("complete", True):
                return None
        except (OSError, ValueError):
            pass
        return {"resume": True} if (out / "checkpoint").exists() else {"overwrite": True}
    if (out / "checkpoint").exists():
        return {"resume": True}
    return {"overwrite": True} if out.exists() and any(out.iterdir()) else {}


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


def trim_metrics(path: Path, step: int) -> None:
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


def clear_run(out: Path) -> None:
    """``--overwrite`` of a folder holding a run: delete the run's files, so nothing of it is mixed in."""
    for name in ("run.json", "metrics.jsonl"):
        (out / name).unlink(missing_ok=True)
    for name in ("checkpoint", "unet", "scheduler", "tensorboard"):
        shutil.rmtree(out / name, ignore_errors=True)


def training_plants(path) -> dict:
    """``dataset_fingerprint`` of the training file, under run.json's ``data`` (held-out guard, issue 11)."""
    from datagen.fingerprint import dataset_fingerprint

    fp = dataset_fingerprint(path)
    return {"generation_seed": fp["seed"], "topology": fp["topology"], "family": fp["family"],
            "plant_hashes": fp["plant_hashes"]}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def save_run(run_dir: str | os.PathLike, unet: UNet2DModel, scheduler: DDPMScheduler, meta: dict) -> Path:
    """Write ``unet`` (pass the EMA weights), ``scheduler`` and ``run.json`` (``meta`` + run_schema + hash)."""
    run_dir = Path(run_dir)
    bad = next((n for n, p in unet.named_parameters() if not torch.isfinite(p).all()), None)
    if bad is not None:  # never written under the final name (datagen.outputs.check_finite's rule)
        from datagen.outputs import NonFiniteOutput

        raise NonFiniteOutput(f"{run_dir}: UNet parameter {bad} holds NaN or Inf; the run files were not written")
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
    meta = {"run_schema": RUN_SCHEMA, **meta, "weights_sha256": _sha256(run_dir / "unet" / WEIGHTS),
            "files_sha256": {name: _sha256(run_dir / name) for name in CONFIG_FILES}}
    write_json(run_dir / "run.json", sign_run_json(meta))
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


def _content_sha256(config: dict) -> str:
    body = {k: v for k, v in config.items() if k != "run_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def sign_run_json(config: dict) -> dict:
    """``config`` with ``run_sha256``, the SHA-256 of its canonical JSON (that key left out)."""
    return {**config, "run_sha256": _content_sha256(config)}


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
    if "run_sha256" in config and config["run_sha256"] != _content_sha256(config):
        raise InputError(f"{path}: does not match its run_sha256 (edited after training); retrain, or restore "
                         f"the file")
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
    hashes = config.get("files_sha256", {})
    for name in CONFIG_FILES if "run_sha256" in config else ():
        if not (run_dir / name).is_file():
            raise InputError(f"{run_dir / name}: missing; the run is incomplete")
        if not isinstance(hashes, dict) or hashes.get(name) != _sha256(run_dir / name):
            raise InputError(f"{run_dir / name}: does not match its sha256 in run.json (edited after training)")
    from diffusers import DDPMScheduler

    from .presets import unet_class

    try:
        cls = unet_class(json.loads((run_dir / "unet" / "config.json").read_text()))
        unet = cls.from_pretrained(run_dir / "unet", use_safetensors=True)
        scheduler = DDPMScheduler.from_pretrained(run_dir / "scheduler")
    except (OSError, ValueError, RuntimeError) as exc:
        raise InputError(f"{run_dir}: cannot load the model ({' '.join(str(exc).split())[:200]})") from None
    _check_consistent(run_dir, config, unet)
    _check_scheduler(run_dir, scheduler)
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
    for key in ("channels", "known"):
        if not isinstance(config[key], list) or not all(isinstance(c, str) for c in config[key]):
            raise InputError(f"{where}: {key} must be a list of channel names")
    channels, C = list(config["channels"]), int(unet.config.in_channels)
    if len(channels) != C or int(unet.config.out_channels) != C:
        raise InputError(f"{where}: {len(channels)} channels {','.join(channels)}, but the UNet has {C}")
    bad = [k for k in config["known"] if k not in channels]
    if bad:
        raise InputError(f"{where}: known channel {bad[0]!r} is not one of the channels {','.join(channels)}")
    norm = config["norm"]
    if not isinstance(norm, dict) or not all(isinstance(norm.get(k), list) and len(norm[k]) == C
                                             and all(_finite(v) for v in norm[k]) for k in ("mean", "std")):
        raise InputError(f"{where}: norm mean/std must hold {C} finite numbers, one per channel")
    if not all(v > 0 for v in norm["std"]):
        raise InputError(f"{where}: norm std must be > 0")
    size = unet.config.sample_size
    size = size[0] if isinstance(size, (list, tuple)) else size
    if not isinstance(config["grid"], int) or isinstance(config["grid"], bool) or config["grid"] != int(size):
        raise InputError(f"{where}: grid {config['grid']!r}, but the UNet was built for {size}x{size}")
    for key, lo, hi in (("step_p95", 0.0, math.inf), ("noisy_target_max_ratio", 0.0, 1.0)):
        v = config.get(key)
        if v is not None and not (_finite(v) and lo <= v <= hi):
            raise InputError(f"{where}: {key} {v!r} must be a finite number in [{lo:g}, {hi:g}]")
    h = config.get("history", 0)
    if not isinstance(h, int) or isinstance(h, bool) or h < 0:
        raise InputError(f"{where}: history {h!r} must be an integer >= 0")


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_scheduler(run_dir: Path, scheduler) -> None:
    """InputError when the stored scheduler config would give NaN or a schedule the sampler cannot run."""
    where, c = run_dir / "scheduler" / "scheduler_config.json", scheduler.config
    if c.get("beta_schedule") not in BETA_SCHEDULES:
        raise InputError(f"{where}: unknown beta_schedule {c.get('beta_schedule')!r}; schedules are "
                         f"{','.join(BETA_SCHEDULES)}")
    if c.get("prediction_type", "epsilon") not in PREDICTIONS:
        raise InputError(f"{where}: prediction_type {c.get('prediction_type')!r}; this toolkit trains and samples "
                         f"{', '.join(PREDICTIONS)}")
    if not (_finite(c.get("beta_start")) and _finite(c.get("beta_end")) and 0 < c["beta_start"] < c["beta_end"] < 1):
        raise InputError(f"{where}: beta_start {c.get('beta_start')!r}, beta_end {c.get('beta_end')!r} must satisfy "
                         f"0 < beta_start < beta_end < 1")
    abar = scheduler.alphas_cumprod
    if not (torch.isfinite(abar).all() and (abar > 0).all() and (abar <= 1).all()):
        raise InputError(f"{where}: the schedule's cumulative alphas are not all in (0, 1]")
