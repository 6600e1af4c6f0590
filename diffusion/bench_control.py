"""Controller latency: one ``DiffusionController.act`` per control step, at N = 32 (DESIGN §7, issue 4).

    python -m eval bench --only control [--quick] [--out bench.json]   # the one command line (eval.bench)
    from diffusion.bench_control import run_bench; run_bench(quick=True)

Per preset (random weights: latency does not depend on training), batch B in (1, 64) and sampler
(DDIM 10 steps; DDPM over the full 1000-step schedule), the median wall time of ``act`` over repeats after
one warm-up call, and, measured in the same run as the reference, the median time of the same number of
bare ``unet(x, t)`` forward passes on the same batch: ``overhead`` = act / bare - 1 is what the sampling
loop, the conditioning and the normalisation add. Full-schedule DDPM runs of the bigger presets would take
minutes, so except for tiny at B = 1 they are timed over ``ddpm_measured_steps`` steps (default 100 at
B = 1, 20 at B = 64) and scaled to 1000 (``extrapolated`` = True; the per-step cost is the same at every
step). DDIM at B = 64 uses at most 3 repeats. Target: tiny, B = 1, DDIM-10 <= 100 ms. These machines are
noisy: read medians and ratios, and the thread count. Every row runs with the controller's own thread choice
(``threads="auto"``, the bare calls with the same count); where torch's default count differs, one more
DDIM-10 fp32 row per batch (``thread_choice: "torch default"``) gives what a user got before.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["run_bench", "random_run", "TARGET_MS"]

TARGET_MS = 100.0
"""Latency target of one control step for the tiny preset at B = 1 with DDIM-10."""

GRID = 32


def random_run(path: Path, preset: str, grid: int) -> Path:
    from datagen.schema import CHANNELS
    from datagen.provenance import package_versions
    from diffusers import DDPMScheduler

    from .presets import make_unet
    from .run import save_run

    torch.manual_seed(0)
    unet = make_unet(preset, len(CHANNELS), grid)
    meta = {"mode": "fixed-target", "channels": list(CHANNELS), "known": [c for c in CHANNELS if c != "a"],
            "grid": grid, "preset": preset, "norm": {"mean": [0.0] * 5, "std": [1.0] * 5}, "target": "s_next",
            "noisy_target_max_ratio": 0.5, "step_p95": 0.1, "history": 0, "seed": 0, "step": 0,
            "config": {"bench": True}, "versions": package_versions()}
    return save_run(path, unet, DDPMScheduler(num_train_timesteps=1000), meta)


def _time(fn, repeats: int, device: torch.device = torch.device("cpu"), runs: list | None = None) -> tuple[float, float]:
    """(median, min) seconds of ``fn()`` over ``repeats`` calls (CUDA work waited for); ``runs`` gets every one."""
    from .bench_train import _sync

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    if runs is not None:
        runs.extend(times)
    return float(np.median(times)), float(np.min(times))


def run_bench(quick: bool = False, *, presets: tuple[str, ...] | None = None, batches: tuple[int, ...] | None = None,
              repeats: int | None = None, ddpm_measured_steps: int | None = None, student: bool = True) -> dict:
    """Time one control step per preset, batch and sampler; returns ``{"rows": [...], "notes": [...], ...}``.

    With ``student`` also ``student_rows``: a distilled one-pass student (``diffusion.bench_student``) at
    N = 8, 32 (, 64 unless ``quick``), B = 1 and 64, beside one bare UNet forward of the same model.
    ``quick`` (a couple of CPU-minutes at most): B = 1 only, fp32 only.
    """
    from datagen.provenance import package_versions

    from datagen.threads import resolve_threads, torch_threads, torch_threads_for

    from .bench_train import bench_device
    from .controller import DiffusionController

    device = bench_device()
    default_threads = torch.get_num_threads()

    presets = presets or (("tiny",) if quick else ("tiny", "small", "paper"))
    batches = batches or ((1,) if quick else (1, 64))  # quick: one B = 64 DDIM-10 step alone costs seconds
    repeats = repeats or (3 if quick else 7)
    rng = np.random.default_rng(0)
    rows, notes = [], []
    with tempfile.TemporaryDirectory(prefix="bench_control_") as tmp, torch.inference_mode():
        for preset in presets:
            run = random_run(Path(tmp) / preset, preset, GRID)
            for B in batches:
                obs = [rng.normal(0, 0.3, (B, GRID, GRID)).astype(np.float32) for _ in range(4)]
                configs = [("ddim", 10, "float32", "auto"), ("ddpm", 1000, "float32", "auto")]
                if not quick:  # bf16 autocast on a CPU without bf16 instructions is many times slower
                    configs.insert(1, ("ddim", 10, "bfloat16", "auto"))
                if device.type == "cpu" and torch_threads_for(B * GRID * GRID) != default_threads:
                    configs.append(("ddim", 10, "float32", default_threads))  # what a user got before: torch's default
                for sampler, steps, dtype, threads in configs:
                    measured = steps
                    if sampler == "ddpm":
                        full = preset == "tiny" and not quick and B == 1
                        measured = 1000 if full else (ddpm_measured_steps or (20 if quick or B > 1 else 100))
                    ctrl = DiffusionController.from_pretrained(run, sampler=sampler, steps=measured, unet_dtype=dtype,
                                                               device=str(device), threads=threads)
                    n_threads = resolve_threads(threads, B * GRID * GRID)
                    ctrl.act(*obs)  # warm-up
                    reps = 1 if sampler == "ddpm" else (repeats if B == 1 else max(1, min(repeats, 3)))
                    act_runs: list[float] = []
                    act_s, act_min = _time(lambda: ctrl.act(*obs), reps, device, act_runs)
                    x = torch.randn(B, 5, GRID, GRID, device=device)
                    t = torch.tensor(500, device=device)
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16"), \
                            torch_threads(n_threads):  # the bare calls with the controller's thread count
                        bare_s, _ = _time(lambda: [ctrl.unet(x, t) for _ in range(measured)], reps, device)
                    scale = steps / measured
                    rows.append({
                        "preset": preset, "N": GRID, "B": B, "sampler": sampler, "steps": steps, "dtype": dtype,
                        "threads": n_threads if device.type == "cpu" else None,
                        "thread_choice": "toolkit" if threads == "auto" else "torch default",
                        "ms_per_control_step": 1e3 * act_s * scale, "min_ms": 1e3 * act_min * scale,
                        "max_ms": 1e3 * max(act_runs) * scale,
                        "bare_unet_ms": 1e3 * bare_s * scale, "overhead": act_s / bare_s - 1,
                        "us_per_cell": 1e6 * act_s * scale / (B * GRID * GRID), "repeats": reps,
                        "extrapolated": measured != steps,
                    })
    for r in rows:
        if r["preset"] == "tiny" and r["B"] == 1 and r["sampler"] == "ddim" and r["thread_choice"] == "toolkit":
            ms = r["ms_per_control_step"]
            notes.append(f"tiny, B=1, DDIM-10, {r['dtype']}: median {ms:.1f} ms, min {r['min_ms']:.1f} ms per control "
                         f"step (target <= {TARGET_MS:.0f} ms: {'met' if ms <= TARGET_MS else 'missed'})")
    student_rows = []
    if student:
        from .bench_student import run_student_bench

        sres = run_student_bench(quick, device=device, variants=("fp32",) if quick else None,
                                 batches=(1,) if quick else (1, 64))
        student_rows, notes = sres["rows"], notes + sres["notes"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    notes.append(f"1-min load average at the end {load:.1f} on {os.cpu_count()} CPUs" if load is not None else "")
    return {"grid": GRID, "threads": "per row (toolkit choice; 'torch default' rows: torch's own count)",
            "torch_default_threads": default_threads, "device": str(device), "repeats": repeats,
            "load_average": load, "cpu_count": os.cpu_count(), "versions": package_versions(), "rows": rows,
            "student_rows": student_rows,
            "notes": [n for n in notes if n]}
