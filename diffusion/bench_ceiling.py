"""What bounds issue 13's two speed targets on this machine: the UNet's arithmetic against the best dense kernel.

    python -m eval bench --only ceiling --out data/bench/bench_ceiling.json     # then: python -m eval render

Two targets of issue 13 are about the same network doing the same arithmetic faster: training the tiny UNet at
N = 16 (batch 64) at >= 1.5x the steps/s of the bare diffusers loop, and a one-pass tiny student at N = 32,
B = 64 at >= 500 cell-actions per ms. Neither can be met by a faster *implementation* of the step when the step
already runs near the fastest dense float32 rate this CPU reaches. This stage measures that, in one process:

- **ceiling**: the best of three dense float32 kernels on one torch thread, each at its fastest repeat: torch's
  ``mm`` (MKL sgemm, 1024^3 and 2048^3) and a large 3 x 3 convolution (oneDNN, 64 -> 64 channels, 32 x 32, batch 16).
  GFLOP/s = multiply-adds x 2 / seconds. It is the best *measured* kernel, not the chip's nominal peak: a faster
  GEMM (or a convolution that does fewer multiplications, e.g. Winograd) could exist.
- **workloads**, each counted by ``torch.utils.flop_counter.FlopCounterMode`` (convolutions, their backward,
  matrix products; elementwise work such as GroupNorm and SiLU counts zero, so the count is a lower bound on the
  work and the speed-up bound below an upper bound):
  - ``train tiny N=16 B=64``: one step of ``diffusion.bench_train.bare_loop`` (forward, MSE, backward,
    clipping, AdamW, EMA), CPU seconds per step on one thread;
  - ``forward tiny N=32 B=64`` and ``forward cell N=32 B=64``: one network pass under ``torch.inference_mode``,
    what a one-pass student's ``act`` costs (``act`` adds about 5%: the student bench).
- per workload: achieved GFLOP/s (counted FLOPs / CPU seconds of the fastest repeat, against the ceiling's
  fastest repeat: the least noisy pair on a shared machine), its share of the ceiling, and
  ``bound = ceiling / achieved``: what an implementation of the same arithmetic at the ceiling's rate would gain
  per CPU-second. For the training target, 1.5 x that share above 1 means no faster implementation of the
  same step meets it; for the student target, ``needed_gflops`` = counted FLOPs per cell-action x 500 per ms,
  against the ceiling times the machine's cores.
- **threads**: the same training step on one thread and on all cores, back to back in each repeat (wall
  steps/s): what a user gains with ``diffusion train --threads <cores>`` when the cores are free. The automatic
  choice stays one thread on 2 cores (``datagen.threads``: on shared cores two threads were 3-70x slower), and a
  different thread count gives different bytes (the weight-gradient sums are split differently).
"""

from __future__ import annotations

import os
import time

import numpy as np
import torch

__all__ = ["run_ceiling", "run_bench", "dense_ceiling", "counted_flops", "TRAIN_TARGET", "CELL_ACTIONS_TARGET"]

TRAIN_TARGET = 1.5
"""Issue 13: tiny training at N = 16 at >= 1.5x today's steps/s."""
CELL_ACTIONS_TARGET = 500.0
"""Issue 13: a student at N = 32, B = 64 at >= 500 cell-actions per ms."""


def _seconds(fn, reps: int, clock=time.process_time) -> list[float]:
    fn()  # warm-up: first calls allocate and pick kernels
    out = []
    for _ in range(reps):
        t0 = clock()
        fn()
        out.append(clock() - t0)
    return out


def dense_ceiling(quick: bool = False) -> dict:
    """Best GFLOP/s (fastest repeat) of torch ``mm`` (MKL) at two sizes and a large 3x3 convolution (oneDNN)
    on the current thread count."""
    reps = 3 if quick else 7
    kernels = {}
    for n in ((256, 512) if quick else (1024, 2048)):
        a, b = torch.randn(n, n), torch.randn(n, n)
        kernels[f"mm {n}^3"] = 2 * n ** 3 / min(_seconds(lambda: a @ b, reps)) / 1e9
    conv = torch.nn.Conv2d(64, 64, 3, padding=1, bias=False)
    x = torch.randn(8 if quick else 16, 64, 32, 32)
    with torch.inference_mode():
        conv_s = min(_seconds(lambda: conv(x), reps))
    kernels["conv3x3 64->64 32x32"] = 2 * x.shape[0] * 64 * 32 * 32 * 64 * 9 / conv_s / 1e9
    best = max(kernels, key=kernels.get)
    return {"kernels_gflops": kernels, "best_kernel": best, "ceiling_gflops": kernels[best], "statistic": "fastest repeat"}


