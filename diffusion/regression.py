"""A learned non-diffusion baseline: plain regression of ``a_t`` from the other channels (issue 12, item 4).

The same data, channels and normalisation as the DDPM (``diffusion.data.load_data``), and the same
optimiser, batch and step budget; only the objective differs: one forward pass predicts the normalised
``a`` from the known channels, trained by mean squared error. Two networks:

- ``unet``: the DDPM's UNet preset (``diffusion.presets``) with the known channels in and one channel out,
  timestep fixed at 0 (so the same architecture and parameter count as the DDPM, minus the noise input);
- ``mlp``: a per-cell MLP, 1x1 convolutions over the known channels of one cell (no spatial context),
  so it acts on any grid size.

    python -m diffusion.regression --data data/x.h5 --model unet --steps 600 --lr 1e-3 --out runs/reg
    from diffusion.regression import RegressionController
    ctrl = RegressionController.from_pretrained("runs/reg")      # same act/reset as DiffusionController
    a = ctrl.act(s_prev, a_prev, s, setpoint)

Run folder (no pickle): ``regression.json`` (kind, network, channels, norm, grid, config, provenance,
weights hash) and ``model.safetensors``. ``load_controller(path)`` opens a DDPM run or a regression run.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from datagen.errors import InputError
from datagen.provenance import package_versions, source_state

__all__ = ["RegressionConfig", "train_regression", "RegressionController", "load_controller", "main"]

KIND = "regression"
WEIGHTS = "model.safetensors"
NETWORKS = ("unet", "mlp")


@dataclass(frozen=True)
class RegressionConfig:
    """A regression baseline's training run; stored in regression.json["config"]."""

    data: str = ""
    """Dataset file (HDF5 schema 1), the DDPM's training data."""
    out: str = "runs/reg"
    """Run folder to write (must not exist yet)."""
    network: str = "unet"
    """``unet`` (the DDPM preset's UNet, known channels in, ``a`` out) or ``mlp`` (per cell)."""
    preset: str = "tiny"
    """UNet preset (``network="unet"``)."""
    hidden: int = 128
    """MLP width (``network="mlp"``): three hidden layers of this many units."""
    steps: int = 600
    """Optimiser steps."""
    batch_size: int = 64
    """Windows per step."""
    lr: float = 1e-3
    """AdamW learning rate (constant)."""
    weight_decay: float = 1e-2
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Clip the gradient's global norm (0: no clipping)."""
    target: str = "s_next"
    """What channel ``s_next`` holds in training (``diffusion.data.TARGETS``)."""
    history: int = 0
    """Extra history steps as channels, as ``TrainConfig.history``."""
    opening: bool = False
    """Also the windows of each run's first ``history`` steps, as ``TrainConfig.opening``."""
    val_fraction: float = 0.1
    """Share of runs held out (their MSE is reported)."""
    seed: int = 0
    """Seeds the weights, the split and the data order."""


def _mlp(c_in: int, hidden: int) -> torch.nn.Module:
    conv = torch.nn.Conv2d
    return torch.nn.Sequential(conv(c_in, hidden, 1), torch.nn.SiLU(), conv(hidden, hidden, 1), torch.nn.SiLU(),
                               conv(hidden, hidden, 1), torch.nn.SiLU(), conv(hidden, 1, 1))


class _UNetRegressor(torch.nn.Module):
    """``UNet2DModel`` with the known channels in and ``a`` out, timestep 0."""

    def __init__(self, unet):
        super().__init__()
        self.unet = unet

    def forward(self, x):
        return self.unet(x, torch.zeros(x.shape[0], dtype=torch.long, device=x.device)).sample


