"""Training throughput: the project's loop (``diffusion.train``) against a bare diffusers loop (DESIGN §7).

    python -m eval bench --only train [--quick] [--out bench.json]   # the one command line (eval.bench)
    from diffusion.bench_train import run_bench; run_bench(quick=True)

Per preset, in one process run and alternating (so both see the same machine load): ``train`` on a
generated independent-``gain`` dataset (mode fixed-target, validation only at the end, one checkpoint at the
end), and the bare loop of diffusers' unconditional-training example (``add_noise``, ``UNet2DModel``, MSE,
backward, gradient clipping, AdamW, ``EMAModel``) on the same model, batch size and optimiser with batches
drawn from an in-memory tensor. Reported: median seconds per step of each (the first step of each repeat is
warm-up and left out), the project's overhead = median over repeats of (project / bare median step time of
that repeat) - 1 (target <= 5%; the pair of a repeat runs back to back, so load changes cancel), the
same ratio of per-step *CPU* time (``time.process_time``; steadier than wall time on a shared machine), its
loop-level steps/s (including logging, validation and the final checkpoint), and the share of its step time
spent waiting for data. These machines are noisy: read medians and ratios. The result has ``rows`` (one
flat dict per preset) and ``notes`` for ``python -m eval bench``.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

__all__ = ["run_bench", "bare_loop"]

_GRID = {"tiny": 16, "small": 16, "paper": 32}


def bench_device() -> torch.device:
    """The device accelerate picks on this machine (a GPU where there is one), for both loops alike."""
    from accelerate import Accelerator

    return Accelerator(cpu=not torch.cuda.is_available()).device


def _sync(device: torch.device) -> None:
    if device.type == "cuda":  # kernels run asynchronously: wait for them before reading the clock
        torch.cuda.synchronize(device)


def bare_loop(preset: str, grid: int, batch: np.ndarray | torch.Tensor, batch_size: int, steps: int, *,
              lr: float = 1e-4, seed: int = 0, device: torch.device | str = "cpu", channels_last: bool = False,
              bf16: bool = False, fused: bool = False, phases: dict | None = None) -> tuple[list[float], list[float]]:
    """(wall, CPU) seconds per step of a bare diffusers DDPM loop on windows ``batch`` ((M, C, N, N), normalised).

    ``channels_last``: model and inputs in ``torch.channels_last``; ``bf16``: forward under CPU/CUDA
    ``torch.autocast(bfloat16)`` (loss in float32); ``fused``: ``AdamW(fused=True)``; ``phases``: a dict that receives per-step wall seconds of
    ``data`` (batch, noise, add_noise), ``forward``, ``backward``, ``clip``, ``optimizer`` and ``ema``.
    """
    from diffusers import DDPMScheduler
    from diffusers.training_utils import EMAModel

    from .presets import make_unet

    device = torch.device(device)
    data = torch.as_tensor(batch).to(device)
    torch.manual_seed(seed)
    model = make_unet(preset, data.shape[1], grid).to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-2, **({"fused": True} if fused else {}))
    ema = EMAModel(model.parameters(), decay=0.9999, foreach=True)
    sched = DDPMScheduler(num_train_timesteps=1000)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16)
    times, cpu = [], []
    marks = []

    def mark():
        if phases is not None:
            _sync(device)
            marks.append(time.perf_counter())

    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        marks = [t0]
        x0 = data[torch.randint(0, len(data), (batch_size,))]
        noise = torch.randn_like(x0)
        t = torch.randint(0, 1000, (batch_size,), device=device)
        x_in = sched.add_noise(x0, noise, t)
        if channels_last:
            x_in = x_in.contiguous(memory_format=torch.channels_last)
        mark()
        with autocast:
            pred = model(x_in, t).sample
        loss = torch.nn.functional.mse_loss(pred.float(), noise)
        mark()
        loss.backward()
        mark()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        mark()
        opt.step()
        opt.zero_grad(set_to_none=True)
        mark()
        ema.step(model.parameters())
        _sync(device)
        mark()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        if phases is not None:
            for name, a, b in zip(("data", "forward", "backward", "clip", "optimizer", "ema"), marks[:-1], marks[1:]):
                phases.setdefault(name, []).append(b - a)
    return times, cpu


def run_bench(quick: bool = False, *, presets: tuple[str, ...] | None = None, steps: int | None = None,
              repeats: int | None = None, batch_size: int = 64, variants: bool | None = None) -> dict:
    """Time both loops per preset; returns a JSON-able dict (see the module docstring).

    ``variants`` (default: not ``quick``): also ``variant_rows`` and ``profile_rows`` of
    ``diffusion.bench_train_variants`` (channels-last, fused AdamW, bf16 autocast; phase profile).
    """
    from datagen.generate import GenerateConfig, generate
    from datagen.provenance import package_versions

    from datagen.threads import resolve_threads, torch_threads

    from .data import load_data
    from .train import TrainConfig, train

    presets = presets or (("tiny",) if quick else ("tiny", "small", "paper"))
    steps = steps or (8 if quick else 30)
    repeats = repeats or (1 if quick else 3)
    device = bench_device()
    default_threads = torch.get_num_threads()
    out = {"threads": "per row (toolkit choice; '(torch default)' rows: torch's own count)",
           "torch_default_threads": default_threads, "device": str(device), "batch_size": batch_size, "steps": steps,
           "repeats": repeats, "mode": "fixed-target", "versions": package_versions(), "presets": {}}
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        tmp = Path(tmp)
        for preset in presets:
            grid = 8 if quick else _GRID[preset]
            path = tmp / f"gain{grid}.h5"
            if not path.exists():
                generate(GenerateConfig(topology="independent", family="gain", grid=grid, runs=64, steps=20,
                                        seed=0, out=str(path)))
            data = load_data(path)
            x = data.train.__getitems__(np.arange(len(data.train)))
            x = (x - torch.tensor(data.mean, dtype=torch.float32).view(1, -1, 1, 1)) / torch.tensor(
                data.std, dtype=torch.float32).view(1, -1, 1, 1)
            auto = resolve_threads(None, batch_size * grid * grid) if device.type == "cpu" else None
            choices = [("toolkit", auto)]
            if auto is not None and auto != default_threads:
                choices.append(("torch default", default_threads))  # what a user got before the toolkit chose
            for choice, n_threads in choices:
                proj, bare, loop_rate, waits, ratios, cpu_ratios = [], [], [], [], [], []
                for r in range(repeats):
                    with torch_threads(n_threads) if n_threads else contextlib.nullcontext():
                        wall_s, cpu_s = bare_loop(preset, grid, x, batch_size, steps, device=device)
                    bare.append(float(np.median(wall_s[1:])))
                    bare_cpu = float(np.median(cpu_s[1:]))
                    res = train(TrainConfig(data=str(path), out=str(tmp / f"{preset}_{r}_{n_threads}"), preset=preset, steps=steps,
                                            batch_size=batch_size, checkpoint_every=steps, val_every=0, progress=False,
                                            val_windows=batch_size, threads=n_threads))
                    proj.append(res.step_seconds_median)
                    ratios.append(proj[-1] / bare[-1])
                    cpu_ratios.append(res.step_cpu_seconds_median / bare_cpu)
                    loop_rate.append(res.steps_per_s)
                    waits.append(res.data_wait_share)
                p, b = float(np.median(proj)), float(np.median(bare))
                out["presets"][preset if choice == "toolkit" else f"{preset} ({choice})"] = {
                    "grid": grid, "threads": n_threads, "thread_choice": choice, "project_step_s": p, "bare_step_s": b, "project_steps_per_s": 1 / p,
                    "bare_steps_per_s": 1 / b, "overhead": float(np.median(ratios)) - 1,
                    "overhead_per_repeat": [q - 1 for q in ratios],
                    "cpu_overhead": float(np.median(cpu_ratios)) - 1, "cpu_overhead_per_repeat": [q - 1 for q in cpu_ratios], "project_loop_steps_per_s": float(np.median(loop_rate)),
                    "data_wait_share": float(np.median(waits)),
                }
    out["rows"] = [{"preset": name, "N": r["grid"], "batch": batch_size, "threads": r["threads"],
                    "project_steps_per_s": r["project_steps_per_s"],
                    "bare_steps_per_s": r["bare_steps_per_s"], "overhead_pct": 100 * r["overhead"],
                    "cpu_overhead_pct": 100 * r["cpu_overhead"],
                    "loop_steps_per_s": r["project_loop_steps_per_s"], "data_wait_pct": 100 * r["data_wait_share"]}
                   for name, r in out["presets"].items()]
    out["notes"] = [f"{name}: overhead {100 * r['overhead']:.1f}% is above the 5% target" for name, r in
                    out["presets"].items() if r["overhead"] > 0.05]
    if variants if variants is not None else not quick:
        from .bench_train_variants import run_variants

        v = run_variants(quick, batch_size=batch_size)
        out["variant_rows"], out["profile_rows"] = v["rows"], v["profile_rows"]
        out["notes"] += v["notes"]
    out["notes"].append("medians of per-step seconds (first step of each repeat left out); bare = diffusers "
                        "add_noise + UNet2DModel + MSE + clip + AdamW + EMAModel on an in-memory tensor")
    return out
