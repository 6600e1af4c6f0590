"""Training throughput on CPU by variant (issue 13, item 4): steps/s and cells/s beside the bare diffusers loop.

    python -m eval bench --only train-variants [--quick] --out data/bench/bench_train_variants.json
    python -m eval bench --only train          # the train stage's ``variant_rows`` (unless --quick)

Per preset and grid (tiny at N = 8, 16, 32; small at N = 8, 16), in one process run and back to back: the
project loop (``diffusion.train``, fp32) and the bare diffusers loop (``diffusion.bench_train.bare_loop``)
in fp32, channels-last, fused AdamW and bf16 autocast (what ``--mixed-precision bf16`` does; a variant over
2x slower than fp32 at a preset's first grid is not run at its larger grids). Reported: median
seconds per step (first step left out; wall and CPU time) as steps/s and cells/s (batch x N^2 windows-cells per second),
each variant's speed-up over the bare fp32 loop of the same repeat, and the bare loop's phase profile
(data, forward, backward, clip, optimizer, EMA) as shares of its step: what is not the UNet.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

__all__ = ["run_variants", "CONFIGS", "BARE_VARIANTS"]

CONFIGS = (("tiny", 8), ("tiny", 16), ("tiny", 32), ("small", 8), ("small", 16))
BARE_VARIANTS = {"bare fp32": {}, "bare channels-last": {"channels_last": True}, "bare fused AdamW": {"fused": True},
                 "bare bf16": {"bf16": True}}
SLOW_SKIP = 2.0
"""A variant more than this many times slower than bare fp32 at a preset's first grid is not run at larger grids."""


def run_variants(quick: bool = False, *, configs=None, steps: int | None = None, batch_size: int = 64) -> dict:
    from datagen.generate import GenerateConfig, generate

    from .bench_train import bare_loop, bench_device
    from .data import load_data
    from .train import TrainConfig, train

    configs = configs or ((("tiny", 8),) if quick else CONFIGS)
    steps = steps or (4 if quick else 7)
    device = bench_device()
    rows, profiles, skipped, skip = [], [], [], {}
    with tempfile.TemporaryDirectory(prefix="bench_train_variants_") as tmp:
        tmp = Path(tmp)
        for preset, N in configs:
            path = tmp / f"gain{N}.h5"
            if not path.exists():
                generate(GenerateConfig(topology="independent", family="gain", grid=N, runs=64, steps=20, seed=0,
                                        out=str(path)))
            data = load_data(path)
            x = data.train.__getitems__(np.arange(len(data.train)))
            x = (x - torch.tensor(data.mean).view(1, -1, 1, 1).float()) / torch.tensor(data.std).view(1, -1, 1, 1).float()
            step_s, cpu_s = {}, {}
            phases: dict = {}
            for name, kw in BARE_VARIANTS.items():
                if name in skip.get(preset, set()):
                    skipped.append(f"{preset} N={N}: {name} not run (over {SLOW_SKIP:g}x slower than bare fp32 at a smaller N)")
                    continue
                wall, cpu = bare_loop(preset, N, x, batch_size, steps, device=device,
                                      phases=phases if name == "bare fp32" else None, **kw)
                step_s[name], cpu_s[name] = float(np.median(wall[1:])), float(np.median(cpu[1:]))
                if cpu_s[name] > SLOW_SKIP * cpu_s["bare fp32"]:
                    skip.setdefault(preset, set()).add(name)
            res = train(TrainConfig(data=str(path), out=str(tmp / f"{preset}{N}"), preset=preset, steps=steps,
                                    batch_size=batch_size, checkpoint_every=steps, val_every=0, progress=False,
                                    val_windows=batch_size))
            step_s["project fp32"], cpu_s["project fp32"] = res.step_seconds_median, res.step_cpu_seconds_median
            ref, ref_cpu = step_s["bare fp32"], cpu_s["bare fp32"]
            for name, s in step_s.items():
                rows.append({"preset": preset, "N": N, "variant": name, "steps_per_s": 1 / s,
                             "cells_per_s": batch_size * N * N / s, "speedup_vs_bare_fp32": ref / s,
                             "steps_per_cpu_s": 1 / cpu_s[name], "cpu_speedup_vs_bare_fp32": ref_cpu / cpu_s[name]})
            total = sum(float(np.median(v[1:])) for v in phases.values())
            profiles.append({"preset": preset, "N": N, **{f"{k}_pct": 100 * float(np.median(v[1:])) / total
                                                          for k, v in phases.items()}})
    notes = list(skipped)
    for preset, N in configs:
        best = max((r for r in rows if r["preset"] == preset and r["N"] == N), key=lambda r: r["steps_per_cpu_s"])
        notes.append(f"{preset} N={N}: least CPU per step {best['variant']} {best['steps_per_cpu_s']:.2f} steps per "
                     f"CPU-second ({best['cpu_speedup_vs_bare_fp32']:.2f}x bare fp32)")
    return {"rows": rows, "profile_rows": profiles, "notes": notes, "steps": steps, "batch_size": batch_size,
            "threads": torch.get_num_threads(), "device": str(device)}


def run_bench(quick: bool = False) -> dict:
    """Stage ``train-variants`` of ``python -m eval bench`` (its one command line): :func:`run_variants`."""
    return dict(run_variants(quick), quick=quick)
