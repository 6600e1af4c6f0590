"""The HDF5 layout of a dataset (DESIGN §3), and the one writer every dataset file goes through.

Schema 1, one file (``--single-file``): ``states`` (R, T+1, N, N), ``actions`` (R, T, N, N), ``setpoints``
(R, T+1, N, N, setpoint policy only), ``x0`` (R, n_x) float32 and ``run_plant`` (R,) int32 are ordinary
chunked datasets with a Fletcher-32 checksum per chunk; ``windows`` (R·(T-1), 5, N, N) is a virtual dataset
over ``states`` and ``actions`` of the same file; ``plants/<p>/`` and the attributes describe the plants
and the config.

Schema 2, a root and its shards (the default)::

    <out>                       root: attributes, plants/, and virtual states, actions, setpoints, x0,
                                run_plant, windows over the shards (relative file names)
    <out>.shards/shard-<k>.h5   runs start_k … stop_k - 1: the same per-run datasets and checksums, and
                                its own windows, with attributes shard, start, stop, key

Shard k holds runs ``[k·S, min(R, (k+1)·S))``, S the runs per shard (``generate.shard_size``), a function
of the config alone: never of the worker count. Each shard is written where it is computed, under a
temporary name in ``<out>.shards/`` renamed when whole; the root is written last and renamed into place, so
its appearance commits the dataset. The virtual datasets name their shards relative to the root's folder
(``d.h5.shards/shard-00000.h5``), and HDF5 resolves such names next to the root: the root and its
``.shards`` folder may move together. A virtual dataset reads a missing source as its fill value (NaN for
floats, -1 for ``run_plant``), so readers check that every shard exists (``missing_shards``). A shard's
``key`` is a digest of everything that fixes its arrays (``shard_key``); a rerun keeps a shard only when
its key, range and every checksum agree (``shard_is_complete``).

Every file here is written by ``atomic_h5``: a temporary name in the same folder, flushed, closed, renamed.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from .outputs import FailSafeFile, atomic_path
from .schema import CHANNELS, SCHEMA_VERSION, SINGLE_FILE_SCHEMA
from .provenance import git_commit, provenance

__all__ = ["PER_RUN", "KEY_EXCLUDES", "ShardTarget", "shard_folder", "shard_name", "shard_key", "shard_target",
           "array_shapes", "create_arrays", "windows_layout", "atomic_h5", "write_plant", "write_shard", "shard_is_complete", "write_root",
           "write_single_file", "missing_shards", "remove_stale"]

PER_RUN: tuple[str, ...] = ("states", "actions", "setpoints", "x0", "run_plant")
"""The per-run datasets (leading axis R), in the order they are written."""

KEY_EXCLUDES: tuple[str, ...] = ("out", "runs", "workers", "executor", "scheduler", "dask_processes", "overwrite",
                                 "single_file")
"""Config fields that never change a shard's arrays or bytes: where and how it is computed, where the root goes,
and R (run r's arrays depend on r alone; a shard's range is checked on its own), so growing R keeps full shards."""

_KEY_PACKAGES = ("numpy", "scipy", "control", "setpoint-diffusion")
_SHARD_RE = re.compile(r"^shard-(\d+)\.h5$")
_TMP_RE = re.compile(r"^\.shard-\d+\.h5\.(\d+)\.tmp$")


def shard_folder(out: str | os.PathLike) -> Path:
    """``<out>.shards``, next to the root file."""
    out = Path(out)
    return out.with_name(out.name + ".shards")


def shard_name(k: int) -> str:
    """File name of shard k inside the shard folder, e.g. ``shard-00003.h5``."""
    return f"shard-{k:05d}.h5"


def shard_key(cfg: dict, shard_runs: int) -> str:
    """Digest of what fixes a shard's arrays: the config (less ``KEY_EXCLUDES``, with the resolved runs per
    shard), the numerical package versions and the git commit of the code."""
    from importlib import metadata

    fields = {k: v for k, v in cfg.items() if k not in KEY_EXCLUDES}
    fields["shard_runs"] = int(shard_runs)
    versions = {}
    for name in _KEY_PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    blob = json.dumps({"config": fields, "versions": versions, "git_commit": git_commit()}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


def array_shapes(cfg: dict, n_x: int, runs: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """Name -> (shape, dtype) of the per-run datasets of ``runs`` runs of config ``cfg``."""
    T, N = cfg["steps"], cfg["grid"]
    out = {"states": ((runs, T + 1, N, N), np.float32), "actions": ((runs, T, N, N), np.float32)}
    if cfg["policy"] == "setpoint":
        out["setpoints"] = ((runs, T + 1, N, N), np.float32)
    out.update(x0=((runs, n_x), np.float32), run_plant=((runs,), np.int32))
    return out


def create_arrays(f: h5py.File, cfg: dict, n_x: int, runs: int) -> dict[str, h5py.Dataset]:
    """Create the per-run datasets of ``runs`` runs in ``f``: the one place that fixes chunks and filters.

    ``states``/``actions``/``setpoints`` are chunked one run by up to about 1 MiB of steps, with the config's
    compression; every dataset carries a Fletcher-32 checksum per chunk (HDF5 refuses a corrupted read).
    Chunks of the big arrays never span runs, so a shard's chunks are the root's chunks, byte for byte.
    """
    T, N = cfg["steps"], cfg["grid"]
    comp = {"none": {}, "lzf": {"compression": "lzf"}, "gzip": {"compression": "gzip", "compression_opts": 4}}
    comp = {**comp[cfg["compression"]], "fletcher32": True}
    tchunk = max(1, min(T + 1, (1 << 18) // (N * N)))  # about 1 MiB of float32 per chunk at most
    out = {}
    for name, (shape, dtype) in array_shapes(cfg, n_x, runs).items():
        if name in ("states", "actions", "setpoints"):
            out[name] = f.create_dataset(name, shape, dtype, chunks=(1, min(tchunk, shape[1]), N, N), **comp)
        elif name == "x0":
            out[name] = f.create_dataset(name, shape, dtype, chunks=(min(runs, max(1, (1 << 18) // n_x)), n_x),
                                         fletcher32=True)
        else:
            out[name] = f.create_dataset(name, shape, dtype, chunks=(min(runs, 1 << 16),), fletcher32=True)
    return out


def windows_layout(T: int, N: int, sources: list[tuple[str, int, int]]) -> h5py.VirtualLayout:
    """Virtual (R·(T-1), 5, N, N) ``windows`` over ``states``/``actions`` of ``sources``.

    ``sources``: (file name, start, stop) per file holding runs start … stop-1 (``"."`` is this file, whose
    runs then start at 0). ``windows[r·(T-1) + t-1, c]`` is ``states[r, t-1]``, ``actions[r, t-1]``,
    ``states[r, t]``, ``actions[r, t]``, ``states[r, t+1]`` for c = 0…4: five regular-hyperslab mappings
    per file, each pairing n blocks of T-1 consecutive steps with n·(T-1) consecutive windows (row-major).
    """
    R = max(stop for _, _, stop in sources)
    layout = h5py.VirtualLayout(shape=(R * (T - 1), len(CHANNELS), N, N), dtype=np.float32)
    for name, start, stop in sources:
        n = stop - start
        s = h5py.VirtualSource(name, "states", shape=(n, T + 1, N, N))
        a = h5py.VirtualSource(name, "actions", shape=(n, T, N, N))
        rows = slice(start * (T - 1), stop * (T - 1))
        for c, src in enumerate((s[:, 0:T - 1], a[:, 0:T - 1], s[:, 1:T], a[:, 1:T], s[:, 2:T + 1])):
            layout[rows, c] = src
    return layout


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


def _flush(datasets: dict[str, h5py.Dataset]) -> None:
    """Flush datasets while their handles are open: a write that fails (a full disk) raises here. A dataset
    closed with chunks still cached would write them on close, where HDF5 only prints the error."""
    for dset in datasets.values():
        dset.flush()


@contextmanager
def atomic_h5(final: str | os.PathLike) -> Iterator[h5py.File]:
    """Open a new HDF5 file under a temporary name next to ``final``; rename it onto ``final`` when the
    block ends without error, else remove it. A file under the final name is always whole."""
    final = Path(final)
    tmp = atomic_path(final)
    try:
        raw = FailSafeFile(tmp)  # HDF5 never sees a failed write: it would crash at exit (datagen.outputs)
        f = h5py.File(raw, "w")
        try:
            yield f
            f.flush()
            if raw.failed is not None:
                raise raw.failed
        except BaseException:
            _abandon(f, tmp)
            raw.close()
            raise
        f.close()
        raw.close()
        if raw.failed is not None:
            raise raw.failed
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_plant(group: h5py.Group, plant) -> None:
    """Store one plant as DESIGN §3: cell matrices, coupling in COO (``u[W_row] += W_val · y[W_col]``), attrs.

    Attributes include ``stability`` (what decided it), ``spectral_radius_bound`` (the certified bound that
    did, or the exact radius) and ``spectral_radius`` where the build computed it exactly
    (``Plant.built_radius``: independent, mimo and higher-order coupled grids).
    """
    for name in ("cell_A", "cell_B", "cell_C", "cell_D"):
        group.create_dataset(name, data=getattr(plant, name))
    W = plant.W.tocoo()
    group.create_dataset("W_row", data=W.row.astype(np.int32))
    group.create_dataset("W_col", data=W.col.astype(np.int32))
    group.create_dataset("W_val", data=W.data.astype(np.float64))
    group.attrs.update({"topology": plant.topology, "family": plant.family, "dt": plant.dt, "block": plant.block,
                        "N": plant.N, "coupling": plant.coupling, "boundary": plant.boundary,
                        "spectral_radius_bound": plant.radius_bound, "stability": plant.stability})
    if plant.built_radius is not None:  # where the build computed it (not a later first use: same bytes)
        group.attrs["spectral_radius"] = plant.built_radius


def _key_config(cfg: dict) -> dict:
    return {k: v for k, v in cfg.items() if k not in KEY_EXCLUDES}


@dataclass(frozen=True)
class ShardTarget:
    """Where and how a worker writes shards (built once by ``shard_target``, sent with every task)."""

    folder: str
    """Absolute path of the shard folder (on a filesystem every worker sees)."""
    key: str
    """``shard_key`` of the config."""
    n_x: int
    """State size of the plants (``x0`` is (n, n_x))."""
    attrs: dict
    """Attributes of every shard: schema, channels, N, T, key, and the provenance of the config less
    ``KEY_EXCLUDES`` (so a shard's bytes never depend on who computed it)."""


def shard_target(cfg: dict, out: str | os.PathLike, shard_runs: int, n_x: int) -> ShardTarget:
    """The ``ShardTarget`` of config ``cfg`` writing the dataset ``out``."""
    key = shard_key(cfg, shard_runs)
    attrs = {"schema_version": SCHEMA_VERSION, "channels": list(CHANNELS), "N": cfg["grid"], "T": cfg["steps"],
             "key": key, **provenance(cfg["seed"], {**_key_config(cfg), "shard_runs": int(shard_runs)})}
    return ShardTarget(str(shard_folder(out).resolve()), key, int(n_x), attrs)


def write_shard(target: ShardTarget, k: int, shard: dict, cfg: dict) -> int:
    """Write shard k (``datagen.shards.simulate_shard``'s dict) as ``shard-<k>.h5`` in ``target.folder``, under
    a temporary name renamed when whole; returns its size in bytes. Attributes: ``target.attrs`` and
    ``shard``, ``start``, ``stop``."""
    final = Path(target.folder) / shard_name(k)
    start, n = int(shard["start"]), int(shard["run_plant"].shape[0])
    T, N = cfg["steps"], cfg["grid"]
    with atomic_h5(final) as f:
        f.attrs.update(target.attrs)
        f.attrs.update({"shard": int(k), "start": start, "stop": start + n})
        ds = create_arrays(f, cfg, target.n_x, n)
        for name, dset in ds.items():
            dset[...] = shard[name]
        _flush(ds)
        f.create_virtual_dataset("windows", windows_layout(T, N, [(".", 0, n)]))
    return final.stat().st_size


def shard_is_complete(path: str | os.PathLike, cfg: dict, key: str, start: int, stop: int, n_x: int) -> bool:
    """Whether ``path`` is a whole shard of runs ``start … stop-1`` of ``cfg`` made with ``key``: attributes and
    shapes agree, and every chunk reads back (Fletcher-32 verified by HDF5) with finite values."""
    path = Path(path)
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            a = f.attrs
            if a.get("key") != key or int(a.get("start", -1)) != start or int(a.get("stop", -1)) != stop:
                return False
            for name, (shape, dtype) in array_shapes(cfg, n_x, stop - start).items():
                ds = f.get(name)
                if not isinstance(ds, h5py.Dataset) or ds.shape != shape or ds.dtype != dtype:
                    return False
                step = max(1, (16 << 20) // max(1, ds[:1].nbytes))
                for i in range(0, shape[0], step):
                    block = ds[i:i + step]
                    if block.dtype.kind == "f" and not np.isfinite(block).all():
                        return False
    except (OSError, KeyError, ValueError, TypeError):  # unreadable, truncated, or a checksum failed
        return False
    return True


def _root_attrs(f: h5py.File, cfg: dict, plants: list, version: int) -> None:
    f.attrs.update({"schema_version": version, "channels": list(CHANNELS), "N": cfg["grid"], "T": cfg["steps"],
                    "dt": cfg["dt"], "topology": cfg["topology"], "family": cfg["family"], "policy": cfg["policy"],
                    "n_x": plants[0].n_x, "plants": cfg["plants"]})
    f.attrs.update(provenance(cfg["seed"], cfg))
    for p, plant in enumerate(plants):
        write_plant(f.create_group(f"plants/{p}"), plant)


def write_root(out: str | os.PathLike, cfg: dict, plants: list, ranges: list[tuple[int, int]], key: str) -> None:
    """Write the schema-2 root ``out``: attributes, plants and virtual datasets over the shards of ``ranges``
    (shard k = ``ranges[k]``) in ``<out>.shards``, named relative to the root's folder; renamed into place last."""
    out = Path(out)
    rel = shard_folder(out).name
    T, N, R = cfg["steps"], cfg["grid"], cfg["runs"]
    names = [f"{rel}/{shard_name(k)}" for k in range(len(ranges))]
    with atomic_h5(out) as f:
        _root_attrs(f, cfg, plants, SCHEMA_VERSION)
        f.attrs.update({"shards": len(ranges), "shard_folder": rel, "shard_key": key})
        for name, (shape, dtype) in array_shapes(cfg, plants[0].n_x, R).items():
            layout = h5py.VirtualLayout(shape=shape, dtype=dtype)
            for src, (start, stop) in zip(names, ranges):
                layout[start:stop] = h5py.VirtualSource(src, name, shape=(stop - start,) + shape[1:])
            f.create_virtual_dataset(name, layout, fillvalue=-1 if dtype == np.int32 else np.nan)
        f.create_virtual_dataset("windows", windows_layout(T, N, [(s, a, b) for s, (a, b) in zip(names, ranges)]),
                                 fillvalue=np.nan)


def _copy_chunks(src: h5py.Dataset, dst: h5py.Dataset, start: int) -> None:
    """Copy every stored chunk of ``src`` into ``dst`` at run offset ``start``, as stored (compressed, with
    its checksum), memory one chunk. Valid because both have the same chunk shape, one run deep."""
    for i in range(src.id.get_num_chunks()):
        info = src.id.get_chunk_info(i)
        mask, data = src.id.read_direct_chunk(info.chunk_offset)
        dst.id.write_direct_chunk((start + info.chunk_offset[0],) + tuple(info.chunk_offset[1:]), data, mask)


def write_single_file(out: str | os.PathLike, cfg: dict, plants: list, ranges: list[tuple[int, int]]) -> None:
    """Write the schema-1 file ``out`` by copying the shards of ``ranges`` in (memory: one shard)."""
    folder = shard_folder(out)
    T, N, R = cfg["steps"], cfg["grid"], cfg["runs"]
    with atomic_h5(out) as f:
        _root_attrs(f, cfg, plants, SINGLE_FILE_SCHEMA)
        ds = create_arrays(f, cfg, plants[0].n_x, R)
        for k, (start, stop) in enumerate(ranges):
            with h5py.File(folder / shard_name(k), "r") as sh:
                for name, dset in ds.items():
                    if dset.chunks[0] == 1 and sh[name].chunks == dset.chunks:
                        _copy_chunks(sh[name], dset, start)
                    else:
                        dset[start:stop] = sh[name][...]
        _flush(ds)
        f.create_virtual_dataset("windows", windows_layout(T, N, [(".", 0, R)]))


def missing_shards(f: h5py.File, path: str | os.PathLike) -> list[str]:
    """Source files named by the virtual datasets of the open file ``f`` (at ``path``) that do not exist.

    Relative names are resolved against the folder of ``path``, as HDF5 does."""
    base = Path(path).resolve().parent
    missing: list[str] = []
    for name in PER_RUN + ("windows",):
        ds = f.get(name)
        if not isinstance(ds, h5py.Dataset) or not ds.is_virtual:
            continue
        for m in ds.virtual_sources():
            if m.file_name == "." or m.file_name in missing:
                continue
            if not (base / m.file_name).is_file():
                missing.append(m.file_name)
    return missing


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale(folder: str | os.PathLike, shards: int) -> None:
    """Remove from a shard folder what no root of ``shards`` shards refers to: shards numbered ``shards`` and
    above (from an earlier, bigger config) and temporary files whose writing process is gone."""
    folder = Path(folder)
    for p in folder.iterdir():
        m, t = _SHARD_RE.match(p.name), _TMP_RE.match(p.name)
        if (m and int(m.group(1)) >= shards) or (t and not _pid_alive(int(t.group(1)))):
            p.unlink(missing_ok=True)
