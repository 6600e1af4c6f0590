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


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run_bench(quick: bool = False) -> dict:
    """Returns ``{"rows": [...], "newcomer": {...}, "threads": {...}, "notes": [...]}`` for ``eval.bench``."""
    from .cells import reference_cell_systems
    from .plant import make_plant
    from .threads import thread_settings
    from .topology import TOPOLOGIES

    import control  # noqa: F401  (imported before timing: a one-off cost of every process)

    N, repeats = 32, (1 if quick else 3)
    FAMILIES = ("first-order", "gain", "second-order")  # the fixed families (``random`` has its own builder)
    K = N * N
    ref_cells = K // 16 if quick else K  # a square number of cells (the gain family needs one)
    control_s = {}
    for family in FAMILIES:
        t0 = time.perf_counter()
        reference_cell_systems(family, ref_cells, 0.1, np.random.default_rng(0))
        control_s[family] = (time.perf_counter() - t0) * K / ref_cells
    rows = []
    for family in FAMILIES:
        for topology in TOPOLOGIES:
            make_plant(topology, N, family, rng=0)  # warm caches (scipy imports) once per combination
            s = _median_time(lambda: make_plant(topology, N, family, rng=0), repeats)
            rows.append({"family": family, "topology": topology, "N": N, "make_plant_s": s,
                         "control_cells_s": None if topology == "mimo" else control_s[family],
                         "control_extrapolated": ref_cells != K, "target_met": s <= BUILD_TARGET_S})
    env = {k: v for k, v in os.environ.items() if k not in _THREAD_VARS}
    with tempfile.TemporaryDirectory(prefix="bench-build-") as tmp:
        cmd = [sys.executable, "-m", "datagen", *NEWCOMER_ARGS, "--out", os.path.join(tmp, "d.h5"), "--no-progress"]
        t0 = time.perf_counter()
        res = subprocess.run(cmd, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
    newcomer = {"command": "python -m datagen " + " ".join(NEWCOMER_ARGS), "seconds": wall,
                "returncode": res.returncode, "target_s": COMMAND_TARGET_S, "thread_env": "none set"}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    worst = max(rows, key=lambda r: r["make_plant_s"])
    notes = [f"make_plant at N={N}: at most {worst['make_plant_s']:.3f} s ({worst['topology']} {worst['family']}); "
             f"target <= {BUILD_TARGET_S} s {'met' if worst['make_plant_s'] <= BUILD_TARGET_S else 'missed'}",
             f"{newcomer['command']}: {wall:.2f} s end to end (target <= {COMMAND_TARGET_S:.0f} s on a quiet machine)",
             f"1-min load average at the end {load:.1f} on {os.cpu_count()} CPUs" if load is not None else ""]
    return {"N": N, "repeats": repeats, "rows": rows, "newcomer": newcomer, "threads": thread_settings(),
            "load_average": load, "notes": [n for n in notes if n]}


def render_bench_build(data: dict) -> str:
    """Markdown table of a ``build`` stage result (``eval bench --only build`` JSON, or its ``stages.build``)."""
    data = data.get("stages", {}).get("build", data)
    rows = data["rows"]
    lines = ["| family | topology | `make_plant` s | python-control per-cell build s | speed-up |",
             "|---|---|---|---|---|"]
    for r in rows:
        ref = r.get("control_cells_s")
        ref_txt = "n/a: one MIMO system" if ref is None else f"{ref:.2f}" + (" (from 1/16 of the cells)"
                                                                          if r.get("control_extrapolated") else "")
        speed = "n/a" if ref is None else f"{ref / r['make_plant_s']:.0f}×"
        lines.append(f"| `{r['family']}` | {r['topology']} | {r['make_plant_s']:.3f} | {ref_txt} | {speed} |")
    met = sum(r["make_plant_s"] <= BUILD_TARGET_S for r in rows)
    nc = data["newcomer"]
    env = data.get("threads", {}).get("env", {})
    set_vars = [f"{k}={v}" for k, v in env.items() if v]
    lines += ["", f"`make_plant` at N = {data['N']} is within {BUILD_TARGET_S} s in {met} of {len(rows)} "
                  f"family × topology cells (median of {data['repeats']}); "
                  f"`{nc['command']}` took {nc['seconds']:.2f} s end to end with no thread variable set "
                  f"(target {nc['target_s']:.0f} s). Measured with "
                  f"{', '.join(set_vars) if set_vars else 'no thread environment variable set'}, "
                  f"{data.get('threads', {}).get('available_cores', '?')} cores, load average "
                  f"{data.get('load_average') or 0:.1f}."]
    return "\n".join(lines)
