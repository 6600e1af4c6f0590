"""The dataset file of DESIGN §3: layout, windows, stored plants, determinism across workers/executors."""

import json

import h5py
import numpy as np
import pytest
import scipy.sparse as sp

from datagen.generate import GenerateConfig, generate
from datagen.plant import assemble
from datagen.schema import CHANNELS, SCHEMA_VERSION
from datagen.errors import InputError


def _cfg(tmp_path, name="d.h5", **kw):
    base = dict(topology="diffusion", grid=8, runs=12, steps=9, plants=2, seed=3, out=str(tmp_path / name))
    base.update(kw)
    return GenerateConfig(**base)


def _arrays(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in ("states", "actions", "setpoints", "x0", "run_plant", "windows") if k in f}


def test_file_layout_matches_design(tmp_path):
    cfg = _cfg(tmp_path, policy="setpoint", scenario="varying", family="second-order")
    summary = generate(cfg)
    R, T, N = 12, 9, 8
    with h5py.File(cfg.out, "r") as f:
        expect = {"states": (R, T + 1, N, N), "actions": (R, T, N, N), "setpoints": (R, T + 1, N, N),
                  "windows": (R * (T - 1), 5, N, N), "x0": (R, 2 * N * N)}
        for name, shape in expect.items():
            assert f[name].shape == shape and f[name].dtype == np.float32, name
        assert f["run_plant"].dtype == np.int32 and list(f["run_plant"][...]) == [r % 2 for r in range(R)]
        assert f["windows"].is_virtual
        a = f.attrs
        assert a["schema_version"] == SCHEMA_VERSION and tuple(a["channels"]) == CHANNELS
        assert (a["N"], a["T"], a["dt"], a["topology"], a["family"], a["seed"]) == (N, T, 0.1, "diffusion",
                                                                                    "second-order", 3)
        assert json.loads(a["config"])["runs"] == R and "numpy" in json.loads(a["versions"])
        assert sorted(f["plants"]) == ["0", "1"]
        g = f["plants/1"]
        assert g["cell_A"].shape == (N * N, 2, 2) and g["cell_B"].shape == (N * N, 2, 1)
        assert g["cell_C"].shape == (N * N, 1, 2) and not g["cell_D"][...].any()
        assert (g.attrs["topology"], g.attrs["dt"], g.attrs["block"]) == ("diffusion", 0.1, 1)
        assert not np.array_equal(f["plants/0/cell_A"][...], g["cell_A"][...])  # two different plants
    assert summary["windows"] == R * (T - 1) and summary["windows_per_s"] > 0


def test_windows_equal_their_slices(tmp_path):
    cfg = _cfg(tmp_path, topology="random", runs=7, steps=6)
    generate(cfg)
    d = _arrays(cfg.out)
    s, a, w = d["states"], d["actions"], d["windows"]
    T = 6
    for r in range(7):
        for t in range(1, T):
            expect = np.stack([s[r, t - 1], a[r, t - 1], s[r, t], a[r, t], s[r, t + 1]])
            assert np.array_equal(w[r * (T - 1) + t - 1], expect)
    assert np.abs(w[:, 2] - w[:, 4]).max() > 1e-3  # s and s_next differ: not a degenerate file


def test_stored_plant_reproduces_states(tmp_path):
    cfg = _cfg(tmp_path, topology="random", family="gain", subsystem_block=2, input_block=2, state_block=4,
               compression="gzip")
    generate(cfg)
    d = _arrays(cfg.out)
    with h5py.File(cfg.out, "r") as f:
        p = int(d["run_plant"][5])
        g = f[f"plants/{p}"]
        K = g["cell_A"].shape[0]
        W = sp.coo_matrix((g["W_val"][...], (g["W_row"][...], g["W_col"][...])), shape=(K, K))
        Abar, Bbar, Cbar = assemble(g["cell_A"][...], g["cell_B"][...], g["cell_C"][...], W, 8, int(g.attrs["block"]))
        assert K == 16 and W.nnz == 16 and not np.any(W.row == W.col)
    x = d["x0"][5].astype(np.float64)
    for t in range(cfg.steps):
        np.testing.assert_allclose(Cbar @ x, d["states"][5, t].ravel(), rtol=1e-5, atol=1e-5)
        x = Abar @ x + Bbar @ d["actions"][5, t].astype(np.float64).ravel()
    a = d["actions"]
    assert np.all(a[:, :, 0::2, 0::2] == a[:, :, 1::2, 1::2])  # input block 2
    s = d["states"]
    assert np.all(s[:, :, 0::2, 0::2] == s[:, :, 1::2, 1::2])  # a subsystem fills its 2x2 patch


