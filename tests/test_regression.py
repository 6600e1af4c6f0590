"""The learned non-diffusion baseline (issue 12, item 4): plain regression of a_t from the other channels."""

import json
import subprocess
import sys

import numpy as np
import pytest

from _gain_data import write_gain_dataset
from datagen.errors import InputError
from diffusion.regression import RegressionConfig, RegressionController, load_controller, train_regression


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_gain_dataset(tmp_path_factory.mktemp("d") / "gain.h5", plants=4, runs=8, steps=30, grid=8, seed=0)


def _windows(path, n=400):
    import h5py

    with h5py.File(path, "r") as f:
        w = f["windows"][-n:]
    return w


def test_per_cell_mlp_recovers_the_action_of_gain_cells(data, tmp_path):
    """gain cells leave one free parameter, so a from the four channels is learnable (DESIGN §8: corr 0.99)."""
    out = train_regression(RegressionConfig(data=str(data), out=str(tmp_path / "mlp"), network="mlp", hidden=32,
                                            steps=300, batch_size=16, lr=3e-3, target="s_next"))
    meta = json.loads((out / "regression.json").read_text())
    assert meta["kind"] == "regression" and meta["git_commit"] is not None and meta["config"]["steps"] == 300
    ctl = RegressionController.from_pretrained(out)
    w = _windows(data)
    a_hat = ctl.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4])
    corr = np.corrcoef(a_hat.ravel(), w[:, 3].ravel())[0, 1]
    assert corr > 0.9, corr
    # per cell: it acts on any grid, and a 16x16 grid of four copies of a window gives four copies of the action
    big = np.tile(w[:4], (1, 1, 2, 2))
    np.testing.assert_allclose(ctl.act(big[:, 0], big[:, 1], big[:, 2], big[:, 4])[:, :8, 8:], a_hat[:4], atol=1e-6)


def test_unet_regression_round_trips_and_refuses_tampering(data, tmp_path):
    out = train_regression(RegressionConfig(data=str(data), out=str(tmp_path / "unet"), network="unet", steps=3,
                                            batch_size=8))
    w = _windows(data, 6)
    ctl = load_controller(out)
    assert isinstance(ctl, RegressionController) and ctl.name == "regression-unet"
    a1 = ctl.act(w[:, 0], w[:, 1], w[:, 2], w[:, 4])
    assert a1.shape == (6, 8, 8) and a1.dtype == np.float32 and np.abs(a1).max() <= 1
    assert np.array_equal(a1, RegressionController.from_pretrained(out).act(w[:, 0], w[:, 1], w[:, 2], w[:, 4]))
    with pytest.raises(InputError, match="trained on 8x8"):
        ctl.act(*(np.zeros((1, 16, 16), np.float32),) * 4)
    assert RegressionController.from_pretrained(out, grid=None).act(*(np.zeros((1, 16, 16), np.float32),) * 4).shape == (1, 16, 16)
    with pytest.raises(InputError, match="already exists"):
        train_regression(RegressionConfig(data=str(data), out=str(out), steps=1))
    weights = out / "model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-1] ^= 1
    weights.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="weights_sha256"):
        RegressionController.from_pretrained(out)


def test_cli_bad_input_is_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "diffusion.regression", "--data", str(tmp_path / "none.h5"),
                        "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and r.stderr.startswith("error:"), r.stderr


def test_opening_flag_trains_on_the_opening_windows_too(data, tmp_path):
    """``--opening`` (a flag, not a value) reaches the trainer: with history 2, two more windows per run."""
    from diffusion.regression import main

    args = ["--data", str(data), "--network", "mlp", "--hidden", "8", "--steps", "1", "--batch-size", "4",
            "--history", "2"]
    assert main(args + ["--out", str(tmp_path / "plain")]) == 0
    assert main(args + ["--out", str(tmp_path / "open"), "--opening"]) == 0
    plain, opened = (json.loads((tmp_path / n / "regression.json").read_text()) for n in ("plain", "open"))
    assert plain["config"]["opening"] is False and opened["config"]["opening"] is True
    runs = len(opened["data"]["train_runs"])
    assert opened["data"]["train_windows"] - plain["data"]["train_windows"] == 2 * runs
