"""Benchmark of stage 1 (DESIGN §7, issues 2 and 15): plant build, windows/s end to end, scale-out, ratio to
python-control.

Run::

    python -m datagen.bench --out data/bench/datagen_scale.json   # full: N = 32, T = 100, R = 600 per timing
    python -m datagen.bench --quick                               # fewer runs, one repeat, no dask
    python -m eval render                                         # README table: datagen.bench_render

Per topology (``first-order`` cells, N = 32, T = 100) it measures, in this one process run:

- ``build_s``: seconds of ``make_plant`` (python-control imported beforehand; the import is timed once).
- ``scale`` rows: windows/s of ``generate`` end to end (plant build, simulation, shard files and the root
  of schema 2) for one worker (in process), a process pool of two, and a running two-worker dask
  ``LocalCluster`` (``--scheduler``; full mode only), each uncompressed and lzf; the CPU seconds of every
  process involved (``cpu_s``); the variants interleaved, so a change of load hits all alike. Every
  variant's arrays are hashed: ``same_arrays`` says they are identical.
- ``sim_wps``: windows/s of the batched simulator alone (one shard, no file).
- ``ref_wps``: windows/s of python-control's ``forced_response`` on the same plant, one run of T steps at a
  time. Built with ``interconnect`` (``Plant.to_control``) this plant takes minutes at N = 32, so the
  reference system is ``control.ss`` of the same dense ``Abar, Bbar, Cbar`` (the same matrices: its
  outputs are checked against ours, ``ref_max_rel_err``); ``interconnect`` itself is timed at smaller N.
- ``ratio`` = ``wps_none / ref_wps`` (one worker, end to end), ``ratio_2w``, ``ratio_dask``, and
  ``sim_ratio`` = ``sim_wps / ref_wps``; ``speedup_2w`` = two workers / one worker.

Then peak resident memory: of a one-process generation of 1,000 runs (``memory``), and of the main process
and the largest pool worker of two-worker generations of two sizes (``worker_memory``: a worker holds one
shard, so its peak does not grow with R). Every timing is the median of its repeats. The machine is
shared: compare ratios measured in the same run, not seconds, and read the load average.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .bench_render import render_datagen_scale
from .outputs import atomic_path
from .plaintext import format_table
from .provenance import git_commit

__all__ = ["TOPOLOGIES", "SCALE", "run_bench", "main"]

TOPOLOGIES = ("mimo", "independent", "diffusion", "random")


def _times(fn, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _spread(values) -> list[float] | None:
    """[min, median, max] of the repeats (what the README's performance table shows)."""
    v = [float(x) for x in values if x is not None]
    return [min(v), statistics.median(v), max(v)] if v else None


def _blas_pool_threads() -> int:
    """Threads of this process's BLAS pool (what a product gets without ``one_blas_thread``)."""
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return 1
    return max([p.get("num_threads") or 1 for p in threadpool_info() if p.get("user_api") == "blas"] or [1])


def _median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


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
            "--out", out, "--no-progress", "--overwrite"]
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", _CHILD, *args], capture_output=True, text=True)
    seconds = time.perf_counter() - t0
    kib = [int(line.split()[1]) for line in res.stdout.splitlines() if line.startswith("VMHWM_KIB")]
    if not kib or kib[0] < 0:  # not Linux: fall back to getrusage of children (an upper bound)
        kib = [resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss]
    size = sum(p.stat().st_size for p in Path(out + ".shards").glob("*.h5")) if os.path.exists(out) else 0
    shutil.rmtree(out + ".shards", ignore_errors=True)
    if os.path.exists(out):
        size += os.path.getsize(out)
        os.remove(out)
    return {"runs": runs, "N": N, "T": T, "returncode": res.returncode, "peak_rss_mib": kib[0] / 1024,
            "seconds": seconds, "file_gib": size / 2**30, "windows_per_s": runs * (T - 1) / seconds,
            "command": "python -m datagen " + " ".join(args).replace(out, "<tmp>/mem.h5")}


SCALE = (("process", 1), ("process", 2), ("dask", 2))
"""(executor, workers) of the scale-out timings; ``dask`` is a running 2-worker LocalCluster (``--scheduler``)."""


