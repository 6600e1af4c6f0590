"""Generate a dataset file: P plants, R runs of T steps, written as the HDF5 layout of DESIGN §3.

``generate(GenerateConfig(...))`` checks the whole config first (``InputError`` before anything is
written), builds the plants, simulates shards of runs (``datagen.shards``: in process, in worker
processes, or on dask) and streams each shard into a temporary file next to ``out``, which is renamed onto
``out`` only when whole. So a file under the final name is always complete, and memory stays bounded by a
few shards whatever R is.

``windows`` is an HDF5 virtual dataset of shape (R·(T-1), 5, N, N) over ``states`` and ``actions`` in the
same file: five regular-hyperslab mappings, one per channel (``windows[r·(T-1) + t-1, c]`` is
``states[r, t-1]``, ``actions[r, t-1]``, ``states[r, t]``, ``actions[r, t]``, ``states[r, t+1]`` for
c = 0…4), so it costs no space and cannot disagree with the arrays it is defined from.

Example::

    summary = generate(GenerateConfig(topology="diffusion", grid=16, runs=256, steps=50, out="data/d.h5"))
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np

from .cells import FAMILIES
from .plant import Plant, check_block
from .policies import POLICIES
from .schema import CHANNELS, SCHEMA_VERSION, InputError, atomic_path, provenance
from .setpoints import ALL_SCENARIOS
from .shards import ShardRunner, build_plant, shard_ranges
from .topology import BOUNDARIES, TOPOLOGIES

__all__ = ["GenerateConfig", "COMPRESSIONS", "EXECUTORS", "validate", "shard_size", "estimated_bytes", "generate",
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
    """Cell family: first-order, gain or second-order."""
    policy: str = "random"
    """Excitation: random (uniform), smooth (Gaussian-smoothed in time) or setpoint (oracle + noise)."""
    scenario: str = "constant"
    """Setpoint scenario of the setpoint policy: zero, constant or varying."""
    noise: float = 0.3
    """Standard deviation of the setpoint policy's exploration noise on actions."""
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
    """Runs per shard (None: about 32 MiB of float64 states per shard). Fixes the batches, not the workers."""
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
    if not cfg.dt > 0 or cfg.noise < 0 or not cfg.smooth_sigma > 0:
        raise InputError("dt and smooth_sigma must be > 0 and noise >= 0")
    out = Path(cfg.out)
    if out.is_dir():
        raise InputError(f"output {cfg.out!r} is a folder; give a file name")
    atomic_path(out)  # raises when the folder is missing or not writable
    if out.exists() and not cfg.overwrite:
        raise InputError(f"output {cfg.out!r} exists; pass --overwrite to replace it")


