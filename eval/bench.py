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

__all__ = ["STAGES", "machine_info", "run_all", "format_table", "render_bench_quick"]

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


def render_bench_quick(data: dict) -> str:
    """One line per stage of an ``eval bench --quick`` JSON: wall seconds and thread settings, and the total
    against the README's two-minute promise."""
    stages = data.get("stages", {})
    th = data.get("machine", {}).get("threads", {})
    env = [f"{k}={v}" for k, v in th.get("env", {}).items() if v]
    total = sum(float(s.get("wall_seconds", 0.0)) for s in stages.values())
    lines = ["| stage | wall s |", "|---|---|"]
    lines += [f"| {name} | {float(s.get('wall_seconds', 0.0)):.1f} |" for name, s in stages.items()]
    load = data.get("stages", {}).get("build", {}).get("load_average")
    lines += ["", f"`python -m eval bench{' --quick' if data.get('quick') else ''}` took {total:.0f} s in all "
                  f"({'within' if total <= 120 else 'over'} the 2-minute target) with "
                  + ((f"{', '.join(env) if env else 'no thread environment variable set'}, "
                      f"{th.get('available_cores', '?')} cores, torch's default {th.get('torch_default_threads', '?')} "
                      f"threads") if th else "thread settings not recorded (a JSON from before the bench recorded them)")
                  + (f", load average {load:.1f}" if load is not None else "") + "."]
    return "\n".join(lines)