def _array_digest(path: str) -> str:
    """sha256 over the per-run arrays of a dataset (root or single file)."""
    import hashlib

    import h5py

    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        for name in ("states", "actions", "setpoints", "x0", "run_plant"):
            if name in f:
                ds = f[name]
                for i in range(0, ds.shape[0], 64):
                    h.update(np.ascontiguousarray(ds[i:i + 64]).tobytes())
    return h.hexdigest()


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _worker_cpu(client) -> float:
    return sum(client.run(time.process_time).values()) if client is not None else 0.0


def _scale_timing(topology: str, N: int, T: int, runs: int, folder: str, executor: str, workers: int,
                  compression: str, client) -> dict:
    """One end-to-end generation (plant build, simulation, shard and root writing): windows/s, CPU seconds
    of every process involved, and the digest of its arrays."""
    from .generate import GenerateConfig, generate
    from .shards import _cached_plant

    out = os.path.join(folder, f"{topology}.h5")
    shutil.rmtree(out + ".shards", ignore_errors=True)  # every timing computes every shard
    _cached_plant.cache_clear()  # every timing builds its plant again, here and on the dask workers
    if client is not None:
        client.run(_cached_plant.cache_clear)
    cfg = GenerateConfig(topology=topology, grid=N, runs=runs, steps=T, seed=0, workers=workers, out=out,
                         compression=compression, executor=executor, overwrite=True,
                         scheduler=client.scheduler.address if client is not None else None)
    c0, k0, w0 = time.process_time(), _children_cpu(), _worker_cpu(client)
    summary = generate(cfg)
    main = time.process_time() - c0
    workers_cpu = _children_cpu() - k0 + _worker_cpu(client) - w0
    return {"wps": summary["windows_per_s"], "seconds": summary["seconds"], "cpu_s": main + workers_cpu,
            "cpu_main_s": main, "cpu_workers_s": workers_cpu, "shards": summary["shards"],
            "digest": _array_digest(out), "load": os.getloadavg()[0]}


def _worker_memory(folder: str, N: int, T: int, sizes: tuple[int, ...]) -> list[dict]:
    """Peak resident memory of the main process and of the largest pool worker of a 2-worker generation,
    for several R: bounded by one shard, it does not grow with R."""
    child = (
        "import resource, sys\n"
        "from datagen.__main__ import main\n"
        "rc = main(sys.argv[1:])\n"
        "hwm = [l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')]\n"
        "print('MAIN_KIB', hwm[0] if hwm else -1)\n"
        "print('WORKER_KIB', resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)\n"
        "sys.exit(rc)\n")
    rows = []
    for runs in sizes:
        out = os.path.join(folder, "mem.h5")
        args = ["--topology", "diffusion", "--grid", str(N), "--runs", str(runs), "--steps", str(T), "--seed", "0",
                "--workers", "2", "--out", out, "--no-progress", "--overwrite"]
        res = subprocess.run([sys.executable, "-c", child, *args], capture_output=True, text=True)
        vals = {line.split()[0]: int(line.split()[1]) for line in res.stdout.splitlines()
                if line.startswith(("MAIN_KIB", "WORKER_KIB"))}
        shutil.rmtree(out + ".shards", ignore_errors=True)
        if os.path.exists(out):
            os.remove(out)
        from .generate import GenerateConfig, shard_size

        rows.append({"runs": runs, "workers": 2, "shard_runs": shard_size(GenerateConfig(grid=N, steps=T)),
                     "returncode": res.returncode, "main_peak_mib": vals.get("MAIN_KIB", -1) / 1024,
                     "worker_peak_mib": vals.get("WORKER_KIB", -1) / 1024})
    return rows