def test_setpoint_policy_file(tmp_path):
    cfg = _cfg(tmp_path, topology="independent", family="gain", policy="setpoint", scenario="constant", runs=6,
               steps=40, noise=0.0)
    generate(cfg)
    d = _arrays(cfg.out)
    assert not d["actions"][:, 0].any()  # a_0 = 0 probe
    assert d["actions"].min() >= -1 and d["actions"].max() <= 1
    err = np.abs(d["states"][:, -5:] - d["setpoints"][:, -5:]).mean()
    assert err < 0.01 * np.abs(d["setpoints"]).mean()  # noise-free oracle tracking has settled


def test_same_seed_same_arrays_any_worker_count(tmp_path):
    kw = dict(topology="mimo", family="first-order", policy="setpoint", scenario="varying", runs=30, steps=8,
              plants=3, shard_runs=4)
    runs = {"w1": generate(_cfg(tmp_path, "w1.h5", workers=1, **kw)),
            "w2": generate(_cfg(tmp_path, "w2.h5", workers=2, **kw)),
            "dask": generate(_cfg(tmp_path, "dk.h5", workers=2, executor="dask", dask_processes=False, **kw))}
    arrays = {k: _arrays(v["path"]) for k, v in runs.items()}
    for k in ("states", "actions", "setpoints", "x0", "run_plant", "windows"):
        assert np.array_equal(arrays["w1"][k], arrays["w2"][k]), k
        assert np.array_equal(arrays["w1"][k], arrays["dask"][k]), k
    other = _arrays(generate(_cfg(tmp_path, "s4.h5", **{**kw, "shard_runs": 4}, seed=4))["path"])
    assert not np.allclose(other["states"], arrays["w1"]["states"])


@pytest.mark.slow
def test_dask_process_cluster_same_arrays(tmp_path):
    kw = dict(topology="random", runs=20, steps=8, shard_runs=3)
    a = _arrays(generate(_cfg(tmp_path, "a.h5", **kw))["path"])
    b = _arrays(generate(_cfg(tmp_path, "b.h5", workers=2, executor="dask", **kw))["path"])
    for k in a:
        assert np.array_equal(a[k], b[k]), k


@pytest.mark.parametrize("compression", ["lzf", "gzip"])
def test_compression_keeps_arrays(tmp_path, compression):
    plain = _arrays(generate(_cfg(tmp_path, "n.h5", runs=6))["path"])
    cfg = _cfg(tmp_path, "c.h5", runs=6, compression=compression)
    generate(cfg)
    with h5py.File(tmp_path / "c.h5.shards" / "shard-00000.h5", "r") as f:  # the root's states are virtual
        assert f["states"].compression == compression and f["states"].fletcher32
    packed = _arrays(cfg.out)
    for k in plain:
        assert np.array_equal(plain[k], packed[k]), k


def test_bad_config_writes_nothing(tmp_path):
    with pytest.raises(InputError, match="input block size 3 must be a power of two dividing the grid size 8"):
        generate(_cfg(tmp_path, input_block=3))
    with pytest.raises(InputError, match="spectral radius"):
        generate(_cfg(tmp_path, topology="random", coupling=10.0))
    assert list(tmp_path.iterdir()) == []
    generate(_cfg(tmp_path))
    with pytest.raises(InputError, match="exists; pass --overwrite"):
        generate(_cfg(tmp_path))
    generate(_cfg(tmp_path, overwrite=True, seed=9))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5", "d.h5.shards"]  # no temporary left behind
    assert sorted(p.name for p in (tmp_path / "d.h5.shards").iterdir()) == ["shard-00000.h5"]


def test_dask_scheduler_address(tmp_path):
    """--scheduler ADDRESS: shards go to an already running cluster; arrays as with one local worker."""
    from dask.distributed import LocalCluster

    kw = dict(topology="independent", family="gain", runs=10, steps=6, shard_runs=3)
    ref = _arrays(generate(_cfg(tmp_path, "ref.h5", **kw))["path"])
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        got = _arrays(generate(_cfg(tmp_path, "sched.h5", executor="dask", scheduler=cluster.scheduler_address,
                                    **kw))["path"])
    for k in ref:
        assert np.array_equal(ref[k], got[k]), k
