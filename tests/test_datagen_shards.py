"""Schema 2 (issue 15): shards written where they are computed, a root of virtual datasets over them, resume,
a moved pair, ``--single-file``, and a real dask cluster (scheduler and two workers started by the test).

What a user would notice, each asserted:
- the root names its shards relative to its own folder and reads the same arrays as a one-file dataset;
- the root and its ``.shards`` folder moved together still read (from any working directory); a root
  without its shards is refused in one line, never read as NaNs;
- a shard with a flipped bit is refused by the readers, and a rerun computes that shard again and only it;
  shards of another config are never kept;
- ``python -m datagen --executor dask --scheduler tcp://127.0.0.1:PORT`` on a real cluster of two
  ``dask worker`` processes (running in another folder) gives the arrays of the one-process run (marked
  slow: ``pytest -m slow tests/test_datagen_shards.py``).
The SIGKILL-then-resume test, with a different worker count on the rerun, is in ``tests/test_faults.py``.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from datagen.__main__ import main
from datagen.generate import GenerateConfig, generate
from datagen.layout import PER_RUN, shard_folder
from datagen.schema import SCHEMA_VERSION, SINGLE_FILE_SCHEMA
from datagen.errors import InputError
from diffusion.data import check_file, load_data

NAMES = PER_RUN + ("windows",)


def _cfg(out, **kw):
    base = dict(topology="diffusion", grid=8, runs=12, steps=9, plants=2, seed=3, shard_runs=5, policy="setpoint",
                out=str(out))
    base.update(kw)
    return GenerateConfig(**base)


def _arrays(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in NAMES if k in f}


def _assert_same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k]), k


def _flip_bit(path: Path, name: str = "states", chunk: int = 3) -> None:
    with h5py.File(path, "r") as f:
        offset = f[name].id.get_chunk_info(chunk).byte_offset
    raw = bytearray(path.read_bytes())
    raw[offset + 100] ^= 0x01
    path.write_bytes(bytes(raw))


def test_root_over_shards_reads_as_the_single_file(tmp_path):
    s2 = generate(_cfg(tmp_path / "d.h5"))
    s1 = generate(_cfg(tmp_path / "one.h5", single_file=True, workers=2))
    assert (s2["schema_version"], s2["shards"], s2["computed"], s2["kept"]) == (SCHEMA_VERSION, 3, 3, 0)
    assert s1["schema_version"] == SINGLE_FILE_SCHEMA and not shard_folder(tmp_path / "one.h5").exists()
    folder = tmp_path / "d.h5.shards"
    assert sorted(p.name for p in folder.iterdir()) == ["shard-00000.h5", "shard-00001.h5", "shard-00002.h5"]
    with h5py.File(tmp_path / "d.h5", "r") as f:
        assert f.attrs["schema_version"] == 2 and f.attrs["shards"] == 3 and sorted(f["plants"]) == ["0", "1"]
        for name in NAMES:
            assert f[name].is_virtual, name
        names = sorted({m.file_name for m in f["states"].virtual_sources()})
        assert names == [f"d.h5.shards/shard-0000{k}.h5" for k in range(3)]  # relative to the root's folder
        key = f.attrs["shard_key"]
    for k, (start, stop) in enumerate([(0, 5), (5, 10), (10, 12)]):
        with h5py.File(folder / f"shard-0000{k}.h5", "r") as sh:
            assert (sh.attrs["start"], sh.attrs["stop"], sh.attrs["key"]) == (start, stop, key)
            assert all(sh[n].fletcher32 for n in PER_RUN) and sh["states"].shape == (stop - start, 10, 8, 8)
    with h5py.File(tmp_path / "one.h5", "r") as f:
        assert f.attrs["schema_version"] == 1 and not f["states"].is_virtual and f["states"].fletcher32
    _assert_same(_arrays(tmp_path / "d.h5"), _arrays(tmp_path / "one.h5"))
    a, b = load_data(tmp_path / "d.h5", val_fraction=0.0), load_data(tmp_path / "one.h5", val_fraction=0.0)
    assert np.array_equal(a.train.run_windows(11), b.train.run_windows(11)) and np.array_equal(a.mean, b.mean)


def test_moved_pair_reads_and_a_root_alone_is_refused(tmp_path, monkeypatch):
    (tmp_path / "a").mkdir()
    generate(_cfg(tmp_path / "a" / "d.h5"))
    before = _arrays(tmp_path / "a" / "d.h5")
    moved = tmp_path / "elsewhere" / "deeper"
    moved.mkdir(parents=True)
    for name in ("d.h5", "d.h5.shards"):
        shutil.move(tmp_path / "a" / name, moved / name)
    monkeypatch.chdir(tmp_path / "a")  # neither the old nor the new folder: names resolve next to the root
    _assert_same(before, _arrays(moved / "d.h5"))
    assert check_file(moved / "d.h5").runs == 12
    shutil.move(moved / "d.h5", tmp_path / "d.h5")  # the root without its shards
    with pytest.raises(InputError, match=r"3 shard file\(s\) missing, e.g. 'd.h5.shards/shard-00000.h5'"):
        check_file(tmp_path / "d.h5")


def test_corrupt_shard_is_refused_and_recomputed_alone(tmp_path):
    out = tmp_path / "d.h5"
    generate(_cfg(out))
    ref = _arrays(out)
    shard = tmp_path / "d.h5.shards" / "shard-00001.h5"
    _flip_bit(shard)
    with pytest.raises(InputError, match="cannot be read, truncated or corrupt"):
        check_file(out)
    stamps = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in shard.parent.iterdir()}
    out.unlink()  # the dataset is rebuilt by rerunning its command
    again = generate(_cfg(out))
    assert (again["computed"], again["kept"]) == (1, 2)
    for name in ("shard-00000.h5", "shard-00002.h5"):  # kept: the very same files
        p = shard.parent / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamps[name]
    _assert_same(ref, _arrays(out))
    other = generate(_cfg(out, seed=4, overwrite=True))  # another config never reuses these shards
    assert (other["computed"], other["kept"]) == (3, 0)
    assert not np.allclose(_arrays(out)["states"], ref["states"])
    smaller = generate(_cfg(out, seed=4, runs=7, overwrite=True))  # run r depends on r alone: shard 0 is kept,
    assert (smaller["computed"], smaller["kept"]) == (1, 1)  # shard 1 now holds runs 5..6, shard 2 is gone
    assert sorted(p.name for p in shard.parent.iterdir()) == ["shard-00000.h5", "shard-00001.h5"]
    generate(_cfg(tmp_path / "x.h5", seed=4, runs=7))
    _assert_same(_arrays(out), _arrays(tmp_path / "x.h5"))


@pytest.mark.slow  # about 10 CPU-seconds: a LocalCluster of two worker processes
def test_dask_worker_processes_give_the_arrays_of_a_plain_process_mimo(tmp_path):
    """Dask worker processes run one BLAS thread (their nanny sets OMP_NUM_THREADS=1), a plain process one
    per core. Before shards ran with one BLAS thread everywhere, run 420 of this dense mimo config came out
    5e-10 apart; the arrays must not depend on where a shard ran."""
    from dask.distributed import LocalCluster

    kw = dict(topology="mimo", grid=32, runs=600, steps=5, plants=1, seed=0, shard_runs=40, policy="random")
    plain = generate(_cfg(tmp_path / "plain.h5", **kw))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        dk = generate(_cfg(tmp_path / "dask.h5", executor="dask", scheduler=cluster.scheduler_address, **kw))
    _assert_same(_arrays(plain["path"]), _arrays(dk["path"]))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=10)


@pytest.mark.slow  # about 11 CPU-seconds: four interpreters importing dask, and the plants built on each worker
def test_real_dask_cluster_two_workers_same_arrays(tmp_path):
    """``dask scheduler`` + two ``dask worker`` processes on localhost (bounded: idle and death timeouts, and
    stopped by the test); the workers run in another folder and write the shards themselves."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    wdir = tmp_path / "worker-cwd"
    wdir.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DASK_DISTRIBUTED__WORKER__DAEMON": "False"}
    log = open(tmp_path / "cluster.log", "w")
    procs = [subprocess.Popen([sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port",
                               str(port), "--no-dashboard", "--idle-timeout", "120"], cwd=wdir, env=env,
                              stdout=log, stderr=subprocess.STDOUT)]
    try:
        for i in range(2):
            procs.append(subprocess.Popen([sys.executable, "-m", "dask", "worker", address, "--nthreads", "1",
                                           "--no-nanny", "--no-dashboard", "--death-timeout", "60", "--name",
                                           f"w{i}", "--local-directory", str(wdir)], cwd=wdir, env=env,
                                          stdout=log, stderr=subprocess.STDOUT))
        from dask.distributed import Client

        deadline = time.time() + 60
        with Client(address, timeout="30s") as client:  # wait until both workers have joined
            while len(client.scheduler_info()["workers"]) < 2:
                assert time.time() < deadline and all(p.poll() is None for p in procs), \
                    (tmp_path / "cluster.log").read_text()[-3000:]
                time.sleep(0.1)
        argv = ["--topology", "random", "--grid", "8", "--runs", "24", "--steps", "12", "--plants", "2",
                "--seed", "7", "--shard-runs", "3", "--no-progress"]
        rel = Path("data") / "dask.h5"  # a relative --out: the workers get the absolute shard folder
        (tmp_path / "data").mkdir()
        res = subprocess.run([sys.executable, "-m", "datagen", *argv, "--out", str(rel), "--executor", "dask",
                              "--scheduler", address], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                             env=env)
        assert res.returncode == 0, res.stderr
        assert "8 shards" in res.stdout and "0 kept" in res.stdout
        with Client(address, timeout="30s") as client:  # both workers ran shard tasks (8 in all)
            done = client.run(lambda dask_worker: dask_worker.state.executed_count)
        assert len(done) == 2 and min(done.values()) >= 1 and sum(done.values()) >= 8, done
    finally:
        _stop(procs[1:])
        _stop(procs[:1])
        log.close()
    assert main([*argv, "--out", str(tmp_path / "one.h5")]) == 0  # the one-process run
    _assert_same(_arrays(tmp_path / "one.h5"), _arrays(tmp_path / "data" / "dask.h5"))
    assert all(p.poll() is not None for p in procs)