def run_bench(quick: bool = False, repeats: int | None = None) -> dict:
    """Run the benchmark; returns ``{"rows": [...], "scale": [...], "interconnect": [...], "memory": {...},
    "worker_memory": [...], "notes": [...]}``."""
    from .plant import make_plant
    from .policies import random_actions, rollout

    N, T = 32, 100
    runs = 40 if quick else 600
    repeats = repeats or (1 if quick else 2)
    t0 = time.perf_counter()
    import control  # timed once: it is a one-off cost of every process that builds plants

    import_s = time.perf_counter() - t0
    rows, scale = [], []
    client = cluster = None
    if not quick:  # a running cluster, as on a real one: its start is not part of a generation
        from dask.distributed import Client, LocalCluster

        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
        client.run(lambda: __import__("datagen.generate"))  # workers import the package once, before any timing
    try:
        with tempfile.TemporaryDirectory(prefix="datagen-bench-") as folder:
            for topology in TOPOLOGIES:
                build_runs = _times(lambda: make_plant(topology, N, rng=0), repeats)
                build_s = statistics.median(build_runs)
                plant = make_plant(topology, N, rng=0)
                timings: dict[tuple, list[dict]] = {}
                for _ in range(repeats):  # interleaved, so a change of load hits every variant alike
                    for compression in ("none", "lzf"):
                        for executor, workers in SCALE:
                            if executor == "dask" and client is None:
                                continue
                            t = _scale_timing(topology, N, T, runs, folder, executor, workers, compression,
                                              client if executor == "dask" else None)
                            timings.setdefault((executor, workers, compression), []).append(t)
                digests = {t["digest"] for ts in timings.values() for t in ts}
                for (executor, workers, compression), ts in timings.items():
                    scale.append({"topology": topology, "executor": executor, "workers": workers,
                                  "compression": compression, "runs": runs,
                                  "wps": statistics.median(t["wps"] for t in ts),
                                  "cpu_s": statistics.median(t["cpu_s"] for t in ts),
                                  "cpu_main_s": statistics.median(t["cpu_main_s"] for t in ts),
                                  "cpu_workers_s": statistics.median(t["cpu_workers_s"] for t in ts),
                                  "shards": ts[0]["shards"],
                                  "load": statistics.median(t["load"] for t in ts)})

                def wps(executor, workers, compression):
                    ts = timings.get((executor, workers, compression))
                    return statistics.median(t["wps"] for t in ts) if ts else None

                rng = np.random.default_rng(0)
                B = 64
                x0 = plant.reset(B, rng)
                acts = np.stack([random_actions(rng, T, N) for _ in range(B)])
                from .threads import one_blas_thread

                with one_blas_thread():  # as generate() runs it (datagen.shards.simulate_shard)
                    sim_s = _median_time(lambda: rollout(plant, x0, T, actions=acts, dtype=np.float32), repeats + 1)
                blas = _blas_pool_threads()  # a user's default pool, where the toolkit's choice differs from it
                sim_default_s = (_median_time(lambda: rollout(plant, x0, T, actions=acts, dtype=np.float32),
                                              repeats + 1) if blas > 1 else None)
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
                w1, w2, wd = wps("process", 1, "none"), wps("process", 2, "none"), wps("dask", 2, "none")
                # on an idle 2-core machine the wall time of two workers is about the main process's CPU time plus
                # that of the busier worker (ceil(S/2) of S shards); here other sessions take most of the cores
                t1, t2 = timings[("process", 1, "none")], timings[("process", 2, "none")]
                S = t2[0]["shards"]
                busy = statistics.median(t["cpu_main_s"] + t["cpu_workers_s"] * ((S + 1) // 2) / S for t in t2)
                projected = statistics.median(t["cpu_s"] for t in t1) / busy
                rows.append({"topology": topology, "n_x": plant.n_x, "build_s": build_s, "wps_none": w1,
                             "wps_lzf": wps("process", 1, "lzf"), "wps_2w": w2, "wps_2w_lzf": wps("process", 2, "lzf"),
                             "wps_dask": wd, "wps_dask_lzf": wps("dask", 2, "lzf"), "speedup_2w": w2 / w1,
                             "projected_speedup_2w": projected,
                             "sim_wps": sim_wps,
                             "sim_wps_default_blas": None if sim_default_s is None else B * (T - 1) / sim_default_s,
                             "default_blas_threads": blas, "ref_wps": ref_wps, "ratio": w1 / ref_wps, "ratio_2w": w2 / ref_wps,
                             "ratio_dask": None if wd is None else wd / ref_wps, "sim_ratio": sim_wps / ref_wps,
                             "same_arrays": len(digests) == 1, "ref_max_rel_err": err,
                             # [min, median, max] over the repeats: a target is met only when all of it is
                             "build_s_spread": _spread(build_runs),
                             "wps_none_spread": _spread(t["wps"] for t in t1),
                             "wps_lzf_spread": _spread(t["wps"] for t in timings[("process", 1, "lzf")]),
                             "wps_2w_spread": _spread(t["wps"] for t in t2),
                             # per repeat (the variants of a repeat ran back to back): 2 workers / 1, ratio
                             "speedup_2w_spread": _spread(b["wps"] / a["wps"] for a, b in zip(t1, t2)),
                             "ratio_spread": _spread(t["wps"] / ref_wps for t in t1)})
                print(f"{topology}: build {build_s:.2f} s, {w1:,.0f} windows/s (1 worker), {w2:,.0f} (2 workers), "
                      f"ratio {w1 / ref_wps:.0f}x / {w2 / ref_wps:.0f}x, same arrays {len(digests) == 1}",
                      file=sys.stderr, flush=True)
            inter = []
            for n_ic in ((8,) if quick else (8, 16)):
                p = make_plant("diffusion", n_ic, rng=0)
                inter.append({"N": n_ic, "subsystems": p.K, "interconnect_s": _median_time(p.to_control, 1)})
            memory = _peak_memory(folder, 100 if quick else 1000, N, T)
            worker_memory = [] if quick else _worker_memory(folder, N, T, (200, 800))
    finally:
        if client is not None:
            client.close()
            cluster.close()
    notes = [
        f"python-control import: {import_s:.2f} s (once per process; not in build_s).",
        "ref: control.forced_response on control.ss(dense Abar, Bbar, Cbar) of the same plant, one run at a "
        "time; Plant.to_control() (interconnect) takes too long at N=32, see 'interconnect'.",
        f"wps_*: generate() with {runs} runs x {T} steps end to end (plant build, simulation, shard files, root); "
        f"median of {repeats}, variants interleaved; 2w: a process pool of 2; dask: a running 2-worker "
        "LocalCluster (--scheduler; its start is not timed, each timing rebuilds the plants on the workers).",
        "cpu_s: CPU seconds of every process of a timing (main, pool workers, dask workers).",
        f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores.",
    ]
    return {"N": N, "T": T, "runs": runs, "repeats": repeats, "seed": 0, "cpu_count": os.cpu_count(),
            "config": {"topologies": list(TOPOLOGIES), "family": "first-order", "policy": "random", "N": N, "T": T,
                       "runs": runs, "repeats": repeats, "scale": [list(v) for v in SCALE],
                       "compressions": ["none", "lzf"]},
            "rows": rows, "scale": scale, "interconnect": inter, "memory": memory, "worker_memory": worker_memory,
            "notes": notes}


def main(argv: list[str] | None = None) -> int:
    """``python -m datagen.bench [--quick] [--out JSON]``."""
    ap = argparse.ArgumentParser(prog="python -m datagen.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs, one repeat, no dask")
    ap.add_argument("--repeats", type=int, default=None, help="timings per variant (default 2; 1 with --quick)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--from-eval-bench", default=None, metavar="JSON",
                    help="measure nothing: write the datagen stage of this `python -m eval bench` JSON to --out "
                         "(with its commit and versions), so one run serves both README blocks")
    args = ap.parse_args(argv)
    tmp = atomic_path(args.out) if args.out else None  # a bad folder fails before minutes of measuring
    if args.from_eval_bench:
        from .errors import InputError

        try:
            src = json.loads(Path(args.from_eval_bench).read_text())
            res = dict(src["stages"]["datagen"])
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"--from-eval-bench {args.from_eval_bench!r}: no datagen stage ({exc})") from None
        res.setdefault("git_commit", src.get("git_commit"))
        res.setdefault("versions", src.get("machine", {}).get("versions"))
        res.update(command=f"python -m eval bench{' --quick' if src.get('quick') else ''} (stage datagen)",
                   threads=res.get("threads") or src.get("machine", {}).get("threads"))
        if tmp is None:
            print(render_datagen_scale(res))
            return 0
        tmp.write_text(json.dumps(res, indent=2))
        os.replace(tmp, Path(args.out))
        print(f"wrote {args.out} from the datagen stage of {args.from_eval_bench}")
        return 0
    t0 = time.perf_counter()
    res = run_bench(quick=args.quick, repeats=args.repeats)
    res["wall_seconds"] = time.perf_counter() - t0
    from .provenance import package_versions

    res.update(versions=package_versions(), git_commit=git_commit(),
               command="python -m datagen.bench" + (" --quick" if args.quick else "")
               + (f" --repeats {args.repeats}" if args.repeats else ""))
    print("\n" + format_table(res["rows"]))
    print("\n" + format_table(res["interconnect"]))
    print("\n" + format_table([res["memory"]]))
    print("\n" + format_table(res["worker_memory"]))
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
