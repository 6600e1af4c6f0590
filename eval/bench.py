"""``python -m eval bench``: every benchmark of DESIGN §7 in one process run, JSON plus a printed table.

Each stage owns its benchmark (``datagen.bench_build``, ``datagen.bench``, ``diffusion.bench_train``,
``diffusion.bench_control``, ``eval.bench_closedloop``) and returns a dict whose ``rows`` is a list of flat
dicts; this module runs them, records the machine and its thread settings (environment variables, cores,
torch and BLAS pools: ``machine.threads``), and prints one table per stage. Every stage runs with the
toolkit's own thread choices (``datagen.threads``), as a user gets them with no environment variable set;
rows with ``threads: "default"`` give the same work in torch's default thread count where that differs. Every stage measures its reference (python-control, a bare diffusers loop) in
the same run, so the ratios are comparable even on a noisy machine.
"""

from __future__ import annotations

import importlib
import json
import os
import platform
import time
from pathlib import Path

from datagen.schema import InputError, atomic_path, package_versions

__all__ = ["STAGES", "machine_info", "run_all", "format_table"]

STAGES = {
    "build": "datagen.bench_build",
    "datagen": "datagen.bench",
    "train": "diffusion.bench_train",
    "control": "diffusion.bench_control",
    "closedloop": "eval.bench_closedloop",
}
"""Benchmark stage name -> module with ``run_bench(quick: bool) -> dict``."""


def machine_info() -> dict:
    """Where the numbers were measured: CPU, cores, torch device that accelerate would pick."""
    from datagen.threads import thread_settings

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_count": os.cpu_count(), "versions": package_versions(), "threads": thread_settings()}
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["cuda"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
        from accelerate import Accelerator

        info["accelerate_device"] = str(Accelerator().device)
    except Exception as exc:  # an absent GPU stack must not stop a CPU benchmark
        info["device_error"] = str(exc)
    return info


def format_table(rows: list[dict]) -> str:
    """A plain-text table of flat dicts (union of their keys as columns, in first-seen order)."""
    if not rows:
        return "(no rows)"
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    width = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, width)), "  ".join("-" * w for w in width)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(row, width)) for row in cells]
    return "\n".join(lines)


def run_all(stages: list[str], quick: bool, out: str | os.PathLike | None = None) -> dict:
    """Run the named stages' benchmarks; write JSON to ``out`` (atomically) when given."""
    unknown = [s for s in stages if s not in STAGES]
    if unknown:
        raise InputError(f"unknown benchmark stage {unknown[0]!r}; stages are {','.join(STAGES)}")
    tmp = atomic_path(out) if out else None  # fail on a bad folder before minutes of measuring
    result = {"quick": quick, "machine": machine_info(), "stages": {}}
    for stage in stages:
        t0 = time.perf_counter()
        mod = importlib.import_module(STAGES[stage])
        res = mod.run_bench(quick=quick)
        res["wall_seconds"] = time.perf_counter() - t0
        result["stages"][stage] = res
        print(f"\n== {stage} ({res['wall_seconds']:.1f} s) ==")
        print(format_table(res.get("rows", [])))
        for key, val in res.items():  # further tables of a stage (e.g. default-environment rows)
            if key != "rows" and isinstance(val, list) and val and all(isinstance(v, dict) for v in val):
                print(f"-- {key} --\n{format_table(val)}")
        for note in res.get("notes", []):
            print(f"note: {note}")
    if out:
        Path(tmp).write_text(json.dumps(result, indent=1))
        os.replace(tmp, out)
    return result
