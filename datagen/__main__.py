"""``python -m datagen``: generate an LTI-grid dataset file (DESIGN §3-§4).

Examples::

    python -m datagen --topology diffusion --grid 32 --runs 1000 --steps 100 --plants 4 --seed 0 \\
        --out data/diffusion32.h5
    python -m datagen --topology independent --family gain --grid 16 --runs 512 --steps 50 --plants 1 \\
        --seed 1 --out data/sp16.h5 --policy setpoint --scenario constant --workers 2
    python -m datagen ... --executor dask                      # LocalCluster of --workers workers
    python -m datagen ... --executor dask --scheduler tcp://host:8786   # workers see --out's folder (shared disk)
    python -m datagen ... --single-file                        # one self-contained file (schema 1)

Writes ``--out`` (the root) and ``--out``.shards/ (the runs, one file per shard; schema 2, see
``datagen.layout``); keep or move them together. Rerunning a killed command keeps its complete shards.

Exit codes: 0 ok, 2 bad input (one line on stderr, nothing written), 1 a full disk or anything unexpected.
"""

from __future__ import annotations

import argparse
import sys

from .cli_errors import run_cli
from .cells import FAMILIES
from .generate import COMPRESSIONS, EXECUTORS, GenerateConfig, generate, validate
from .outputs import claim_output
from .policies import POLICIES
from .setpoints import ALL_SCENARIOS
from .topology import TOPOLOGIES
from .errors import InputError

__all__ = ["build_parser", "config_from_args", "main"]

_D = GenerateConfig()