def _build(arch: dict) -> torch.nn.Module:
    if arch["network"] == "mlp":
        return _mlp(arch["in_channels"], arch["hidden"])
    from diffusers import UNet2DModel

    return _UNetRegressor(UNet2DModel.from_config(arch["unet_config"]))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def train_regression(cfg: RegressionConfig) -> Path:
    """Train a regression baseline and write its run folder; returns the folder.

    Each step takes the same deterministic batches as ``diffusion.train`` (``StepBatchSampler``), normalises
    them with the training split's per-channel mean and std, and minimises MSE(net(known), a).
    """
    from safetensors.torch import save_file

    from .data import StepBatchSampler, load_data
    from .run import training_plants
    from .presets import CELL_PRESETS, PRESETS, check_grid

    if cfg.network not in NETWORKS:
        raise InputError(f"unknown network {cfg.network!r}; choose {' or '.join(NETWORKS)}")
    if cfg.network == "unet" and cfg.preset in CELL_PRESETS:
        raise InputError(f"preset {cfg.preset} is not a UNet; for a per-cell regression use --network mlp")
    out = Path(cfg.out)
    if out.exists():
        raise InputError(f"{out} already exists; pick another --out")
    from datagen.outputs import check_output_parent

    check_output_parent(out)  # missing parents are created when the run is saved (issue 20)
    if cfg.steps < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise InputError("steps and batch size must be >= 1 and lr > 0")
    data = load_data(cfg.data, history=cfg.history, target=cfg.target, val_fraction=cfg.val_fraction, seed=cfg.seed,
                     opening=cfg.opening)
    channels = tuple(data.channels)
    ia = channels.index("a")
    known = [i for i in range(len(channels)) if i != ia]
    torch.manual_seed(cfg.seed)
    if cfg.network == "unet":
        from diffusers import UNet2DModel

        check_grid(cfg.preset, data.grid)
        unet = UNet2DModel(sample_size=data.grid, in_channels=len(known), out_channels=1, **PRESETS[cfg.preset])
        arch = {"network": "unet", "unet_config": dict(unet.config), "in_channels": len(known)}
        net = _UNetRegressor(unet)
    else:
        arch = {"network": "mlp", "in_channels": len(known), "hidden": int(cfg.hidden)}
        net = _build(arch)
    mean = torch.tensor(data.mean, dtype=torch.float32).view(1, -1, 1, 1)
    std = torch.tensor(data.std, dtype=torch.float32).view(1, -1, 1, 1)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sampler = StepBatchSampler(len(data.train), cfg.batch_size, cfg.seed)
    batches = iter(sampler)
    t0, c0 = time.perf_counter(), time.process_time()
    losses = []
    net.train()
    for _ in range(cfg.steps):
        x = (data.train.__getitems__(next(batches)) - mean) / std
        loss = torch.nn.functional.mse_loss(net(x[:, known]), x[:, ia:ia + 1])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        opt.step()
        losses.append(loss.item())
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    net.eval()
    val = None
    if data.val is not None:
        with torch.no_grad():
            idx = np.unique(np.linspace(0, len(data.val) - 1, min(1024, len(data.val))).round().astype(np.int64))
            x = (data.val.__getitems__(idx) - mean) / std
            val = float(torch.nn.functional.mse_loss(net(x[:, known]), x[:, ia:ia + 1]))
    from datagen.outputs import make_parents

    make_parents(out)
    tmp = out.with_name(f".{out.name}.tmp.{os.getpid()}")
    tmp.mkdir()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp / WEIGHTS))
    meta = {
        "kind": KIND, "arch": arch, "channels": list(channels), "known": [channels[i] for i in known],
        "grid": data.grid, "history": cfg.history, "target": data.target, "step_p95": data.step_p95,
        "norm": {"mean": data.mean.tolist(), "std": data.std.tolist()},
        "train_loss": float(np.mean(losses[-50:])), "val_mse": val, "train_seconds": seconds, "train_cpu_seconds": cpu,
        "data": {"path": data.path, "runs": data.info.runs, "train_runs": data.train_runs.tolist(),
                 "train_windows": len(data.train), **training_plants(data.path)},  # held-out guard (issue 11), as a DDPM run's run.json
        "config": asdict(cfg), "seed": cfg.seed, "versions": package_versions(), **source_state(),
        "weights_sha256": _sha256(tmp / WEIGHTS),
    }
    (tmp / "regression.json").write_text(json.dumps(meta, indent=1) + "\n")
    os.replace(tmp, out)
    return out