def shard_size(cfg: GenerateConfig) -> int:
    """Runs per shard: ``cfg.shard_runs`` or about 32 MiB of float64 states (at most 512 runs)."""
    if cfg.shard_runs:
        return int(cfg.shard_runs)
    return int(max(1, min(512, (32 << 20) // (8 * (cfg.steps + 1) * cfg.grid * cfg.grid))))


def write_plant(group: h5py.Group, plant: Plant) -> None:
    """Store one plant as DESIGN §3: cell matrices, coupling in COO (``u[W_row] += W_val · y[W_col]``), attrs."""
    for name in ("cell_A", "cell_B", "cell_C", "cell_D"):
        group.create_dataset(name, data=getattr(plant, name))
    W = plant.W.tocoo()
    group.create_dataset("W_row", data=W.row.astype(np.int32))
    group.create_dataset("W_col", data=W.col.astype(np.int32))
    group.create_dataset("W_val", data=W.data.astype(np.float64))
    group.attrs.update({"topology": plant.topology, "family": plant.family, "dt": plant.dt, "block": plant.block,
                        "N": plant.N, "coupling": plant.coupling, "boundary": plant.boundary,
                        "spectral_radius": plant.radius, "stability": plant.stability})


def estimated_bytes(cfg: GenerateConfig, plants: list[Plant]) -> int:
    """Upper bound of the file size of ``cfg`` (uncompressed arrays, plants, 1 MiB for HDF5 metadata)."""
    R, T, N, n_x = cfg.runs, cfg.steps, cfg.grid, plants[0].n_x
    frames = R * (T + 1) * (2 if cfg.policy == "setpoint" else 1) + R * T
    arrays = 4 * (frames * N * N + R * n_x + R)
    plant_bytes = sum(getattr(p, m).nbytes for p in plants for m in ("cell_A", "cell_B", "cell_C", "cell_D"))
    plant_bytes += sum(16 * p.W.nnz for p in plants)
    return int(1.02 * arrays) + plant_bytes + (1 << 20)


def _abandon(f: h5py.File, tmp: Path) -> None:
    """Close a file whose writing failed. HDF5 segfaults when a file's close fails, e.g. on a full disk
    (h5py issue 914), so first truncate the temporary file to 0 bytes (freeing its space), then close it."""
    try:
        os.truncate(tmp, 0)
    except OSError:
        pass
    try:
        f.close()
    except Exception:  # the file is being thrown away; the original error is the one to report
        pass


def _windows_layout(R: int, T: int, N: int) -> h5py.VirtualLayout:
    """Virtual (R·(T-1), 5, N, N) layout over ``states`` (R, T+1, N, N) and ``actions`` (R, T, N, N)."""
    layout = h5py.VirtualLayout(shape=(R * (T - 1), len(CHANNELS), N, N), dtype=np.float32)
    s = h5py.VirtualSource(".", "states", shape=(R, T + 1, N, N))
    a = h5py.VirtualSource(".", "actions", shape=(R, T, N, N))
    # each mapping pairs R blocks of T-1 consecutive steps with R·(T-1) consecutive windows (row-major order)
    for c, src in enumerate((s[:, 0:T - 1], a[:, 0:T - 1], s[:, 1:T], a[:, 1:T], s[:, 2:T + 1])):
        layout[:, c] = src
    return layout


def _write_file(f: h5py.File, cfg: GenerateConfig, cfgd: dict, plants: list[Plant], runner: ShardRunner,
                progress: Callable[[int], None] | None) -> None:
    """Write attributes, plants and the (virtual) windows into the open file ``f``, then every shard of runs."""
    R, T, N, n_x = cfg.runs, cfg.steps, cfg.grid, plants[0].n_x
    comp = {"none": {}, "lzf": {"compression": "lzf"}, "gzip": {"compression": "gzip", "compression_opts": 4}}
    comp = {**comp[cfg.compression], "fletcher32": True}  # a checksum per chunk: HDF5 refuses a corrupted read
    tchunk = max(1, min(T + 1, (1 << 18) // (N * N)))  # about 1 MiB of float32 per chunk at most
    f.attrs.update({"schema_version": SCHEMA_VERSION, "channels": list(CHANNELS), "N": N, "T": T,
                    "dt": cfg.dt, "topology": cfg.topology, "family": cfg.family, "policy": cfg.policy,
                    "n_x": n_x, "plants": cfg.plants})
    f.attrs.update(provenance(cfg.seed, cfgd))
    ds = {"states": f.create_dataset("states", (R, T + 1, N, N), np.float32,
                                     chunks=(1, tchunk, N, N), **comp),
          "actions": f.create_dataset("actions", (R, T, N, N), np.float32,
                                      chunks=(1, min(tchunk, T), N, N), **comp),
          "x0": f.create_dataset("x0", (R, n_x), np.float32, chunks=(min(R, max(1, (1 << 18) // n_x)), n_x),
                                 fletcher32=True),
          "run_plant": f.create_dataset("run_plant", (R,), np.int32, chunks=(min(R, 1 << 16),), fletcher32=True)}
    if cfg.policy == "setpoint":
        ds["setpoints"] = f.create_dataset("setpoints", (R, T + 1, N, N), np.float32,
                                           chunks=(1, tchunk, N, N), **comp)
    for p, plant in enumerate(plants):
        write_plant(f.create_group(f"plants/{p}"), plant)
    f.create_virtual_dataset("windows", _windows_layout(R, T, N))
    done = 0

    def handle(shard: dict) -> None:
        nonlocal done
        start = shard["start"]
        n = shard["run_plant"].shape[0]
        for name, dset in ds.items():
            dset[start:start + n] = shard[name]
        done += n
        if progress is not None:
            progress(n)

    ranges = list(shard_ranges(R, shard_size(cfg)))
    if progress is not None:
        progress(0)  # every input error is behind us: a progress bar may appear now
    runner.run(ranges, handle)
    assert done == R, f"{done} of {R} runs written"


def generate(cfg: GenerateConfig, progress: Callable[[int], None] | None = None) -> dict:
    """Write the dataset of ``cfg`` and return a summary.

    Parameters
    ----------
    cfg : GenerateConfig
    progress : callable, optional
        Called with the number of runs finished, after each shard is written.

    Returns
    -------
    summary : dict
        ``path``, ``shapes`` (name -> shape), ``windows`` (count), ``seconds``, ``windows_per_s``,
        ``plants`` (one stability note per plant), ``bytes`` (file size).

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
    tmp = atomic_path(out)
    need, free = estimated_bytes(cfg, plants), shutil.disk_usage(tmp.parent).free
    if free < need:  # refuse up front: HDF5 may crash when the disk fills while it writes (h5py issue 914)
        raise InputError(f"output folder {str(tmp.parent)!r} has {free / 2**20:.1f} MiB free; the dataset needs "
                         f"about {need / 2**20:.1f} MiB")
    runner = ShardRunner(cfgd, workers=cfg.workers, executor=cfg.executor, scheduler=cfg.scheduler,
                         dask_processes=cfg.dask_processes)
    try:
        with runner:  # workers start before the file is opened
            f = h5py.File(tmp, "w")
            try:
                _write_file(f, cfg, cfgd, plants, runner, progress)
                f.flush()  # a full disk fails here, while the file is still open (see _abandon)
            except BaseException:
                _abandon(f, tmp)
                raise
            f.close()
        os.replace(tmp, out)
    except (OSError, RuntimeError) as exc:  # h5py reports a failed flush as RuntimeError, with errno in the text
        tmp.unlink(missing_ok=True)
        code = getattr(exc, "errno", None) or next((e for e in (errno.ENOSPC, errno.EDQUOT)
                                                    if f"errno = {e}," in str(exc)), None)
        if code in (errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES):
            raise OSError(code, f"{os.strerror(code)}; no file was written", str(out)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    seconds = time.perf_counter() - t0
    windows = R * (T - 1)
    shapes = {"states": (R, T + 1, N, N), "actions": (R, T, N, N), "windows": (windows, len(CHANNELS), N, N),
              "x0": (R, n_x), "run_plant": (R,)}
    if cfg.policy == "setpoint":
        shapes["setpoints"] = (R, T + 1, N, N)
    return {"path": str(out), "shapes": shapes, "windows": windows, "seconds": seconds,
            "windows_per_s": windows / seconds, "plants": [p.stability for p in plants],
            "bytes": out.stat().st_size, "config": json.loads(json.dumps(cfgd))}
