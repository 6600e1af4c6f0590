"""Generate a dataset: P plants, R runs of T steps, written as the HDF5 layout of DESIGN §3 (schema 2).

``generate(GenerateConfig(...))`` checks the whole config first (``InputError`` before anything is
written), builds the plants, then has every shard of runs simulated and written where it is computed
(``datagen.shards.make_shard``: in this process, in pool workers or on dask workers) as
``<out>.shards/shard-<k>.h5``, each under a temporary name renamed when whole. No array passes through the
main process. When every shard exists it writes the root ``<out>``: attributes, plants, and virtual
``states``, ``actions``, ``setpoints``, ``x0``, ``run_plant`` and ``windows`` over the shards, named
relative to the root's folder, renamed into place last. The root appearing is the commit: a root under
the final name always reads whole, and the pair may be moved together. ``datagen.layout`` documents both
schemas.

Resume: rerunning the same command after a kill keeps every complete shard (same key, range and valid
Fletcher-32 checksums, ``layout.shard_is_complete``) and computes only the others. Shard boundaries depend
on the config alone (``shard_size``), so a rerun with another worker count or executor gives the same
arrays. ``single_file=True`` (``--single-file``) copies the shards, chunk by chunk as stored, into one
self-contained schema-1 file instead and removes them.

``windows`` is a virtual dataset of shape (R·(T-1), 5, N, N) over ``states`` and ``actions``: five
regular-hyperslab mappings per shard (``windows[r·(T-1) + t-1, c]`` is ``states[r, t-1]``,
``actions[r, t-1]``, ``states[r, t]``, ``actions[r, t]``, ``states[r, t+1]`` for c = 0…4), so it costs no
space and cannot disagree with the arrays it is defined from.

Example::

    summary = generate(GenerateConfig(topology="diffusion", grid=16, runs=256, steps=50, out="data/d.h5"))
    # data/d.h5 (root) and data/d.h5.shards/shard-00000.h5 ... (runs)
"""

from __future__ import annotations

import dataclasses
import errno
import json
import math
import os
import resource
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from .cells import FAMILIES
from .layout import (array_shapes, remove_stale, shard_folder, shard_name, shard_target, write_plant, write_root,
                     write_single_file)
from .plant import Plant, check_block
from .policies import POLICIES
from .outputs import atomic_path, check_output_parent, make_parents, write_failure
from .schema import CHANNELS, SCHEMA_VERSION, SINGLE_FILE_SCHEMA
from .errors import InputError
from .setpoints import ALL_SCENARIOS
from .shards import ShardRunner, build_plant, shard_ranges
from .topology import BOUNDARIES, TOPOLOGIES

__all__ = ["GenerateConfig", "COMPRESSIONS", "EXECUTORS", "validate", "check_noise_low", "shard_size", "estimated_bytes", "generate",
           "write_plant"]