class _Parser(argparse.ArgumentParser):
    """argparse that raises ``InputError`` (one stderr line, exit 2) instead of printing usage."""

    def error(self, message: str):
        raise InputError(f"{message} (see python -m datagen --help)")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser; choices are checked by ``datagen.generate.validate`` (one-line errors)."""
    p = _Parser(prog="python -m datagen", description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--topology", required=True, metavar="{" + ",".join(TOPOLOGIES) + "}", help="coupling topology")
    p.add_argument("--grid", type=int, required=True, help="grid side N (N >= 2)")
    p.add_argument("--runs", type=int, required=True, help="number of runs R")
    p.add_argument("--steps", type=int, required=True, help="steps T per run (T >= 2)")
    p.add_argument("--plants", type=int, default=_D.plants, help="number of random plants P (run r uses r %% P)")
    p.add_argument("--seed", type=int, default=_D.seed, help="root seed")
    p.add_argument("--out", required=True, help="output HDF5 file (missing folders are created)")
    p.add_argument("--family", default=_D.family, metavar="{" + ",".join(FAMILIES) + "}", help="cell family")
    p.add_argument("--max-order", type=int, default=_D.max_order, help="random family: largest cell order")
    p.add_argument("--gain-range", type=float, nargs=2, default=_D.gain_range, metavar=("LOW", "HIGH"),
                   help="random family: |DC gain| range, log-uniform")
    p.add_argument("--sign", default=_D.sign, metavar="{positive,mixed}", help="random family: gain sign")
    p.add_argument("--feedthrough", type=float, default=_D.feedthrough, metavar="P",
                   help="random family: share of cells with feedthrough D != 0")
    p.add_argument("--policy", default=_D.policy, metavar="{" + ",".join(POLICIES) + "}", help="excitation policy")
    p.add_argument("--scenario", default=_D.scenario, metavar="{" + ",".join(ALL_SCENARIOS) + "}",
                   help="setpoint scenario of the setpoint policy")
    p.add_argument("--noise", type=float, default=_D.noise, help="exploration noise std of the setpoint policy")
    p.add_argument("--noise-low", type=float, default=None,
                   help="setpoint policy: each run's noise level drawn uniform in [noise-low, noise] (default: all at noise)")
    p.add_argument("--smooth-sigma", type=float, default=_D.smooth_sigma, help="time smoothing (steps), smooth policy")
    p.add_argument("--dt", type=float, default=_D.dt, help="sampling time, seconds")
    p.add_argument("--coupling", type=float, default=None, help="coupling gain (default: per topology)")
    p.add_argument("--boundary", default=_D.boundary, help="diffusion boundary: periodic or zero-flux")
    p.add_argument("--rescale-coupling", action="store_true", help="scale an unstable coupling down instead of refusing")
    p.add_argument("--subsystem-block", type=int, default=_D.subsystem_block, help="subsystem block b (power of two)")
    p.add_argument("--input-block", type=int, default=_D.input_block, help="excitation block (power of two)")
    p.add_argument("--state-block", type=int, default=_D.state_block, help="initial-state block (power of two)")
    p.add_argument("--compression", default=_D.compression, metavar="{" + ",".join(COMPRESSIONS) + "}",
                   help="HDF5 compression")
    p.add_argument("--shard-runs", type=int, default=None, help="runs per shard (default: about 16 MiB)")
    p.add_argument("--workers", type=int, default=_D.workers, help="parallel workers")
    p.add_argument("--executor", default=_D.executor, metavar="{" + ",".join(EXECUTORS) + "}",
                   help="where shards run (dask: the dask extra)")
    p.add_argument("--scheduler", default=None, help="dask scheduler address (default: a LocalCluster)")
    p.add_argument("--dask-threads", action="store_true", help="LocalCluster workers as threads, not processes")
    p.add_argument("--single-file", action="store_true",
                   help="one self-contained file (schema 1) instead of a root over OUT.shards/ (schema 2)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(args: argparse.Namespace) -> GenerateConfig:
    """The ``GenerateConfig`` of parsed arguments."""
    return GenerateConfig(
        topology=args.topology, grid=args.grid, runs=args.runs, steps=args.steps, plants=args.plants,
        seed=args.seed, out=args.out, family=args.family, max_order=args.max_order,
        gain_range=tuple(args.gain_range), sign=args.sign, feedthrough=args.feedthrough, policy=args.policy, scenario=args.scenario,
        noise=args.noise, noise_low=args.noise_low, smooth_sigma=args.smooth_sigma, dt=args.dt, coupling=args.coupling,
        boundary=args.boundary, rescale_coupling=args.rescale_coupling, subsystem_block=args.subsystem_block,
        input_block=args.input_block, state_block=args.state_block, compression=args.compression,
        shard_runs=args.shard_runs, workers=args.workers, executor=args.executor, scheduler=args.scheduler,
        dask_processes=not args.dask_threads, overwrite=args.overwrite, single_file=args.single_file,
    )


def _summary(s: dict) -> str:
    shapes = ", ".join(f"{k} {tuple(v)}" for k, v in s["shapes"].items())
    c = s["config"]
    layout = ("one file" if s["schema_version"] == 1 else
              f"root + {s['shards']} shards in {s['path']}.shards/, {s['kept']} kept from an earlier run")
    return (f"Wrote {s['path']} ({layout}; {s['bytes'] / 2**20:.1f} MiB): {c['runs']} runs of {c['steps']} steps on "
            f"{c['plants']} {c['topology']}/{c['family']} plant(s) of {c['grid']}x{c['grid']} cells, "
            f"policy {c['policy']}; {shapes}; {s['windows']} windows written in {s['seconds']:.2f} s "
            f"({s['windows_per_s']:,.0f} windows/s); plant 0 {s['plants'][0]}.")


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    cfg = config_from_args(args)
    bar = None

    def progress(n: int) -> None:  # the bar appears with the first finished shard, never before an input error
        nonlocal bar
        if bar is None:
            from tqdm import tqdm

            tqdm.monitor_interval = 0  # no monitor thread next to worker processes
            bar = tqdm(total=cfg.runs, unit="run", desc="datagen", file=sys.stderr)
        bar.update(n)

    validate(cfg)  # before anything is created
    try:
        with claim_output(cfg.out):  # one writer per output: a second one is refused (exit 2)
            summary = generate(cfg, progress=None if args.no_progress else progress)
    finally:
        if bar is not None:
            bar.close()
    print(_summary(summary))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Console entry point: ``setpoint-datagen`` / ``python -m datagen``; returns the exit code."""
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