class RegressionController:
    """``a_t = net(known channels)``, denormalised and clipped: one forward pass per control step.

    The same ``act(s_prev, a_prev, s, setpoint)`` / ``reset(batch)`` as ``DiffusionController`` (the
    setpoint fills channel ``s_next``; history channels come from an internal buffer). It is deterministic.
    ``grid=None`` lets a UNet act on any N its down-sampling allows (the MLP takes any N anyway).
    """

    def __init__(self, meta: dict, net: torch.nn.Module, *, grid: int | None | str = "trained"):
        self.meta, self.net = meta, net.eval()
        self.channels = tuple(meta["channels"])
        self.history = int(meta.get("history", 0))
        self.trained_grid = int(meta["grid"])
        self.network = meta["arch"]["network"]
        if self.network == "mlp" and grid == "trained":
            grid = None
        self.grid = self.trained_grid if grid == "trained" else grid
        blocks = meta["arch"].get("unet_config", {}).get("block_out_channels", [0])
        self.factor = 2 ** (len(blocks) - 1) if self.network == "unet" else 1
        self.mean = torch.tensor(meta["norm"]["mean"], dtype=torch.float32).view(1, -1, 1, 1)
        self.std = torch.tensor(meta["norm"]["std"], dtype=torch.float32).view(1, -1, 1, 1)
        self._ia = self.channels.index("a")
        self._known = [i for i in range(len(self.channels)) if i != self._ia]
        self.name = f"regression-{self.network}"
        self.reset()

    @classmethod
    def from_pretrained(cls, run_dir, *, grid: int | None | str = "trained") -> "RegressionController":
        """Load a folder written by ``train_regression``; InputError for a missing or modified one."""
        from safetensors.torch import load_file

        run_dir = Path(run_dir)
        path = run_dir / "regression.json"
        if not path.is_file():
            raise InputError(f"{run_dir}: not a regression run (no regression.json)")
        meta = json.loads(path.read_text())
        if meta.get("kind") != KIND:
            raise InputError(f"{path}: kind {meta.get('kind')!r}, expected {KIND!r}")
        weights = run_dir / WEIGHTS
        if not weights.is_file() or _sha256(weights) != meta.get("weights_sha256"):
            raise InputError(f"{weights}: missing or does not match regression.json's weights_sha256")
        net = _build(meta["arch"])
        net.load_state_dict(load_file(str(weights)))
        return cls(meta, net, grid=grid)

    def reset(self, batch: int | None = None) -> None:
        self._past: list[tuple[np.ndarray, np.ndarray]] = []

    def _arr(self, name, x) -> np.ndarray:
        arr = np.asarray(x)
        if arr.ndim != 3 or arr.shape[1] != arr.shape[2] or arr.dtype.kind != "f":
            raise InputError(f"{name} must be a float array of shape (B, N, N), got {arr.dtype} {arr.shape}")
        n = arr.shape[1]
        if (self.grid is not None and n != self.grid) or n % self.factor:
            raise InputError(f"{name} has grid {n}x{n}; the model was trained on {self.trained_grid}x{self.trained_grid}"
                             " (from_pretrained(..., grid=None) takes other sizes)")
        return arr.astype(np.float32, copy=False)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        """a_t (B, N, N) float32 in [-1, 1] for raw-unit (B, N, N) s_{t-1}, a_{t-1}, s_t and sp_{t+1}."""
        vals = {"s_prev": self._arr("s_prev", s_prev), "a_prev": self._arr("a_prev", a_prev),
                "s": self._arr("s", s), "s_next": self._arr("setpoint", setpoint)}
        oldest = self._past[0][0] if self._past else vals["s_prev"]
        for k in range(2, self.history + 2):
            idx = len(self._past) - (k - 1)
            s_k, a_k = self._past[idx] if idx >= 0 else (oldest, np.zeros_like(oldest))
            vals[f"s_prev{k}"], vals[f"a_prev{k}"] = s_k, a_k
        B, n = vals["s"].shape[0], vals["s"].shape[1]
        win = np.zeros((B, len(self.channels), n, n), np.float32)
        for i, c in enumerate(self.channels):
            if c != "a":
                win[:, i] = vals[c]
        if self.history:
            self._past.append((vals["s_prev"].copy(), vals["a_prev"].copy()))
            del self._past[: -self.history]
        x = (torch.from_numpy(win) - self.mean) / self.std
        with torch.no_grad():
            a = self.net(x[:, self._known])[:, 0] * self.std[0, self._ia] + self.mean[0, self._ia]
        return a.clamp_(-1.0, 1.0).numpy().astype(np.float32)


def load_controller(run_dir, **kwargs):
    """A controller from a run folder: ``RegressionController`` for a regression run, else
    ``DiffusionController.from_pretrained(run_dir, **kwargs)``."""
    if (Path(run_dir) / "regression.json").is_file():
        return RegressionController.from_pretrained(run_dir, **{k: v for k, v in kwargs.items() if k == "grid"})
    from .controller import DiffusionController

    return DiffusionController.from_pretrained(run_dir, **kwargs)


def main(argv=None) -> int:
    """``python -m diffusion.regression``: train a regression baseline; exit 2 with one line on bad input."""
    p = argparse.ArgumentParser(prog="python -m diffusion.regression", description=__doc__.split("\n\n")[0])
    for f in RegressionConfig.__dataclass_fields__.values():
        if isinstance(f.default, bool):  # a flag: type=bool would read "--opening False" as True
            p.add_argument("--" + f.name.replace("_", "-"), action="store_true", default=f.default)
        else:
            p.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    args = p.parse_args(argv)
    try:
        out = train_regression(RegressionConfig(**vars(args)))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    meta = json.loads((out / "regression.json").read_text())
    val = "n/a" if meta["val_mse"] is None else f"{meta['val_mse']:.4g}"
    print(f"{out}: {meta['arch']['network']} regression, train MSE {meta['train_loss']:.4g}, "
          f"val MSE {val}, {meta['train_cpu_seconds']:.0f} CPU-s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
