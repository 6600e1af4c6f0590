"""``python -m eval demo``: the whole toolkit on a small embedded default, on a laptop CPU.

    python -m eval demo --out reports/demo      # prints the path of report.html

1. generate a training file and a held-out file (independent `gain` grid, 8×8, goal-directed ``setpoint``
   policy: the one-step oracle plus exploration noise tracking varying setpoints, so channel ``s_next``
   can hold the setpoint, DESIGN §8);
2. train the ``tiny`` preset in each of the three modes on CPU;
3. evaluate offline (three generation methods) and in closed loop on fresh plants against every baseline;
4. write ``report.html`` and ``metrics.json``.

Every stage goes through the same library function as its command line, so the demo is also the
integration test of the toolkit (``tests/test_demo.py`` runs it with fewer steps).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

__all__ = ["DemoConfig", "run_demo"]


@dataclass(frozen=True)
class DemoConfig:
    """The embedded default; every field has a value that finishes in minutes on 2 CPU cores."""

    out: str = "reports/demo"
    """Folder for data/, runs/ and report/."""
    seed: int = 0
    """Root seed of every stage."""
    grid: int = 8
    """Grid side N."""
    family: str = "gain"
    """Cell family (one free parameter per cell, so a_t is identifiable from the five channels, DESIGN §8)."""
    topology: str = "independent"
    """Topology of training and held-out plants."""
    train_runs: int = 512
    """Runs in the training file."""
    train_plants: int = 16
    """Distinct plants in the training file."""
    steps: int = 50
    """Steps per run."""
    scenario: str = "varying"
    """Setpoint scenario the data's runs track."""
    noise: float = 0.3
    """Exploration noise of the setpoint policy."""
    target: str = "s_next"
    """What channel ``s_next`` holds in training: the achieved next state (hindsight relabelling). In the
    pre-protocol study (data/pre_protocol/results.md) it beat the tracked setpoint in all three scenarios."""
    modes: tuple[str, ...] = ("full", "fixed-target", "noisy-target")
    """Training modes, one tiny model each."""
    train_steps: int | None = None
    """Training steps per mode (None: 800)."""
    batch_size: int = 64
    """Training batch."""
    lr: float = 1e-3
    """Learning rate; higher than the paper's 1e-4 so that a few CPU minutes suffice."""
    episodes: int = 16
    """Closed-loop episodes per plant and scenario."""
    plants: int = 1
    """Fresh held-out plants in closed loop."""
    T: int = 50
    """Closed-loop episode length."""
    samples: int = 5
    """DDIM samples per control step (median); 5 lifted the band reward by 0.06-0.14 over 1 in the study."""
    offline_windows: int = 256
    """Held-out windows for the offline methods."""


def run_demo(cfg: DemoConfig = DemoConfig(), progress=print) -> Path:
    """Run the demo; returns the path of the report page."""
    from datagen.generate import GenerateConfig, generate
    from diffusion.train import TrainConfig, train

    from .evaluate import ReportConfig, build_report

    t0 = time.perf_counter()
    root = Path(cfg.out)
    (root / "data").mkdir(parents=True, exist_ok=True)
    (root / "runs").mkdir(parents=True, exist_ok=True)
    gen = GenerateConfig(topology=cfg.topology, grid=cfg.grid, runs=cfg.train_runs, steps=cfg.steps,
                         plants=cfg.train_plants, seed=cfg.seed, out=str(root / "data" / "train.h5"),
                         family=cfg.family, policy="setpoint", scenario=cfg.scenario, noise=cfg.noise,
                         overwrite=True)
    progress(f"[demo] generating {gen.out}")
    generate(gen)
    held = replace(gen, runs=max(16, cfg.train_runs // 8), plants=4, seed=cfg.seed + 1000,
                   out=str(root / "data" / "heldout.h5"))
    progress(f"[demo] generating {held.out}")
    generate(held)
    runs = []
    for mode in cfg.modes:
        out = root / "runs" / mode
        tc = TrainConfig(data=gen.out, out=str(out), mode=mode, preset="tiny", steps=cfg.train_steps or 800, target=cfg.target,
                         batch_size=cfg.batch_size, lr=cfg.lr, seed=cfg.seed, val_every=100,
                         checkpoint_every=10**9, progress=False, device="cpu")
        progress(f"[demo] training tiny/{mode} for {tc.steps} steps")
        res = train(tc)
        progress(f"[demo]   loss {res.train_loss:.4f} (val {res.val_loss}), {res.steps_per_s:.1f} steps/s")
        runs.append(str(out))
    rc = ReportConfig(models=tuple(runs), data=held.out, out=str(root / "report"), episodes=cfg.episodes,
                      T=cfg.T, plants=cfg.plants, samples=cfg.samples, offline_windows=cfg.offline_windows,
                      seed=cfg.seed)
    progress("[demo] evaluating")
    page = build_report(rc, progress=lambda s: progress(f"[demo]   {s}"))
    progress(f"[demo] done in {time.perf_counter() - t0:.0f} s")
    return page
