"""Latency of a distilled one-pass student (``diffusion.distill``) beside one bare UNet forward (issue 13).

    from diffusion.bench_student import run_student_bench; run_student_bench(quick=True)
    python -m eval bench --only student --out data/bench/bench_student.json   # the README table
    python -m eval bench --only control          # the control stage's ``student_rows``

Per student preset (the tiny UNet and the per-cell denoiser, ``PRESETS``), grid N (8, 32, 64), batch B (1, 64)
and inference variant (fp32; bf16 autocast; channels-last fp32), a
student run with random weights (latency does not depend on training) is loaded with
``DiffusionController.from_pretrained`` and its own defaults (DDIM, 1 step, k = 1), and the median wall time
of ``act`` over repeats after one warm-up call is measured beside, in the same process and on the same batch,
the median time of ONE bare ``unet(x, t)`` forward of the same model (same variant). ``ratio_to_bare`` =
act / bare: what the controller adds (window assembly, normalisation, one DDIM step, clipping) in units of
one network pass. Targets (issue 13): N = 32, B = 1: ratio <= 2.5 and <= 20 ms; B = 64: >= 500 cell-actions
per ms.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["run_bench", "run_student_bench", "VARIANTS", "TARGETS"]

VARIANTS = {"fp32": dict(unet_dtype="float32"), "bf16": dict(unet_dtype="bfloat16"),
            "channels-last": dict(unet_dtype="float32", channels_last=True)}
"""Inference variants: controller keyword arguments."""

SLOW_SKIP = 2.0
"""A variant whose act is over this many times slower than fp32's (same N, B) is not run at the later sizes
(bf16 on a CPU without bf16 instructions is 15-35x slower; at N = 64, B = 64 that would take minutes)."""

TARGETS = {"ratio_to_bare_max": 2.5, "ms_b1_n32_max": 20.0, "cell_actions_per_ms_b64_min": 500.0}


def _student_run(path: Path, preset: str, grid: int) -> Path:
    from datagen.schema import CHANNELS
    from datagen.provenance import package_versions
    from diffusers import DDPMScheduler

    from .distill import STUDENT_SAMPLING
    from .presets import make_unet
    from .run import save_run

    torch.manual_seed(0)
    unet = make_unet(preset, len(CHANNELS), grid)
    meta = {"mode": "fixed-target", "channels": list(CHANNELS), "known": [c for c in CHANNELS if c != "a"],
            "grid": grid, "preset": preset, "norm": {"mean": [0.0] * 5, "std": [1.0] * 5}, "target": "s_next",
            "noisy_target_max_ratio": 0.5, "step_p95": 0.1, "history": 0, "seed": 0, "step": 0,
            "sampling": dict(STUDENT_SAMPLING), "teacher": {"path": "(bench: random weights)"},
            "config": {"bench": True}, "versions": package_versions()}
    return save_run(path, unet, DDPMScheduler(num_train_timesteps=1000, prediction_type="sample"), meta)


def _median_time(fn, repeats: int, device) -> tuple[float, float]:
    from .bench_train import _sync

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), float(np.min(times))


def run_student_bench(quick: bool = False, *, preset: str = "tiny", grids: tuple[int, ...] | None = None,
                      batches: tuple[int, ...] = (1, 64), variants: tuple[str, ...] | None = None,
                      repeats: int | None = None, device: torch.device | None = None, skip_slow: bool = True) -> dict:
    """``{"rows": [...], "notes": [...]}``: one row per grid, batch and variant (see the module docstring)."""
    from datagen.threads import resolve_threads, torch_threads

    from .bench_train import bench_device
    from .controller import DiffusionController

    device = device or bench_device()
    grids = grids or ((8, 32) if quick else (8, 32, 64))
    variants = variants or (("fp32", "bf16") if quick else tuple(VARIANTS))
    if variants[0] != "fp32":
        raise ValueError("the fp32 variant comes first (the others are compared with it)")
    repeats = repeats or (5 if quick else 15)
    rng = np.random.default_rng(0)
    rows, skip, skipped, fp32_s = [], set(), set(), float("inf")
    with tempfile.TemporaryDirectory(prefix="bench_student_") as tmp, torch.inference_mode():
        for N in grids:
            run = _student_run(Path(tmp) / f"{preset}{N}", preset, N)
            for B in batches:
                obs = [rng.normal(0, 0.3, (B, N, N)).astype(np.float32) for _ in range(4)]
                reps = repeats if B * N * N <= 4096 else max(3, repeats // 5)
                for name in variants:
                    if name in skip:
                        skipped.add(f"{name} not run at N={N}, B={B}: over {SLOW_SKIP:g}x slower than fp32 at a smaller size")
                        continue
                    kw = VARIANTS[name]
                    ctrl = DiffusionController.from_pretrained(run, device=str(device), **kw)
                    calls = []
                    forward = ctrl.unet.forward
                    ctrl.unet.forward = lambda *a, **k: (calls.append(1), forward(*a, **k))[1]
                    ctrl.reset(B)
                    ctrl.act(*obs)  # warm-up
                    passes = len(calls)
                    act_s, act_min = _median_time(lambda: ctrl.act(*obs), reps, device)
                    x = torch.randn(B, 5, N, N, device=device)
                    if kw.get("channels_last"):
                        x = x.contiguous(memory_format=torch.channels_last)
                    t = torch.tensor(999, device=device)
                    n_threads = resolve_threads(ctrl.threads, B * N * N)
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=kw["unet_dtype"] == "bfloat16"), \
                            torch_threads(n_threads):  # the bare forward with the controller's own thread count
                        forward(x, t)
                        bare_s, bare_min = _median_time(lambda: forward(x, t), reps, device)
                    rows.append({
                        "preset": preset, "N": N, "B": B, "variant": name, "unet_passes": passes,
                        "act_ms": 1e3 * act_s, "act_min_ms": 1e3 * act_min, "bare_unet_ms": 1e3 * bare_s,
                        "bare_min_ms": 1e3 * bare_min, "ratio_to_bare": act_s / bare_s,
                        "us_per_cell": 1e6 * act_s / (B * N * N), "cell_actions_per_ms": B * N * N / (1e3 * act_s),
                        "repeats": reps, "threads": n_threads,
                    })
                    if skip_slow and name != "fp32" and act_s > SLOW_SKIP * fp32_s:
                        skip.add(name)
                    if name == "fp32":
                        fp32_s = act_s
    notes = sorted(skipped)
    for r in rows:
        if r["N"] == 32 and r["B"] == 1:
            ok = r["ratio_to_bare"] <= TARGETS["ratio_to_bare_max"] and r["act_ms"] <= TARGETS["ms_b1_n32_max"]
            notes.append(f"student {r['preset']} {r['variant']}, N=32, B=1: {r['act_ms']:.1f} ms per act = {r['ratio_to_bare']:.2f} "
                         f"bare forwards (targets <= 2.5 and <= 20 ms: {'met' if ok else 'missed'})")
        if r["N"] == 32 and r["B"] == 64:
            ok = r["cell_actions_per_ms"] >= TARGETS["cell_actions_per_ms_b64_min"]
            notes.append(f"student {r['preset']} {r['variant']}, N=32, B=64: {r['cell_actions_per_ms']:.0f} cell-actions per ms "
                         f"(target >= 500: {'met' if ok else 'missed'})")
    return {"rows": rows, "notes": notes, "threads": torch.get_num_threads(), "device": str(device)}


PRESETS = ("tiny", "cell")
"""Student presets the ``student`` stage measures: the tiny UNet and the per-cell denoiser (``--preset cell``)."""


def run_bench(quick: bool = False) -> dict:
    """Stage ``student`` of ``python -m eval bench`` (its one command line): :func:`run_student_bench` per preset
    in :data:`PRESETS` and the targets it is judged against."""
    parts = [run_student_bench(quick, preset=p) for p in PRESETS]
    out = dict(parts[0], rows=[r for p in parts for r in p["rows"]], notes=[n for p in parts for n in p["notes"]])
    return dict(out, presets=list(PRESETS), quick=quick, targets=TARGETS)