COMPRESSIONS: tuple[str, ...] = ("none", "lzf", "gzip")
EXECUTORS: tuple[str, ...] = ("process", "dask")


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that defines a generated dataset (stored as JSON in the file's ``config`` attribute)."""

    topology: str = "independent"
    """Coupling topology: mimo, independent, diffusion or random (DESIGN §2)."""
    grid: int = 8
    """Grid side N (N² cells, N >= 2)."""
    runs: int = 64
    """Number of runs R."""
    steps: int = 50
    """Steps T per run (T >= 2): actions a_0…a_{T-1}, states s_0…s_T, T-1 windows per run."""
    plants: int = 1
    """Number of random plants P in the file; run r uses plant r % P."""
    seed: int = 0
    """Root seed: plants and runs draw from their own children of SeedSequence(seed)."""
    out: str = "data/datagen.h5"
    """Output HDF5 path; its folder must exist."""
    family: str = "first-order"
    """Cell family: first-order, gain, second-order or random (``datagen.random_cells``)."""
    max_order: int = 3
    """``random`` family: largest cell order (each cell uniform over 1 … max_order)."""
    gain_range: tuple[float, float] = (0.07, 20.0)
    """``random`` family: range of |DC gain|, log-uniform."""
    sign: str = "mixed"
    """``random`` family: gain sign, positive or mixed (± with equal odds)."""
    feedthrough: float = 0.0
    """``random`` family: share of cells with direct feedthrough D != 0 (see datagen.random_cells)."""
    policy: str = "random"
    """Excitation: random (uniform), smooth (Gaussian-smoothed in time) or setpoint (oracle + noise)."""
    scenario: str = "constant"
    """Setpoint scenario of the setpoint policy: zero, constant or varying."""
    noise: float = 0.3
    """Standard deviation of the setpoint policy's exploration noise on actions."""
    noise_low: float | None = None
    """With the setpoint policy: each run's exploration noise is scaled to a level drawn uniform in
    [``noise_low``, ``noise``] (from the run's generator, after its other draws), so a file holds both quiet
    runs and exploring ones. None (default): every run at ``noise``."""
    smooth_sigma: float = 3.0
    """Time smoothing width (steps) of the smooth policy."""
    dt: float = 0.1
    """Sampling time of the ZOH discretisation, seconds."""
    coupling: float | None = None
    """Coupling gain (None: the topology's default, datagen.topology.DEFAULT_COUPLING)."""
    boundary: str = "periodic"
    """Boundary of the diffusion Laplacian: periodic or zero-flux."""
    rescale_coupling: bool = False
    """Scale an unstable coupling gain down (with a warning) instead of refusing it."""
    subsystem_block: int = 1
    """Subsystem block b: each subsystem drives a b×b patch (power of two dividing N)."""
    input_block: int = 1
    """Excitation drawn on the (N/input_block)² grid and repeated (power of two dividing N)."""
    state_block: int = 1
    """Initial states drawn on the (N/state_block)² grid and repeated (power of two dividing N)."""
    compression: str = "none"
    """HDF5 compression of states/actions/setpoints: none, lzf or gzip."""
    shard_runs: int | None = None
    """Runs per shard (None: about 16 MiB of float64 states per shard). Fixes the batches, not the workers."""
    workers: int = 1
    """Parallel workers (processes, or dask workers of a LocalCluster)."""
    executor: str = "process"
    """process (a local process pool) or dask (dask.distributed)."""
    scheduler: str | None = None
    """Address of a running dask scheduler (default: start a LocalCluster)."""
    dask_processes: bool = True
    """LocalCluster workers as processes (True) or threads in this process (False)."""
    overwrite: bool = False
    """Replace an existing output file."""
    single_file: bool = False
    """Write one self-contained file (schema 1) by copying the shards in, instead of a root over shards (schema 2)."""


def check_noise_low(noise_low: float | None, noise: float) -> None:
    """``InputError`` unless ``noise_low`` is None or a number in [0, ``noise``]."""
    if noise_low is not None and not (math.isfinite(noise_low) and 0 <= noise_low <= noise):
        raise InputError(f"noise-low must be in [0, noise = {noise:g}], got {noise_low}")


def validate(cfg: GenerateConfig) -> None:
    """Raise ``InputError`` naming the first bad field; checks everything that needs no plant."""
    choices = (("topology", TOPOLOGIES), ("family", FAMILIES), ("policy", POLICIES), ("scenario", ALL_SCENARIOS),
               ("boundary", BOUNDARIES), ("compression", COMPRESSIONS), ("executor", EXECUTORS))
    for name, allowed in choices:
        if getattr(cfg, name) not in allowed:
            raise InputError(f"unknown {name} {getattr(cfg, name)!r}; choose one of {', '.join(allowed)}")
    if cfg.grid < 2:
        raise InputError(f"grid size N must be >= 2, got {cfg.grid}")
    if cfg.steps < 2:
        raise InputError(f"steps T must be >= 2 (a window needs s_(t-1) and s_(t+1)), got {cfg.steps}")
    for name in ("runs", "plants", "workers"):
        if getattr(cfg, name) < 1:
            raise InputError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.plants > cfg.runs:
        raise InputError(f"plants ({cfg.plants}) must not exceed runs ({cfg.runs})")
    if cfg.shard_runs is not None and cfg.shard_runs < 1:
        raise InputError(f"shard_runs must be >= 1, got {cfg.shard_runs}")
    for name in ("subsystem_block", "input_block", "state_block"):
        check_block(getattr(cfg, name), cfg.grid, name.replace("_", " "))
    if cfg.topology == "random" and cfg.grid // cfg.subsystem_block < 2:
        raise InputError("the random topology needs at least 2 subsystems per side (grid / subsystem block >= 2)")
    if cfg.family == "random":
        from .random_cells import RandomCellOptions

        RandomCellOptions(max_order=cfg.max_order, gain_range=tuple(cfg.gain_range), sign=cfg.sign,
                          feedthrough=cfg.feedthrough)
        if cfg.topology == "mimo":
            raise InputError("the random cell family is SISO; use it with the independent, diffusion or random topology")
    _check_ranges(cfg)
    check_noise_low(cfg.noise_low, cfg.noise)
    if cfg.noise_low is not None and cfg.policy != "setpoint":
        raise InputError(f"noise-low sets the setpoint policy's exploration; the {cfg.policy} policy has none")
    out = Path(cfg.out)
    if out.is_dir():
        raise InputError(f"output {cfg.out!r} is a folder; give a file name")
    check_output_parent(out)  # the folder exists or can be created, and is writable
    if out.exists() and not cfg.overwrite:
        raise InputError(f"output {cfg.out!r} exists; pass --overwrite to replace it")
    if shard_folder(out).exists() and not shard_folder(out).is_dir():
        raise InputError(f"{str(shard_folder(out))!r} is not a folder; the shards of {cfg.out!r} go there")


RANGES = {"noise": (0.0, 10.0), "smooth_sigma": (1e-3, 1e3), "dt": (1e-6, 100.0), "coupling": (-1e3, 1e3)}
"""Closed ranges of the float fields (``coupling`` None: the topology's default). Actions are clipped to
[-1, 1], so noise beyond 10 is meaningless; the cells' time constants are about a second."""

SEED_MAX = 2**63 - 1
"""Seeds are stored as an int64 HDF5 attribute."""


def _check_ranges(cfg: GenerateConfig) -> None:
    """Every float field finite and within ``RANGES``; the seed a non-negative int64."""
    for name, (lo, hi) in RANGES.items():
        v = getattr(cfg, name)
        if v is None and name == "coupling":
            continue
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v) or not lo <= v <= hi:
            raise InputError(f"{name.replace('_', '-')} must be a finite number in [{lo:g}, {hi:g}], got {v!r}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, (int, np.integer)) or not 0 <= cfg.seed <= SEED_MAX:
        raise InputError(f"seed must be an integer in [0, 2**63 - 1], got {cfg.seed!r}")


def shard_size(cfg: GenerateConfig) -> int:
    """Runs per shard: ``cfg.shard_runs`` or about 16 MiB of float64 states (at most 512 runs).

    16 MiB (20 runs at N = 32, T = 100) costs no more CPU per run than 32 MiB (measured: 1.70 vs 1.80 CPU s for
    600 such runs; a shard's float64 simulation stays nearer the cache) and gives twice the shards, so two or
    more workers end closer together (600 runs: 15 + 15 shards instead of 8 + 7) and each holds half the memory.
    """
    if cfg.shard_runs:
        return int(cfg.shard_runs)
    return int(max(1, min(512, (16 << 20) // (8 * (cfg.steps + 1) * cfg.grid * cfg.grid))))


def estimated_bytes(cfg: GenerateConfig, plants: list[Plant]) -> int:
    """Upper bound of the file size of ``cfg`` (uncompressed arrays, plants, 1 MiB for HDF5 metadata)."""
    R, T, N, n_x = cfg.runs, cfg.steps, cfg.grid, plants[0].n_x
    frames = R * (T + 1) * (2 if cfg.policy == "setpoint" else 1) + R * T
    arrays = 4 * (frames * N * N + R * n_x + R)
    plant_bytes = sum(getattr(p, m).nbytes for p in plants for m in ("cell_A", "cell_B", "cell_C", "cell_D"))
    plant_bytes += sum(16 * p.W.nnz for p in plants)
    return int(1.02 * arrays) + plant_bytes + (1 << 20)


def generate(cfg: GenerateConfig, progress: Callable[[int], None] | None = None) -> dict:
    """Write the dataset of ``cfg`` and return a summary.

    Parameters
    ----------
    cfg : GenerateConfig
    progress : callable, optional
        Called with the number of runs finished, after each shard is written (or kept).

    Returns
    -------
    summary : dict
        ``path``, ``shapes`` (name -> shape), ``windows`` (count), ``seconds``, ``windows_per_s``,
        ``plants`` (one stability note per plant), ``bytes`` (root file plus shards), ``schema_version``,
        ``shards`` (count), ``computed`` and ``kept`` (shards simulated now / kept from an earlier run).

    Raises
    ------
    InputError
        Any bad field (see ``validate``), or an unstable coupling gain; nothing is written then.
    """
    validate(cfg)
    t0 = time.perf_counter()
    cfgd = dataclasses.asdict(cfg)
    plants = [build_plant(cfgd, p) for p in range(cfg.plants)]  # an unstable grid fails here, before any file
    R, T, N, n_x = cfg.runs, cfg.steps, cfg.grid, plants[0].n_x
    out = Path(cfg.out)
    make_parents(out)
    folder = shard_folder(out)
    tmp = atomic_path(out)
    need = estimated_bytes(cfg, plants) * (2 if cfg.single_file else 1)  # shards, and the copy of --single-file
    free = shutil.disk_usage(tmp.parent).free
    if free < need:  # refuse up front (exit 1, like a disk that fills while writing)
        raise OSError(errno.ENOSPC, f"output folder has {free / 2**20:.1f} MiB free; the dataset needs about "
                      f"{need / 2**20:.1f} MiB; no file was written", str(out))
    limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
    if limit != resource.RLIM_INFINITY and limit < need:
        raise OSError(errno.EFBIG, f"the file-size limit (ulimit -f) is {limit / 2**20:.1f} MiB; the dataset needs "
                      f"about {need / 2**20:.1f} MiB; no file was written", str(out))
    ranges = list(shard_ranges(R, shard_size(cfg)))
    target = shard_target(cfgd, out, shard_size(cfg), n_x)
    runner = ShardRunner(cfgd, workers=cfg.workers, executor=cfg.executor, scheduler=cfg.scheduler,
                         dask_processes=cfg.dask_processes)
    results: list[dict] = []

    def handle(res: dict) -> None:
        results.append(res)
        if progress is not None:
            progress(res["stop"] - res["start"])

    try:
        with runner:  # workers start (and fork) before any file is opened
            if out.exists() and _is_sharded(out):
                out.unlink()  # --overwrite (validated): no root may read shards while they are replaced
            folder.mkdir(exist_ok=True)
            if progress is not None:
                progress(0)  # every input error is behind us: a progress bar may appear now
            tasks = [(k, a, b, target) for k, (a, b) in enumerate(ranges)]
            runner.run(tasks, handle)
        assert sorted(r["k"] for r in results) == list(range(len(ranges))), "a shard is missing"
        if cfg.single_file:
            write_single_file(out, cfgd, plants, ranges)
            for k in range(len(ranges)):
                (folder / shard_name(k)).unlink()
            remove_stale(folder, 0)
            if not any(folder.iterdir()):
                folder.rmdir()
        else:
            write_root(out, cfgd, plants, ranges, target.key)  # the commit: the root appears whole, last
            remove_stale(folder, len(ranges))
    except (OSError, RuntimeError) as exc:  # h5py reports a failed flush as RuntimeError, with errno in the text
        _drop_if_empty(folder)
        err = write_failure(exc, out, need, "no file was written (complete shards are kept for a rerun)")
        if err is not exc:
            raise err from None
        raise
    except BaseException:
        _drop_if_empty(folder)
        raise
    seconds = time.perf_counter() - t0
    windows = R * (T - 1)
    shapes = {name: shape for name, (shape, _) in array_shapes(cfgd, n_x, R).items()}
    shapes["windows"] = (windows, len(CHANNELS), N, N)
    computed = sum(r["computed"] for r in results)
    nbytes = out.stat().st_size + (0 if cfg.single_file else sum(r["bytes"] for r in results))
    return {"path": str(out), "shapes": shapes, "windows": windows, "seconds": seconds,
            "windows_per_s": windows / seconds, "plants": [p.stability for p in plants], "bytes": nbytes,
            "schema_version": SINGLE_FILE_SCHEMA if cfg.single_file else SCHEMA_VERSION, "shards": len(ranges),
            "computed": computed, "kept": len(ranges) - computed, "config": json.loads(json.dumps(cfgd))}


def _drop_if_empty(folder: Path) -> None:
    """Remove a shard folder that holds nothing (a run that failed before its first shard)."""
    try:
        folder.rmdir()
    except OSError:  # absent, or holds complete shards for a rerun
        pass


def _is_sharded(path: Path) -> bool:
    """Whether ``path`` is a schema-2 root (whose shards a new generation would replace under it)."""
    try:
        with h5py.File(path, "r") as f:
            return isinstance(f.get("states"), h5py.Dataset) and f["states"].is_virtual
    except OSError:
        return False
