"""What bounds end-to-end generation against python-control (issue 15's ">= 100x for every topology").

    python scripts/datagen_ceiling.py --out data/results/datagen_ceiling.json

For each topology at the bench's size (N = 32, T = 100, 600 runs, the default random policy) this measures, in one
process and interleaved so that a change of load hits every timing alike:

- ``ref_wps``: python-control's ``forced_response`` on ``control.ss`` of the same dense matrices, one run at a time
  (the bench's reference, ``datagen.bench``);
- ``write_wps``: the toolkit's shard writer alone (``datagen.layout.write_shard``: HDF5, Fletcher-32, chunked, the
  schema's float32 arrays, write-then-rename) on arrays simulated beforehand: no plant build, no simulation;
- ``copy_wps``: a bare ``numpy`` copy of the same bytes in memory (no HDF5, no file): what moving the arrays once
  costs at this machine's memory bandwidth;
- ``sim_wps``: the simulator alone (``rollout``, one BLAS thread, batch 64), and for ``mimo`` the floating-point
  work of one window (``x' = A x + B u``, ``y = C x``, dense) beside the machine's measured float32 GEMM rate on one
  thread (``sgemm_gflops``, 1024 x 1024 products).

End to end cannot exceed ``write_wps`` (every window's bytes must be written), so ``write_wps / ref_wps`` is an
upper bound on the end-to-end ratio with one writer; two writers at best double it on two cores. Medians of
``--repeats``; the JSON records commit, versions, config and the machine's load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _sgemm_gflops(repeats: int) -> float:
    import numpy as np

    from datagen.bench import _median_time
    from datagen.threads import one_blas_thread

    rng = np.random.default_rng(0)
    a, b = (rng.standard_normal((1024, 1024)).astype(np.float32) for _ in range(2))
    with one_blas_thread():
        a @ b  # warm-up
        s = _median_time(lambda: a @ b, repeats + 1)
    return 2 * 1024 ** 3 / s / 1e9


def measure(repeats: int = 5, runs: int = 600, N: int = 32, T: int = 100) -> dict:
    import dataclasses

    import control
    import numpy as np

    from datagen.bench import _median_time
    from datagen.generate import GenerateConfig, shard_size
    from datagen.layout import shard_target, write_shard
    from datagen.plant import make_plant
    from datagen.policies import random_actions, rollout
    from datagen.provenance import git_commit, package_versions
    from datagen.shards import simulate_shard
    from datagen.threads import one_blas_thread
    from datagen.topology import TOPOLOGIES

    rows = []
    with tempfile.TemporaryDirectory(prefix="datagen-ceiling-") as folder:
        for topology in TOPOLOGIES:
            out = os.path.join(folder, f"{topology}.h5")
            cfg = GenerateConfig(topology=topology, grid=N, runs=runs, steps=T, seed=0, out=out, overwrite=True)
            cfgd = dataclasses.asdict(cfg)
            plant = make_plant(topology, N, rng=0)
            shard = simulate_shard(cfgd, 0, runs)  # the whole file as one shard: the writer's best case
            target = shard_target(cfgd, out, shard_size(cfg), plant.n_x)
            os.makedirs(target.folder, exist_ok=True)
            windows = runs * (T - 1)
            arrays = [v for v in shard.values() if isinstance(v, np.ndarray) and v.dtype == np.float32]
            nbytes = sum(a.nbytes for a in arrays)
            dest = [np.empty_like(a) for a in arrays]

            def copy():
                for d, a in zip(dest, arrays):
                    np.copyto(d, a)

            rng = np.random.default_rng(0)
            B = 64
            x0 = plant.reset(B, rng)
            acts = np.stack([random_actions(rng, T, N) for _ in range(B)])
            ref = control.ss(plant.Abar.toarray(), plant.Bbar.toarray(), plant.Cbar.toarray(),
                             np.zeros((N * N, N * N)), plant.dt)
            timepts = np.arange(T + 1) * plant.dt
            u = np.concatenate([acts[0].reshape(T, -1), np.zeros((1, N * N))]).T.astype(float)
            stages = {"write": lambda: write_shard(target, 0, shard, cfgd), "copy": copy,
                      "ref": lambda: control.forced_response(ref, timepts, u, x0[0]),
                      "sim": lambda: rollout(plant, x0, T, actions=acts, dtype=np.float32)}
            times = {k: [] for k in stages}
            with one_blas_thread():  # the toolkit's own stages run so; python-control keeps the user's default
                for fn in (stages["write"], stages["copy"], stages["sim"]):
                    fn()  # warm-up, once per stage
            stages["ref"]()
            for _ in range(repeats):  # interleaved, one timing of each stage per repeat
                for k, fn in stages.items():
                    if k == "ref":
                        times[k].append(_median_time(fn, 1))
                    else:
                        with one_blas_thread():
                            times[k].append(_median_time(fn, 1))
            write_s, copy_s, ref_s, sim_s = times["write"], times["copy"], times["ref"], times["sim"]
            row = {"topology": topology, "n_x": int(plant.n_x), "bytes_per_window": nbytes / windows,
                   "write_wps": windows / statistics.median(write_s),
                   "write_gb_per_s": nbytes / statistics.median(write_s) / 1e9,
                   "copy_wps": windows / statistics.median(copy_s),
                   "ref_wps": (T - 1) / statistics.median(ref_s),
                   "sim_wps": B * (T - 1) / statistics.median(sim_s),
                   "write_wps_spread": [windows / max(write_s), windows / min(write_s)]}
            row["write_ratio"] = row["write_wps"] / row["ref_wps"]
            row["copy_ratio"] = row["copy_wps"] / row["ref_wps"]
            row["sim_ratio"] = row["sim_wps"] / row["ref_wps"]
            row["needed_wps"] = 100 * row["ref_wps"]
            row["needed_gb_per_s"] = row["needed_wps"] * row["bytes_per_window"] / 1e9
            if topology == "mimo":
                m = plant.Bbar.shape[1]
                q = plant.Cbar.shape[0]
                # dense work of one step of one run: A x (n_x^2), B u (n_x m), C x (q n_x) multiply-adds
                row["flop_per_window"] = 2 * (plant.n_x ** 2 + plant.n_x * m + q * plant.n_x)
                row["sim_gflops"] = row["sim_wps"] * row["flop_per_window"] / 1e9
                row["needed_gflops"] = row["needed_wps"] * row["flop_per_window"] / 1e9
            rows.append(row)
            del shard, arrays, dest
    return {"section": "datagen_ceiling", "rows": rows, "sgemm_gflops_one_thread": _sgemm_gflops(repeats),
            "config": {"N": N, "T": T, "runs": runs, "repeats": repeats, "policy": "random (the bench's)"},
            "git_commit": git_commit(), "versions": package_versions(), "cores": os.cpu_count(),
            "load_average": os.getloadavg()[0]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--runs", type=int, default=600)
    args = p.parse_args(argv)
    from datagen.bench_render import render_datagen_ceiling
    from datagen.outputs import write_json

    data = measure(args.repeats, args.runs)
    write_json(args.out, data)
    print(render_datagen_ceiling(data))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