def counted_flops(fn) -> tuple[float, dict]:
    """FLOPs that ``fn()`` runs through convolutions and matrix products (``FlopCounterMode``), by operator."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    by_op = {str(k): float(v) for k, v in counter.get_flop_counts().get("Global", {}).items()}
    return float(counter.get_total_flops()), by_op


def _train_batch(N: int, M: int = 256) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.randn(M, 5, N, N, generator=g)


def _forward(preset: str, N: int, B: int):
    from .presets import make_unet

    torch.manual_seed(0)
    model = make_unet(preset, 5, N).eval()
    x = torch.randn(B, 5, N, N)
    t = torch.full((B,), 999)

    def run():
        with torch.inference_mode():
            model(x, t)
    return run


def run_ceiling(quick: bool = False) -> dict:
    """The stage's measurements (see the module docstring); quick: smaller sizes and fewer repeats."""
    from datagen.threads import available_cores, torch_threads

    from .bench_train import bare_loop

    cores = available_cores()
    train_N, fwd_N, B = (8, 16, 16) if quick else (16, 32, 64)
    steps = 3 if quick else 6
    reps = 2 if quick else 3
    data = _train_batch(train_N)
    rows = []
    with torch_threads(1):
        ceiling = dense_ceiling(quick)
        train_flops, train_ops = counted_flops(lambda: bare_loop("tiny", train_N, data, B, 1))
        cpu = []
        for _ in range(reps):
            cpu.extend(bare_loop("tiny", train_N, data, B, steps)[1][1:])
        rows.append({"workload": f"train tiny N={train_N} B={B}", "gflop": train_flops / 1e9,
                     "cpu_s": float(np.median(cpu)), "cpu_s_best": float(min(cpu)), "unit": "steps"})
        by_op = {rows[-1]["workload"]: train_ops}
        for preset in ("tiny", "cell"):
            run = _forward(preset, fwd_N, B)
            flops, ops = counted_flops(run)
            s = _seconds(run, 3 if quick else 7)
            rows.append({"workload": f"forward {preset} N={fwd_N} B={B}", "gflop": flops / 1e9,
                         "cpu_s": float(np.median(s)), "cpu_s_best": float(min(s)), "unit": "passes",
                         "cell_actions_per_ms": B * fwd_N * fwd_N / float(np.median(s)) / 1e3,
                         "needed_gflops": flops / (B * fwd_N * fwd_N) * CELL_ACTIONS_TARGET * 1e3 / 1e9})
            by_op[rows[-1]["workload"]] = ops
    for r in rows:  # fastest repeat against fastest repeat: the least noisy pair on a shared machine
        r["achieved_gflops"] = r["gflop"] / r["cpu_s_best"]
        r["share_of_ceiling"] = r["achieved_gflops"] / ceiling["ceiling_gflops"]
        r["bound"] = ceiling["ceiling_gflops"] / r["achieved_gflops"]
        if "needed_gflops" in r:
            r["needed_over_ceiling_all_cores"] = r["needed_gflops"] / (ceiling["ceiling_gflops"] * cores)
    wall = {1: [], cores: []}
    for _ in range(reps):  # back to back in each repeat, so both see the same load
        for n in wall:
            with torch_threads(n):
                wall[n].append(float(np.median(bare_loop("tiny", train_N, data, B, steps)[0][1:])))
    speedups = [one / many for one, many in zip(wall[1], wall[cores])]
    threads = {"cores": cores, "steps_per_s": {str(n): 1 / float(np.median(v)) for n, v in wall.items()},
               "speedup_all_cores": float(np.median(speedups)), "speedups": speedups}
    return {"ceiling": ceiling, "rows": rows, "flops_by_op": by_op, "threads": threads, "quick": quick, "batch_size": B,
            "steps": steps, "repeats": reps, "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None}


def run_bench(quick: bool = False) -> dict:
    """Stage ``ceiling`` of ``python -m eval bench`` (its one command line): :func:`run_ceiling`."""
    return run_ceiling(quick)
