"""Benchmark of stage 1 (DESIGN §7, issue 2): plant build, windows/s to HDF5, ratio to python-control.

Run::

    python -m datagen.bench            # full: N = 32, T = 100, R = 1,000 per timing, 10,000-run memory check
    python -m datagen.bench --quick    # under 40 s: fewer runs and repeats
    python -m datagen.bench --out bench.json

Per topology (``first-order`` cells, N = 32, T = 100) it measures, in this one process:

- ``build_s``: seconds of ``make_plant`` (python-control imported beforehand; the import is timed once).
- ``wps_none`` / ``wps_lzf``: windows/s of ``generate`` (simulation + HDF5 writing, plant build included)
  into an uncompressed / lzf file, one worker; ``wps_2w``: two worker processes (full mode only).
- ``sim_wps``: windows/s of the batched simulator alone (one shard, no file).
- ``ref_wps``: windows/s of python-control's ``forced_response`` on the same plant, one run of T steps at a
  time. Built with ``interconnect`` (``Plant.to_control``) this plant takes minutes at N = 32, so the
  reference system is ``control.ss`` of the same dense ``Abar, Bbar, Cbar`` (the same matrices: its
  outputs are checked against ours, ``ref_max_rel_err``); ``interconnect`` itself is timed at smaller N.
- ``ratio`` = ``wps_none / ref_wps`` (end to end, file included) and ``sim_ratio`` = ``sim_wps / ref_wps``.

Then the peak resident memory of a streaming generation run in a subprocess (R = 10,000 at N = 32 in full
mode). Every timing is the median of its repeats. The machine is shared: compare ratios, not seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .schema import atomic_path

__all__ = ["TOPOLOGIES", "run_bench", "format_table", "main"]

TOPOLOGIES = ("mimo", "independent", "diffusion", "random")


def _times(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _median_time(fn, repeats: int) -> float:
    return statistics.median(_times(fn, repeats))


def _spread(values) -> list[float] | None:
    """[min, median, max] of the repeats (what the README's performance table shows)."""
    v = [float(x) for x in values]
    return [min(v), statistics.median(v), max(v)] if v else None


_CHILD = (
    "import sys\n"
    "from datagen.__main__ import main\n"
    "rc = main(sys.argv[1:])\n"
    "# VmHWM: peak resident set of this process since exec (getrusage of a child would also count the\n"
    "# parent's pages the child shared between fork and exec)\n"
    "hwm = [l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')]\n"
    "print('VMHWM_KIB', hwm[0] if hwm else -1)\n"
    "sys.exit(rc)\n"
)


def _peak_memory(folder: str, runs: int, N: int, T: int) -> dict:
    """Peak RSS (MiB) of a ``python -m datagen`` generation streaming ``runs`` runs, measured in the child."""
    out = os.path.join(folder, "mem.h5")
    args = ["--topology", "diffusion", "--grid", str(N), "--runs", str(runs), "--steps", str(T), "--seed", "0",
            "--out", out, "--no-progress"]
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    kib = [int(line.split()[1]) for line in res.stdout.splitlines() if line.startswith("VMHWM_KIB")]
    if not kib or kib[0] < 0:  # not Linux: fall back to getrusage of children (an upper bound)
        kib = [resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss]
    size = os.path.getsize(out) if os.path.exists(out) else 0
    if os.path.exists(out):
        os.remove(out)
    return {"runs": runs, "N": N, "T": T, "returncode": res.returncode, "peak_rss_mib": kib[0] / 1024,
            "seconds": seconds, "file_gib": size / 2**30, "windows_per_s": runs * (T - 1) / seconds,
            "command": "python -m datagen " + " ".join(args).replace(out, "<tmp>/mem.h5")}


def run_bench(quick: bool = False) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "interconnect": [...], "memory": {...}, "notes": [...]}``."""
    from .generate import GenerateConfig, generate
    from .plant import make_plant
    from .policies import random_actions, rollout
    from .shards import _cached_plant

    N, T = 32, 100
    runs = 40 if quick else 1000
    repeats = 1 if quick else 3
    t0 = time.perf_counter()
    import control  # timed once: it is a one-off cost of every process that builds plants

    import_s = time.perf_counter() - t0
    rows = []
    with tempfile.TemporaryDirectory(prefix="datagen-bench-") as folder:
        for topology in TOPOLOGIES:
            build_runs = _times(lambda: make_plant(topology, N, rng=0), repeats)
            build_s = statistics.median(build_runs)
            plant = make_plant(topology, N, rng=0)

            def gen(compression: str, workers: int = 1) -> float:
                _cached_plant.cache_clear()  # every timing builds its plant again
                cfg = GenerateConfig(topology=topology, grid=N, runs=runs, steps=T, seed=0, workers=workers,
                                     out=os.path.join(folder, f"{topology}.h5"), compression=compression,
                                     overwrite=True)
                wps = generate(cfg)["windows_per_s"]
                os.remove(cfg.out)
                return wps

            none_runs = [gen("none") for _ in range(repeats)]
            lzf_runs = [gen("lzf") for _ in range(repeats)]
            w2_runs = [] if quick else [gen("none", 2) for _ in range(repeats)]
            wps_none, wps_lzf = statistics.median(none_runs), statistics.median(lzf_runs)
            wps_2w = statistics.median(w2_runs) if w2_runs else None
            rng = np.random.default_rng(0)
            B = 64
            x0 = plant.reset(B, rng)
            acts = np.stack([random_actions(rng, T, N) for _ in range(B)])
            sim_s = _median_time(lambda: rollout(plant, x0, T, actions=acts, dtype=np.float32), repeats + 1)
            ref = control.ss(plant.Abar.toarray(), plant.Bbar.toarray(), plant.Cbar.toarray(),
                             np.zeros((N * N, N * N)), plant.dt)
            timepts = np.arange(T + 1) * plant.dt
            u = np.concatenate([acts[0].reshape(T, -1), np.zeros((1, N * N))]).T.astype(float)
            ref_s = _median_time(lambda: control.forced_response(ref, timepts, u, x0[0]), repeats + 1)
            ref_out = control.forced_response(ref, timepts, u, x0[0]).outputs.T
            ours, _ = rollout(plant, x0[:1], T, actions=acts[:1])
            err = float(np.abs(ours.reshape(T + 1, -1) - ref_out).max() / np.abs(ref_out).max())
            ref_wps = (T - 1) / ref_s
            sim_wps = B * (T - 1) / sim_s
            rows.append({"topology": topology, "n_x": plant.n_x, "build_s": build_s, "wps_none": wps_none,
                         "wps_lzf": wps_lzf, "wps_2w": wps_2w, "sim_wps": sim_wps, "ref_wps": ref_wps,
                         "ratio": wps_none / ref_wps, "sim_ratio": sim_wps / ref_wps, "ref_max_rel_err": err,
                         # [min, median, max] over the repeats: a target is met only when all of it is
                         "build_s_spread": _spread(build_runs), "wps_none_spread": _spread(none_runs),
                         "wps_lzf_spread": _spread(lzf_runs), "wps_2w_spread": _spread(w2_runs)})
            print(f"{topology}: build {build_s:.2f} s, {wps_none:,.0f} windows/s, ratio {wps_none / ref_wps:.0f}x",
                  file=sys.stderr, flush=True)
        inter = []
        for n_ic in ((8,) if quick else (8, 16)):
            p = make_plant("diffusion", n_ic, rng=0)
            inter.append({"N": n_ic, "subsystems": p.K, "interconnect_s": _median_time(p.to_control, 1)})
        memory = _peak_memory(folder, 100 if quick else 10_000, N, T)
    notes = [
        f"python-control import: {import_s:.2f} s (once per process; not in build_s).",
        "ref: control.forced_response on control.ss(dense Abar, Bbar, Cbar) of the same plant, one run at a "
        "time; Plant.to_control() (interconnect) takes too long at N=32, see 'interconnect'.",
        f"wps_*: generate() with {runs} runs x {T} steps, plant build and HDF5 writing included; "
        f"median of {repeats}.",
        f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores.",
    ]
    return {"N": N, "T": T, "runs": runs, "repeats": repeats, "rows": rows, "interconnect": inter,
            "memory": memory, "notes": notes}


def format_table(rows: list[dict]) -> str:
    """Plain-text table of flat dicts (columns in first-seen key order)."""
    cols: list[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        return "" if v is None else str(v)

    cells = [[fmt(r.get(c)) for c in cols] for r in rows]
    width = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(cols)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(cols, width)), "  ".join("-" * w for w in width)]
    return "\n".join(lines + ["  ".join(v.ljust(w) for v, w in zip(row, width)) for row in cells])


def main(argv: list[str] | None = None) -> int:
    """``python -m datagen.bench [--quick] [--out JSON]``."""
    ap = argparse.ArgumentParser(prog="python -m datagen.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and repeats (under 40 s)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args(argv)
    tmp = atomic_path(args.out) if args.out else None  # a bad folder fails before minutes of measuring
    t0 = time.perf_counter()
    res = run_bench(quick=args.quick)
    res["wall_seconds"] = time.perf_counter() - t0
    print("\n" + format_table(res["rows"]))
    print("\n" + format_table(res["interconnect"]))
    print("\n" + format_table([res["memory"]]))
    for note in res["notes"]:
        print("- " + note)
    print(f"({res['wall_seconds']:.1f} s)")
    if tmp is not None:
        tmp.write_text(json.dumps(res, indent=2))
        os.replace(tmp, Path(args.out))
    return 0


if __name__ == "__main__":
    from .cli_errors import run_cli

    sys.exit(run_cli(main))
