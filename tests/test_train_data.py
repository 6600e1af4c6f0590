"""diffusion.data: windows from a schema-1 file, split by run, train-split normalisation, file checks."""

import h5py
import numpy as np
import pytest

from _tiny_data import write_tiny_dataset
from datagen.schema import CHANNELS
from datagen.errors import InputError
from diffusion.data import check_file, load_data
from diffusion.presets import check_grid, make_unet


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("d") / "tiny.h5", runs=10, steps=12, grid=8, setpoints=True)


def _arrays(path):
    with h5py.File(path, "r") as f:
        return f["states"][...], f["actions"][...], f["setpoints"][...], f["windows"][...]


def test_windows_match_file_and_split_is_by_run(tiny):
    S, A, SP, W = _arrays(tiny)
    d = load_data(tiny, target="s_next", val_fraction=0.2, seed=3)
    assert d.channels == CHANNELS and d.grid == 8
    assert len(d.val_runs) == 2 and len(d.train_runs) == 8
    assert not set(d.val_runs) & set(d.train_runs)
    assert len(d.train) == 8 * 11 and len(d.val) == 2 * 11
    # run-major windows of the file, row r*(T-1) + (t-1)
    x = d.train.__getitems__(np.arange(len(d.train))).numpy()
    r, t = d.train.index(np.arange(len(d.train)))
    assert np.array_equal(x, W[r * 11 + (t - 1)])
    assert set(r.tolist()) == set(d.train_runs.tolist())
    rv, _ = d.val.index(np.arange(len(d.val)))
    assert set(rv.tolist()) == set(d.val_runs.tolist())
    # normalisation from the training runs only
    np.testing.assert_allclose(d.mean, x.astype(np.float64).mean(axis=(0, 2, 3)), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d.std, x.astype(np.float64).std(axis=(0, 2, 3)), rtol=1e-9)
    step = np.abs(S[r, t + 1] - S[r, t]).astype(np.float64)
    assert d.step_p95 == pytest.approx(np.percentile(step, 95), rel=1e-6)


def test_first_weight_repeats_each_training_runs_first_window_and_nothing_else(tiny):
    """``first_weight`` K: each training run's first window (t = 1) K times per epoch, its other windows once, the
    same windows as K = 1; validation windows and the normalisation are those of K = 1; a bad K is refused."""
    one = load_data(tiny, target="s_next", val_fraction=0.2, seed=3)
    three = load_data(tiny, target="s_next", val_fraction=0.2, seed=3, first_weight=3)
    assert len(three.train) == 8 * (11 + 2) and len(three.val) == len(one.val)
    r, t = three.train.index(np.arange(len(three.train)))
    for run in one.train_runs:
        steps = t[r == run]
        assert (steps == 1).sum() == 3 and sorted(set(steps.tolist())) == list(range(1, 12))
        assert all((steps == k).sum() == 1 for k in range(2, 12))
    np.testing.assert_array_equal(three.train.__getitems__(np.arange(3)).numpy(),
                                  np.repeat(one.train.__getitems__(np.arange(1)).numpy(), 3, axis=0))
    np.testing.assert_array_equal(three.mean, one.mean)
    np.testing.assert_array_equal(three.std, one.std)
    for bad in (0, 1.5, 3.0, True, None):
        with pytest.raises(InputError, match="first-weight must be an integer >= 1"):
            load_data(tiny, first_weight=bad)


def test_targets_and_history(tiny):
    S, A, SP, _ = _arrays(tiny)
    auto = load_data(tiny)  # the file has setpoints: auto -> setpoint
    assert auto.target == "setpoint"
    x = auto.train.__getitems__(np.arange(len(auto.train))).numpy()
    r, t = auto.train.index(np.arange(len(auto.train)))
    assert np.array_equal(x[:, 4], SP[r, t + 1]) and not np.array_equal(x[:, 4], S[r, t + 1])
    mix = load_data(tiny, target="mix")
    xm = mix.train.__getitems__(np.arange(len(mix.train))).numpy()
    is_sp = np.all(xm[:, 4] == SP[r, t + 1], axis=(1, 2))
    is_s = np.all(xm[:, 4] == S[r, t + 1], axis=(1, 2))
    assert np.all(is_sp | is_s) and 0.3 < is_sp.mean() < 0.7
    h = load_data(tiny, history=2, target="s_next", in_memory=False)  # lazy h5py path
    assert h.channels == CHANNELS + ("s_prev2", "a_prev2", "s_prev3", "a_prev3")
    assert len(h.train) == len(h.train_runs) * (11 - 2)
    xh = h.train.__getitems__(np.arange(len(h.train))).numpy()
    r, t = h.train.index(np.arange(len(h.train)))
    assert t.min() == 3 and t.max() == 11
    for c, want in enumerate([S[r, t - 1], A[r, t - 1], S[r, t], A[r, t], S[r, t + 1],
                              S[r, t - 2], A[r, t - 2], S[r, t - 3], A[r, t - 3]]):
        assert np.array_equal(xh[:, c], want), h.channels[c]
    mem = load_data(tiny, history=2, target="s_next", in_memory=True)
    assert np.array_equal(mem.train.__getitems__(np.arange(len(mem.train))).numpy(), xh)


