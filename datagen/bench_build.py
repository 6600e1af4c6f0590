"""Benchmark of the plant build as a newcomer meets it (issue 19): ``make_plant`` at N = 32 for every family
and topology, beside python-control's per-cell build, and the README's first datagen command end to end.

    python -m eval bench --only build [--quick] --out data/bench/bench_build.json

- ``make_plant_s``: median seconds of ``make_plant(topology, 32, family, rng=0)`` in this process, with the
  toolkit's own thread choice (``datagen.threads.one_blas_thread`` inside ``make_plant``).
- ``control_cells_s``: seconds of python-control's way, one ``control.c2d`` per cell
  (``datagen.cells.reference_cell_systems``, the same 1024 cells), in the process's default BLAS
  environment; the same for every topology, so it is measured once per family. ``--quick`` times 64 of
  the 1024 cells and scales by 16 (``control_extrapolated``).
- ``newcomer``: wall seconds of ``python -m datagen --topology diffusion --grid 32 --runs 128 --steps 100``
  in a subprocess with no thread environment variable (``OMP_NUM_THREADS`` etc. removed), interpreter
  start and imports included.

Targets: ``make_plant`` <= 0.3 s for every family and topology; the command <= 3 s on a quiet 2-core machine.
The result also records the thread settings of this process (``datagen.threads.thread_settings``).
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

__all__ = ["BUILD_TARGET_S", "COMMAND_TARGET_S", "NEWCOMER_ARGS", "run_bench", "render_bench_build"]

BUILD_TARGET_S = 0.3
"""Target seconds of one ``make_plant`` at N = 32."""

COMMAND_TARGET_S = 3.0
"""Target wall seconds of the newcomer's datagen command on a quiet 2-core machine."""

NEWCOMER_ARGS = ("--topology", "diffusion", "--grid", "32", "--runs", "128", "--steps", "100")
"""The README's first generation command at N = 32 (its output goes to a temporary folder)."""

_THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def _times(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _spread(values: list[float]) -> list[float]:
    """[min, median, max] of the repeats: a target is met only when all of them are inside it."""
    return [min(values), statistics.median(values), max(values)]


def _blas_pool_threads() -> int:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return 1
    return max([p.get("num_threads") or 1 for p in threadpool_info() if p.get("user_api") == "blas"] or [1])


def run_bench(quick: bool = False) -> dict:
    """Returns ``{"rows": [...], "newcomer": {...}, "threads": {...}, "notes": [...]}`` for ``eval.bench``."""
    from .cells import reference_cell_systems
    from .plant import make_plant
    from .threads import thread_settings
    from .topology import TOPOLOGIES

    import control  # noqa: F401  (imported before timing: a one-off cost of every process)

    N, repeats = 32, (1 if quick else 5)
    FAMILIES = ("first-order", "gain", "second-order")  # the fixed families (``random`` has its own builder)
    K = N * N
    ref_cells = K // 16 if quick else K  # a square number of cells (the gain family needs one)
    control_s = {}
    for family in FAMILIES:
        t0 = time.perf_counter()
        reference_cell_systems(family, ref_cells, 0.1, np.random.default_rng(0))
        control_s[family] = (time.perf_counter() - t0) * K / ref_cells
    blas = _blas_pool_threads()
    rows, default_rows = [], []
    for family in FAMILIES:
        for topology in TOPOLOGIES:
            make_plant(topology, N, family, rng=0)  # warm caches (scipy imports) once per combination
            runs = _times(lambda: make_plant(topology, N, family, rng=0), repeats)
            plant = make_plant(topology, N, family, rng=0)
            rows.append({"family": family, "topology": topology, "N": N, "make_plant_s": statistics.median(runs),
                         "make_plant_s_spread": _spread(runs), "make_plant_s_runs": runs,
                         "stability": plant.stability,
                         "control_cells_s": None if topology == "mimo" else control_s[family],
                         "control_extrapolated": ref_cells != K, "target_met": max(runs) <= BUILD_TARGET_S})
            if blas > 1:  # what the build cost before the toolkit chose one BLAS thread (issue 19's default)
                raw = _times(lambda: make_plant.__wrapped__(topology, N, family, rng=0), repeats)
                default_rows.append({"family": family, "topology": topology, "N": N, "blas_threads": blas,
                                     "thread_choice": "BLAS default", "make_plant_s": statistics.median(raw),
                                     "make_plant_s_spread": _spread(raw)})
    env = {k: v for k, v in os.environ.items() if k not in _THREAD_VARS}
    walls, codes = [], []
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        for i in range(max(3, repeats) if not quick else 1):  # a fresh output each time: nothing is kept
            cmd = [sys.executable, "-m", "datagen", *NEWCOMER_ARGS, "--out", os.path.join(tmp, f"d{i}.h5"),
                   "--no-progress"]
            t0 = time.perf_counter()
            res = subprocess.run(cmd, env=env, capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            codes.append(res.returncode)
    newcomer = {"command": "python -m datagen " + " ".join(NEWCOMER_ARGS), "seconds": statistics.median(walls),
                "seconds_spread": _spread(walls), "seconds_runs": walls, "returncode": max(codes),
                "target_s": COMMAND_TARGET_S, "thread_env": "none set",
                "target_met": max(codes) == 0 and max(walls) <= COMMAND_TARGET_S}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    worst = max(rows, key=lambda r: r["make_plant_s_spread"][2])
    notes = [f"make_plant at N={N}: at most {worst['make_plant_s_spread'][2]:.3f} s over {repeats} repeats "
             f"({worst['topology']} {worst['family']}); target <= {BUILD_TARGET_S} s "
             f"{'met' if all(r['target_met'] for r in rows) else 'not met'}",
             f"{newcomer['command']}: {newcomer['seconds']:.2f} s end to end, median of {len(walls)} (max "
             f"{max(walls):.2f} s; target <= {COMMAND_TARGET_S:.0f} s on a quiet machine)",
             f"1-min load average at the end {load:.1f} on {os.cpu_count()} CPUs" if load is not None else ""]
    from .provenance import git_commit, package_versions

    return {"N": N, "repeats": repeats, "rows": rows, "default_rows": default_rows, "newcomer": newcomer,
            "threads": thread_settings(), "load_average": load, "git_commit": git_commit(),
            "versions": package_versions(), "seed": 0,
            "config": {"N": N, "families": list(FAMILIES), "topologies": list(TOPOLOGIES), "repeats": repeats,
                       "reference_cells": ref_cells, "newcomer_args": list(NEWCOMER_ARGS)},
            "notes": [n for n in notes if n]}


def _verdict(values, target: float) -> str:
    """``met`` when every repeat is within ``target``, else ``not met``."""
    return "met" if max(values) <= target else "not met"


def render_bench_build(data: dict) -> str:
    """Markdown table of a ``build`` stage result (``eval bench --only build`` JSON, or its ``stages.build``):
    median (min–max) per cell and the verdicts, computed from the repeats in the JSON."""
    top = data
    data = data.get("stages", {}).get("build", data)
    rows = data["rows"]
    default = {(r["family"], r["topology"]): r for r in data.get("default_rows", [])}
    lines = ["| family | topology | `make_plant` s | decided by | python-control per-cell build s | speed-up |"
             + (" default BLAS pool s |" if default else ""),
             "|---|---|---|---|---|---|" + ("---|" if default else "")]

    def cell(r):
        sp = r.get("make_plant_s_spread")
        return f"{r['make_plant_s']:.3f}" + (f" ({sp[0]:.3f}–{sp[2]:.3f})" if sp and len(set(sp)) > 1 else "")

    for r in rows:
        ref = r.get("control_cells_s")
        ref_txt = "n/a: one MIMO system" if ref is None else f"{ref:.2f}" + (" (from 1/16 of the cells)"
                                                                          if r.get("control_extrapolated") else "")
        speed = "n/a" if ref is None else f"{ref / r['make_plant_s']:.0f}×"
        how = r.get("stability", "")
        how = ("certified bound" if "certified" in how else "exact radius") if how else "–"
        d = default.get((r["family"], r["topology"]))
        lines.append(f"| `{r['family']}` | {r['topology']} | {cell(r)} | {how} | {ref_txt} | {speed} |"
                     + (f" {cell(d)} |" if default else ""))
    worst = [max(r.get("make_plant_s_spread") or [r["make_plant_s"]]) for r in rows]
    met = sum(w <= BUILD_TARGET_S for w in worst)
    nc = data["newcomer"]
    ncv = nc.get("seconds_spread") or [nc["seconds"]]
    env = data.get("threads", {}).get("env", {})
    set_vars = [f"{k}={v}" for k, v in env.items() if v]
    commit = data.get("git_commit") or top.get("git_commit")
    nc_runs = len(nc.get("seconds_runs") or [nc["seconds"]])
    lines += ["", f"`make_plant` at N = {data['N']} ≤ {BUILD_TARGET_S} s in every repeat in {met} of {len(rows)} "
                  f"family × topology cells ({data['repeats']} repeats; slowest {max(worst):.3f} s): target "
                  f"{_verdict(worst, BUILD_TARGET_S)}. "
                  f"`{nc['command']}` took {nc['seconds']:.2f} s end to end"
                  + (f" (median of {nc_runs}, max {max(ncv):.2f} s)" if nc_runs > 1 else "")
                  + f" with no thread variable set: target ≤ {nc['target_s']:.0f} s "
                  f"{_verdict(ncv, nc['target_s']) if nc.get('returncode', 0) == 0 else 'not met (it failed)'}. "
                  f"Measured with {', '.join(set_vars) if set_vars else 'no thread environment variable set'}, "
                  f"{data.get('threads', {}).get('available_cores', '?')} cores, load average "
                  f"{data.get('load_average') or 0:.1f}, commit "
                  + (f"`{commit[:10]}`" if commit else "not recorded") + "."]
    return "\n".join(lines)