def _bad_file(tmp_path, kind):
    p = write_tiny_dataset(tmp_path / f"{kind}.h5", runs=3, steps=5, grid=4)
    with h5py.File(p, "a") as f:
        if kind == "schema":
            f.attrs["schema_version"] = 3
        elif kind == "dtype":
            s = f["states"][...]
            del f["states"]
            f.create_dataset("states", data=s.astype(np.float64))
        elif kind == "shape":
            del f["actions"]
            f.create_dataset("actions", data=np.zeros((3, 4, 4, 4), np.float32))
        elif kind == "nan":
            f["states"][1, 2, 0, 0] = np.nan
        elif kind == "windows":
            f["windows"][0, 1] = 1.0  # a_{t-1} taken one step late, as the old notebooks did
    return p


@pytest.mark.parametrize("kind, message", [
    ("schema", "schema_version 3, this code reads 1 and 2"),
    ("dtype", "'states' is float64, expected float32"),
    ("shape", "'actions' has shape (3, 4, 4, 4), expected (3, 5, 4, 4)"),
    ("nan", "'states' holds NaN or Inf (run 1)"),
    ("windows", "'windows'[0] is not"),
])
def test_bad_files_raise_one_line(tmp_path, kind, message):
    with pytest.raises(InputError) as err:
        check_file(_bad_file(tmp_path, kind))
    assert message in str(err.value) and "\n" not in str(err.value)


def test_missing_text_and_truncated_files(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        check_file(tmp_path / "nope.h5")
    (tmp_path / "t.h5").write_text("states,actions\n1,2\n")
    with pytest.raises(InputError, match="not an HDF5 file"):
        check_file(tmp_path / "t.h5")
    p = write_tiny_dataset(tmp_path / "cut.h5", runs=3, steps=5, grid=4)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="truncated or corrupt") as err:
        check_file(p)
    assert "\n" not in str(err.value)


def test_target_setpoint_needs_setpoints_and_history_needs_steps(tmp_path):
    p = write_tiny_dataset(tmp_path / "nosp.h5", runs=3, steps=5, grid=4)
    assert load_data(p).target == "s_next"
    with pytest.raises(InputError, match="needs 'setpoints' in the file"):
        load_data(p, target="setpoint")
    with pytest.raises(InputError, match="no window with history 4"):
        load_data(p, history=4)


def test_presets_fit_grid_or_name_one_that_does():
    check_grid("paper", 32)
    with pytest.raises(InputError, match=r"preset 'paper' needs a grid size divisible by 32, got N=16; use --preset tiny or small"):
        check_grid("paper", 16)
    unet = make_unet("tiny", 9, 6)
    assert (unet.config.in_channels, unet.config.out_channels, unet.config.block_out_channels) == (9, 9, (32, 64))


def test_reads_a_file_from_the_real_generator(tmp_path):
    """datagen.generate's output (virtual `windows`, setpoints) passes the checks and gives its windows."""
    from datagen.generate import GenerateConfig, generate

    path = tmp_path / "gen.h5"
    generate(GenerateConfig(topology="independent", family="gain", grid=4, runs=6, steps=6, seed=1,
                            policy="setpoint", out=str(path)))
    info = check_file(path)
    assert (info.runs, info.steps, info.grid, info.has_setpoints) == (6, 6, 4, True)
    d = load_data(path, target="s_next")
    with h5py.File(path, "r") as f:
        W = f["windows"][...]
    r, t = d.train.index(np.arange(len(d.train)))
    assert np.array_equal(d.train.__getitems__(np.arange(len(d.train))).numpy(), W[r * 5 + (t - 1)])
    assert load_data(path).target == "setpoint"
