"""Every bad input of issues 8 and 14, through the command lines, in one table.

Each row names a command line (``datagen``, ``diffusion``, ``eval``), its argv, a setup that makes the bad
artefact in the row's ``tmp_path`` and the fragment its one stderr line must hold. Every row asserts what a
user sees: exit code 2, exactly one line on stderr that names the problem, no traceback, nothing on stdout,
and nothing created or changed (every file under ``tmp_path`` and the shared fixtures keeps its bytes; rows
with an existing output check that it survives, ``--overwrite`` included). The rows run in-process
(``main(argv)``); the rows in ``SUBPROCESS_ROWS`` run once more as a real ``python -m`` process.

Covered elsewhere, so not repeated here (README "Reliability" lists them too):
``tests/test_datagen_cli.py::test_cli_bad_inputs_exit_2_one_line`` (unknown topology and family, bad block
sizes, N < 2, T < 2, unstable coupling, missing argument, missing folder, existing output without
``--overwrite``, all as subprocesses); ``tests/test_train_run.py::test_bad_inputs_exit_2_with_one_line``
(train: missing or non-HDF5 data, preset that does not fit the grid, unknown mode, unknown or all-known
channels, batch larger than the data, history too long) and ``::test_real_command_exits_2_with_one_line``;
``tests/test_sample_controller.py::test_sample_command_bad_input`` / ``::test_sample_command_missing_model_and_grid``
(unknown channel name, unconditional without ``--count``, too many steps, missing model, grid mismatch);
``tests/test_train_data.py::test_bad_files_raise_one_line`` (the same file checks at the library level).
Unwritable folders and full disks: ``tests/test_faults.py``.

Setpoints outside the reachable range: no command line takes a setpoint (scenarios draw them within 0.9 of
the reachable range, DESIGN §6); the Python entry points that do are tested at the end of this file.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest

from _tiny_data import write_tiny_dataset

N = 8


# -- shared artefacts (never modified: every row checks) ------------------------------------------------
@dataclass(frozen=True)
class Base:
    root: Path
    data: Path  # schema-1 file, N = 8, no setpoints
    data4: Path  # the same on a 4x4 grid
    model: Path  # a run directory (random tiny weights) for N = 8, 5 channels
    trained: Path  # a run trained for 2 steps on ``data``, with its checkpoint


def _save_random_run(path: Path) -> Path:
    import torch
    from diffusers import DDPMScheduler

    from datagen.schema import CHANNELS
    from diffusion.presets import make_unet
    from diffusion.run import save_run

    torch.manual_seed(0)
    meta = {"mode": "fixed-target", "channels": list(CHANNELS), "known": [c for c in CHANNELS if c != "a"],
            "grid": N, "preset": "tiny", "norm": {"mean": [0.0] * 5, "std": [1.0] * 5}, "target": "s_next",
            "noisy_target_max_ratio": 0.5, "step_p95": 0.1, "history": 0, "seed": 0, "step": 0, "config": {},
            "versions": {}}
    return save_run(path, make_unet("tiny", 5, N), DDPMScheduler(num_train_timesteps=20), meta)


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Base:
    from diffusion.train import TrainConfig, train

    root = tmp_path_factory.mktemp("base")
    data = write_tiny_dataset(root / "data.h5", runs=4, steps=6, grid=N)
    train(TrainConfig(data=str(data), out=str(root / "trained"), steps=2, batch_size=4, checkpoint_every=2,
                      progress=False, val_every=0))
    return Base(root, data, write_tiny_dataset(root / "data4.h5", runs=4, steps=6, grid=4),
                _save_random_run(root / "model"), root / "trained")


# -- bad artefacts -----------------------------------------------------------------------------------------
def _data_copy(tmp: Path, b: Base, edit: Callable[[h5py.File], None] | None = None, name="bad.h5") -> Path:
    p = tmp / name
    shutil.copy(b.data, p)
    if edit is not None:
        with h5py.File(p, "a") as f:
            edit(f)
    return p


def _replace(f: h5py.File, name: str, arr: np.ndarray) -> None:
    del f[name]
    f.create_dataset(name, data=arr)


def truncated(tmp, b):
    p = _data_copy(tmp, b)
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    return {"data": p}


def not_hdf5(tmp, b):
    (tmp / "bad.h5").write_text("s_prev,a_prev,s,a,s_next\n0,0,0,0,0\n")
    return {"data": tmp / "bad.h5"}


def schema_v3(tmp, b):
    return {"data": _data_copy(tmp, b, lambda f: f.attrs.__setitem__("schema_version", 3))}


def float64_states(tmp, b):
    return {"data": _data_copy(tmp, b, lambda f: _replace(f, "states", f["states"][...].astype(np.float64)))}


def short_actions(tmp, b):
    return {"data": _data_copy(tmp, b, lambda f: _replace(f, "actions", f["actions"][:, :4]))}


def nan_states(tmp, b):
    def edit(f):
        f["states"][2, 3, 1, 1] = np.nan
    return {"data": _data_copy(tmp, b, edit)}


def inf_actions(tmp, b):
    def edit(f):
        f["actions"][1, 2, 0, 0] = np.inf
    return {"data": _data_copy(tmp, b, edit)}


def late_windows(tmp, b):
    def edit(f):  # a_{t-1} taken one step late, as the original notebooks did
        w = f["windows"][...]
        w[:, 1] = w[:, 3]
        _replace(f, "windows", w)
    return {"data": _data_copy(tmp, b, edit)}


def no_topology_attr(tmp, b):
    return {"data": _data_copy(tmp, b, lambda f: f.attrs.__delitem__("topology"))}


def _model_copy(tmp: Path, b: Base) -> Path:
    shutil.copytree(b.model, tmp / "model")
    return tmp / "model"


def _weights(model: Path) -> Path:
    return model / "unet" / "diffusion_pytorch_model.safetensors"


def missing_weights(tmp, b):
    m = _model_copy(tmp, b)
    _weights(m).unlink()
    return {"model": m}


def flipped_weights(tmp, b):
    m = _model_copy(tmp, b)
    raw = bytearray(_weights(m).read_bytes())
    raw[-7] ^= 0x40  # one float of the last tensor: safetensors alone would load it silently
    _weights(m).write_bytes(bytes(raw))
    return {"model": m}


def truncated_weights(tmp, b):
    m = _model_copy(tmp, b)
    raw = _weights(m).read_bytes()
    _weights(m).write_bytes(raw[: len(raw) - 1000])
    return {"model": m}


def no_run_json(tmp, b):
    m = _model_copy(tmp, b)
    (m / "run.json").unlink()
    return {"model": m}


def _edit_run_json(tmp, b, sign=True, **changes):
    """A model whose run.json has ``changes``; ``sign``: with its run_sha256 recomputed (as a buggy tool that
    rewrote the file would), so the range checks behind the hash are what refuses it."""
    from diffusion.run import sign_run_json

    m = _model_copy(tmp, b)
    cfg = json.loads((m / "run.json").read_text())
    cfg.update(changes)
    (m / "run.json").write_text(json.dumps(sign_run_json(cfg) if sign else cfg))
    return {"model": m}


def run_json_edited(tmp, b):  # an edited norm, the hash left as it was
    return _edit_run_json(tmp, b, sign=False, norm={"mean": [0.5] * 5, "std": [1.0] * 5})


def run_json_nan_norm(tmp, b):
    return _edit_run_json(tmp, b, norm={"mean": [float("nan")] + [0.0] * 4, "std": [1.0] * 5})


def run_json_grid_abc(tmp, b):
    return _edit_run_json(tmp, b, grid="abc")


def _edit_model_file(tmp, b, name: str, resign: bool, **changes):
    import hashlib

    from diffusion.run import sign_run_json

    m = _model_copy(tmp, b)
    cfg = json.loads((m / name).read_text())
    cfg.update(changes)
    (m / name).write_text(json.dumps(cfg))
    if resign:
        run = json.loads((m / "run.json").read_text())
        run["files_sha256"][name] = hashlib.sha256((m / name).read_bytes()).hexdigest()
        (m / "run.json").write_text(json.dumps(sign_run_json(run)))
    return {"model": m}


def scheduler_beta_end(tmp, b):
    return _edit_model_file(tmp, b, "scheduler/scheduler_config.json", False, beta_end=0.9)


def scheduler_beta_end_resigned(tmp, b):
    return _edit_model_file(tmp, b, "scheduler/scheduler_config.json", True, beta_end=1.5)


def unet_act_fn(tmp, b):
    return _edit_model_file(tmp, b, "unet/config.json", False, act_fn="relu")


def _edit_trained_config(tmp, b, **changes):
    from diffusion.run import sign_run_json

    run = _trained_copy(tmp, b)
    cfg = json.loads((run / "run.json").read_text())
    cfg["config"].update(changes)
    (run / "run.json").write_text(json.dumps(sign_run_json(cfg)))
    return {"run": run}


def resume_lr_abc(tmp, b):
    return _edit_trained_config(tmp, b, lr="abc")


def resume_known_5(tmp, b):
    return _edit_trained_config(tmp, b, known=5)


def _write_state(tmp, b, edit) -> dict:
    import torch

    run = _trained_copy(tmp, b)
    st = run / "checkpoint" / "state.pt"
    state = torch.load(st, weights_only=True)
    torch.save(edit(state), st)
    return {"run": run}


def negative_step(tmp, b):
    return _write_state(tmp, b, lambda s: {**s, "step": -3})


def pickled_state(tmp, b):  # a reference to a function: a safe load refuses it, an unsafe one would run code
    return _write_state(tmp, b, lambda s: {**s, "payload": os.getcwd})


def corrupt_metrics(tmp, b):
    run = _trained_copy(tmp, b)
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 3, "train_lo\n')
    return {"run": run}


def model_corrupt_metrics(tmp, b):
    m = _model_copy(tmp, b)
    (m / "metrics.jsonl").write_text('{"step": 1, "train_loss": 0.5}\nnot json\n')
    return {"model": m}


def _attr(name, value):
    def setup(tmp, b):
        return {"data": _data_copy(tmp, b, lambda f: f.attrs.__setitem__(name, value))}
    setup.__name__ = f"attr_{name}"
    return setup


def not_a_run_folder(tmp, b):
    (tmp / "mine").mkdir()
    (tmp / "mine" / "unet").mkdir()
    (tmp / "mine" / "unet" / "notes.txt").write_text("my own files\n")
    (tmp / "mine" / "metrics.jsonl").write_text('{"step": 0}\n{"step": 5}\n')
    return {"out": tmp / "mine"}


def folder_and_file(tmp, b):
    return {**a_folder(tmp, b), **a_file(tmp, b)}


def run_json_history_channels(tmp, b):  # claims 7 channels; the weights have 5
    from diffusion.data import channel_names

    ch = list(channel_names(1))
    return _edit_run_json(tmp, b, channels=ch, known=[c for c in ch if c != "a"], history=1)


def run_json_unknown_mode(tmp, b):
    return _edit_run_json(tmp, b, mode="inpaint")


def grid4_data(tmp, b):
    return {"data": b.data4}


def existing_out(tmp, b, name="out.h5"):
    (tmp / name).write_bytes(b"an earlier result; keep me\n")
    return {"out": tmp / name}


def existing_out_and(setup):
    def both(tmp, b):
        return {**existing_out(tmp, b), **setup(tmp, b)}
    both.__name__ = f"existing_out_and_{setup.__name__}"
    return both


def a_folder(tmp, b):
    (tmp / "adir").mkdir()
    return {"out": tmp / "adir"}


def a_file(tmp, b):
    (tmp / "afile").write_text("not a folder\n")
    return {"afile": tmp / "afile"}


def _trained_copy(tmp: Path, b: Base) -> Path:
    shutil.copytree(b.trained, tmp / "run")
    return tmp / "run"


def flipped_checkpoint(tmp, b):
    run = _trained_copy(tmp, b)
    w = run / "checkpoint" / "unet.safetensors"
    raw = bytearray(w.read_bytes())
    raw[-11] ^= 0x08
    w.write_bytes(bytes(raw))
    return {"run": run}


def truncated_state(tmp, b):
    run = _trained_copy(tmp, b)
    st = run / "checkpoint" / "state.pt"
    st.write_bytes(st.read_bytes()[:300])
    return {"run": run}


def trained_run(tmp, b):
    return {"run": _trained_copy(tmp, b)}


def nothing(tmp, b):
    return {}


# -- the table ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    id: str
    cli: str  # datagen | diffusion | eval
    argv: tuple[str, ...]  # "{data}", "{model}", "{run}", "{out}", "{tmp}", "{afile}": from setup or defaults
    setup: Callable[[Path, Base], dict]
    expect: str  # fragment of the one stderr line
    problem: str  # what the README table calls it


def _cuda() -> bool:
    import torch

    return torch.cuda.is_available()


GEN = ("--grid", "4", "--runs", "4", "--steps", "3", "--seed", "0", "--no-progress", "--out", "{out}")
TRAIN = ("train", "--data", "{data}", "--out", "{out}", "--steps", "1", "--batch-size", "4", "--no-progress")
SAMPLE = ("sample", "--model", "{model}", "--data", "{data}", "--out", "{out}", "--steps", "2")
REPORT = ("report", "--model", "{model}", "--data", "{data}", "--out", "{out}", "--episodes", "1", "--plants", "1",
          "--T", "3", "--offline-windows", "4", "--scenarios", "zero")

ROWS = [
    # datagen: choices and outputs (the existing output keeps its bytes even with --overwrite)
    Row("datagen-unknown-topology", "datagen", ("--topology", "ring", *GEN, "--overwrite"), existing_out,
        "unknown topology 'ring'; choose one of mimo, independent, diffusion, random", "unknown topology"),
    Row("datagen-unknown-family", "datagen", ("--topology", "independent", "--family", "cubic", *GEN, "--overwrite"),
        existing_out, "unknown family 'cubic'", "unknown cell family"),
    Row("datagen-unknown-scenario", "datagen",
        ("--topology", "independent", "--policy", "setpoint", "--scenario", "ramp", *GEN), nothing,
        "unknown scenario 'ramp'; choose one of zero, constant, varying, per-cell, fast", "unknown setpoint scenario"),
    Row("datagen-unknown-policy", "datagen", ("--topology", "independent", "--policy", "lazy", *GEN), nothing,
        "unknown policy 'lazy'", "unknown excitation policy"),
    Row("datagen-out-is-folder", "datagen", ("--topology", "independent", *GEN), a_folder, "is a folder; give a file name",
        "output path is a folder"),
    Row("datagen-out-under-a-file", "datagen", ("--topology", "independent", *GEN[:-1], "{afile}/sub/x.h5"), a_file,
        "cannot create output folder", "a file where the output folder should be"),
    # datagen: every float option finite and in range, the seed an int64 (issue 14)
    Row("datagen-noise-nan", "datagen", ("--topology", "independent", "--policy", "setpoint", *GEN, "--noise", "nan"),
        nothing, "noise must be a finite number in [0, 10], got nan", "--noise nan"),
    Row("datagen-coupling-nan", "datagen", ("--topology", "diffusion", *GEN, "--coupling", "nan"), nothing,
        "coupling must be a finite number", "--coupling nan"),
    Row("datagen-coupling-inf", "datagen", ("--topology", "random", *GEN, "--coupling", "inf"), nothing,
        "coupling must be a finite number", "--coupling inf"),
    Row("datagen-smooth-sigma-inf", "datagen", ("--topology", "independent", "--policy", "smooth", *GEN,
                                                "--smooth-sigma", "inf"), nothing,
        "smooth-sigma must be a finite number", "--smooth-sigma inf"),
    Row("datagen-dt-huge", "datagen", ("--topology", "independent", *GEN, "--dt", "1e308"), nothing,
        "dt must be a finite number in [1e-06, 100]", "--dt 1e308"),
    Row("datagen-seed-negative", "datagen", ("--topology", "independent", *GEN, "--seed", "-1"), nothing,
        "seed must be an integer in [0, 2**63 - 1], got -1", "--seed -1"),
    Row("datagen-seed-2**70", "datagen", ("--topology", "independent", *GEN, "--seed", str(2**70)), nothing,
        "seed must be an integer in [0, 2**63 - 1]", "--seed 2**70"),
    # diffusion train: bad dataset files
    Row("train-truncated", "diffusion", TRAIN, truncated, "truncated or corrupt", "truncated HDF5 file"),
    Row("train-schema-v3", "diffusion", TRAIN, schema_v3, "schema_version 3, this code reads 1 and 2",
        "dataset of another schema version"),
    Row("train-float64", "diffusion", TRAIN, float64_states, "'states' is float64, expected float32", "wrong dtype"),
    Row("train-short-actions", "diffusion", TRAIN, short_actions,
        "'actions' has shape (4, 4, 8, 8), expected (4, 6, 8, 8)", "wrong shape"),
    Row("train-nan", "diffusion", TRAIN, nan_states, "'states' holds NaN or Inf (run 2)", "NaN in the data"),
    Row("train-windows-late", "diffusion", TRAIN, late_windows, "'windows'[0] is not [s_(t-1), a_(t-1), s_t, a_t, s_(t+1)]",
        "windows that disagree with states/actions"),
    Row("train-unknown-preset", "diffusion", (*TRAIN, "--preset", "huge"), nothing, "invalid choice: 'huge'",
        "unknown preset"),
    Row("train-beta-schedule", "diffusion", (*TRAIN, "--beta-schedule", "bogus"), nothing,
        "unknown beta schedule 'bogus'", "--beta-schedule bogus"),
    Row("train-lr-nan", "diffusion", (*TRAIN, "--lr", "nan"), nothing, "lr must be a finite number, got nan",
        "--lr nan"),
    Row("train-schema-version-text", "diffusion", TRAIN, _attr("schema_version", "one"),
        "schema_version 'one', this code reads 1 and 2", "schema_version attribute \"one\""),
    Row("train-schema-version-list", "diffusion", TRAIN, _attr("schema_version", [1, 1]),
        "schema_version [1, 1], this code reads 1 and 2", "schema_version attribute [1, 1]"),
    Row("train-N-text", "diffusion", TRAIN, _attr("N", "eight"), "attribute N='eight' but the arrays say 8",
        "N attribute \"eight\""),
    Row("train-out-not-a-run", "diffusion", TRAIN, not_a_run_folder,
        "exists and is not a run (it holds 'metrics.jsonl'); pass --overwrite",
        "--out an existing folder that is not a run (its files kept)"),
    Row("train-out-under-a-file", "diffusion", (*TRAIN[:4], "{afile}/runs/x", *TRAIN[5:]), a_file,
        "cannot create output folder", "--out below a file"),
    Row("train-out-is-the-data-file", "diffusion", ("train", "--data", "{data}", "--out", "{data}", "--steps", "1"),
        nothing, "is a file; a run is a folder", "run directory path is a file"),
    Row("resume-tampered-checkpoint", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"),
        flipped_checkpoint, "unet.safetensors: does not match the sha256 in state.pt", "tampered checkpoint"),
    Row("resume-truncated-checkpoint", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"),
        truncated_state, "cannot resume from this checkpoint", "truncated checkpoint"),
    Row("resume-other-mode", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3", "--mode", "full"),
        trained_run, "was trained with mode='fixed-target', not 'full'", "resume with a different mode"),
    Row("resume-config-lr-text", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"), resume_lr_abc,
        "config field lr='abc' is not a valid lr", "resume: run.json config lr \"abc\""),
    Row("resume-config-known-5", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"), resume_known_5,
        "config field known=5 is not a valid known", "resume: run.json config known 5"),
    Row("resume-negative-step", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"), negative_step,
        "not a valid checkpoint state", "resume: state.pt step negative"),
    Row("resume-pickled-state", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"), pickled_state,
        "state.pt: not a checkpoint file this toolkit wrote", "resume: a pickled state.pt"),
    Row("resume-corrupt-metrics", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"),
        corrupt_metrics, "metrics.jsonl: line 2 is not a metrics record", "resume: corrupt metrics.jsonl"),
    # diffusion sample: bad model directories, mismatches, choices
    Row("sample-missing-weights", "diffusion", SAMPLE, missing_weights, "missing; the run has no model weights",
        "model directory without weights"),
    Row("sample-tampered-weights", "diffusion", (*SAMPLE, "--overwrite"), existing_out_and(flipped_weights),
        "does not match the weights_sha256 in run.json", "tampered weights file"),
    Row("sample-no-run-json", "diffusion", SAMPLE, no_run_json, "not a training run (no run.json)",
        "folder that is not a run"),
    Row("sample-run-json-channels", "diffusion", SAMPLE, run_json_history_channels,
        "7 channels s_prev,a_prev,s,a,s_next,s_prev2,a_prev2, but the UNet has 5", "run.json disagrees with its weights"),
    Row("sample-run-json-mode", "diffusion", SAMPLE, run_json_unknown_mode, "unknown mode 'inpaint'",
        "run.json with an unknown mode"),
    Row("sample-run-json-edited", "diffusion", SAMPLE, run_json_edited, "does not match its run_sha256",
        "run.json edited after training (normalisation)"),
    Row("sample-run-json-nan-norm", "diffusion", SAMPLE, run_json_nan_norm, "norm mean/std must hold 5 finite numbers",
        "run.json with a NaN norm mean"),
    Row("sample-run-json-grid-text", "diffusion", SAMPLE, run_json_grid_abc, "grid 'abc', but the UNet was built for 8x8",
        "run.json grid \"abc\""),
    Row("sample-scheduler-edited", "diffusion", SAMPLE, scheduler_beta_end,
        "scheduler_config.json: does not match its sha256", "scheduler config edited (beta_end)"),
    Row("sample-scheduler-out-of-range", "diffusion", SAMPLE, scheduler_beta_end_resigned,
        "must satisfy 0 < beta_start < beta_end < 1", "scheduler beta_end 1.5 (hash recomputed)"),
    Row("sample-unet-config-edited", "diffusion", SAMPLE, unet_act_fn, "unet/config.json: does not match its sha256",
        "UNet config edited (act_fn)"),
    Row("sample-out-exists", "diffusion", SAMPLE, existing_out, "exists; pass --overwrite to replace it",
        "existing output without --overwrite (kept)"),
    Row("sample-out-is-its-data", "diffusion", ("sample", "--model", "{model}", "--data", "{data}", "--out", "{data}",
                                                "--overwrite"), nothing, "is the --data file",
        "--out the --data file, even with --overwrite"),
    Row("sample-out-is-folder", "diffusion", (*SAMPLE[:5], "--out", "{out}", *SAMPLE[7:]), a_folder,
        "is a folder; give a file name", "output path is a folder"),
    Row("sample-out-under-a-file", "diffusion", (*SAMPLE[:5], "--out", "{afile}/x/s.h5", *SAMPLE[7:]), a_file,
        "cannot create output folder", "--out below a file"),
    Row("sample-eta-nan", "diffusion", (*SAMPLE, "--eta", "nan"), nothing, "--eta must be a finite number in [0, 1]",
        "--eta nan"),
    Row("sample-device-bogus", "diffusion", (*SAMPLE, "--device", "bogus"), nothing, "unknown device 'bogus'",
        "--device bogus"),
    *([Row("sample-device-cuda", "diffusion", (*SAMPLE, "--device", "cuda"), nothing,
           "--device cuda, but torch sees no CUDA device", "--device cuda without CUDA")]
      if not _cuda() else []),
    Row("sample-channel-not-in-model", "diffusion", (*SAMPLE, "--known", "s_prev,a_prev,s,s_next,s_prev2"), nothing,
        "unknown channel 's_prev2'; the model's channels are s_prev,a_prev,s,a,s_next",
        "channel set that does not match the model"),
    Row("sample-inf-data", "diffusion", (*SAMPLE, "--overwrite"), existing_out_and(inf_actions), "'actions' holds NaN or Inf (run 1)",
        "Inf in the data"),
    Row("sample-not-hdf5", "diffusion", SAMPLE, not_hdf5, "not an HDF5 file", "not an HDF5 file"),
    Row("sample-unknown-sampler", "diffusion", (*SAMPLE, "--sampler", "euler"), nothing,
        "argument --sampler: invalid choice: 'euler'", "unknown sampler"),
    Row("sample-unknown-conditioning", "diffusion", (*SAMPLE, "--conditioning", "magic"), nothing,
        "argument --conditioning: invalid choice: 'magic'", "unknown conditioning"),
    # eval
    Row("eval-unknown-command", "eval", ("judge",), nothing, "invalid choice: 'judge'", "unknown sub-command"),
    Row("report-unknown-sampler", "eval", (*REPORT, "--sampler", "euler"), nothing, "invalid choice: 'euler'",
        "unknown sampler"),
    Row("report-unknown-scenario", "eval", (*REPORT[:-1], "zero,ramp"), nothing,
        "unknown scenario 'ramp'; scenarios are zero,constant,varying,per-cell,fast", "unknown scenario"),
    Row("report-schema-v3", "eval", REPORT, schema_v3, "schema_version 3, this code reads 1 and 2",
        "dataset of another schema version"),
    Row("report-inf", "eval", REPORT, inf_actions, "'actions' holds NaN or Inf (run 1)", "Inf in the data"),
    Row("report-truncated-weights", "eval", REPORT, truncated_weights, "does not match the weights_sha256",
        "truncated weights file"),
    Row("report-grid-mismatch", "eval", REPORT, grid4_data, "has grid 4; the model", "grid that does not match the model"),
    Row("report-no-topology", "eval", REPORT, no_topology_attr, "no 'topology' attribute",
        "dataset without the attributes a report needs"),
    Row("report-out-is-a-file", "eval", REPORT, existing_out, "is a file; the report needs a folder",
        "report path is a file"),
    Row("report-out-under-a-file", "eval", (*REPORT[:5], "--out", "{afile}/rep", *REPORT[7:]), a_file,
        "cannot create output folder", "report folder below a file"),
    Row("report-config-not-json", "eval", REPORT, _attr("config", "{not json"), "the 'config' attribute is not JSON",
        "data whose config attribute is not JSON"),
    Row("report-config-list", "eval", REPORT, _attr("config", "[1, 2]"), "the 'config' attribute is not a JSON object",
        "data whose config attribute is a list"),
    Row("report-dt-text", "eval", REPORT, _attr("dt", "fast"), "attribute dt='fast' is not a number",
        "data with dt \"fast\""),
    Row("report-seed-text", "eval", REPORT, _attr("seed", "abc"), "attribute seed='abc' is not a whole number",
        "data with seed \"abc\""),
    Row("report-corrupt-metrics", "eval", REPORT, model_corrupt_metrics, "metrics.jsonl: line 2 is not a metrics record",
        "model with a corrupt metrics.jsonl"),
    Row("bench-out-is-a-folder", "eval", ("bench", "--only", "datagen", "--out", "{out}"), a_folder,
        "is a folder; give a file name", "bench --out a folder (refused before benchmarking)"),
    Row("bench-out-under-a-file", "eval", ("bench", "--only", "datagen", "--out", "{afile}/b/bench.json"), a_file,
        "cannot create output folder", "bench --out below a file (refused before benchmarking)"),
    Row("demo-out-under-a-file", "eval", ("demo", "--out", "{afile}/demo"), a_file, "cannot create output folder",
        "demo --out below a file"),
    Row("bench-unknown-stage", "eval", ("bench", "--only", "datagen,gpu", "--out", "{out}"), existing_out,
        "unknown benchmark stage 'gpu'", "unknown benchmark stage"),
]

SUBPROCESS_ROWS = ("sample-tampered-weights", "report-unknown-sampler")
"""Rows that also run as a real ``python -m`` process (each start costs seconds; datagen's real process runs are
in tests/test_datagen_cli.py)."""


def _main(cli: str):
    if cli == "datagen":
        from datagen.__main__ import main
    elif cli == "diffusion":
        from diffusion.__main__ import main
    else:
        from eval.__main__ import main
    return main


def _argv(row: Row, tmp: Path, b: Base) -> list[str]:
    values = {"data": b.data, "model": b.model, "out": tmp / "out.h5", "tmp": tmp, "afile": tmp / "afile",
              "run": b.trained}
    values.update(row.setup(tmp, b))
    return [a.format(**{k: str(v) for k, v in values.items()}) for a in row.argv]


def _snapshot(*roots: Path) -> dict[str, str]:
    """Every path under ``roots`` -> sha256 of its bytes ("dir" for folders)."""
    out = {}
    for root in roots:
        for p in sorted(root.rglob("*")):
            out[str(p)] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _check(row: Row, code: int, stdout: str, stderr: str) -> None:
    lines = stderr.strip().splitlines()
    assert code == 2, (row.id, code, stderr)
    assert "Traceback" not in stderr, (row.id, stderr)
    assert len(lines) == 1, (row.id, lines)
    assert lines[0].startswith("error: ") and row.expect in lines[0], (row.id, lines[0])
    assert stdout == "", (row.id, stdout)


@pytest.mark.parametrize("row", ROWS, ids=[r.id for r in ROWS])
def test_bad_input_in_process(row, base, tmp_path, capsys):
    argv = _argv(row, tmp_path, base)
    before = _snapshot(tmp_path, base.root)
    code = _main(row.cli)(argv)
    captured = capsys.readouterr()
    _check(row, code, captured.out, captured.err)
    assert _snapshot(tmp_path, base.root) == before, f"{row.id}: a file was created or changed"


def test_bad_input_real_processes(base, tmp_path):
    """A few rows as real ``python -m`` processes (run together): the same one line, exit 2, nothing written."""
    rows = [r for r in ROWS if r.id in SUBPROCESS_ROWS]
    assert len(rows) == len(SUBPROCESS_ROWS)
    procs = []
    for row in rows:
        tmp = tmp_path / row.id
        tmp.mkdir()
        argv = _argv(row, tmp, base)
        procs.append((row, tmp, _snapshot(tmp), subprocess.Popen([sys.executable, "-m", row.cli, *argv], text=True,
                                                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)))
    for row, tmp, before, proc in procs:
        stdout, stderr = proc.communicate(timeout=300)
        _check(row, proc.returncode, stdout, stderr)
        assert _snapshot(tmp) == before, row.id


def test_table_covers_issue_8():
    """The README table is generated from these rows: every bad input issue 8 names has one."""
    problems = " | ".join(r.problem for r in ROWS)
    for item in ("truncated HDF5", "not an HDF5", "another schema version", "wrong dtype", "wrong shape", "NaN",
                 "Inf", "without weights", "tampered weights", "grid that does not match", "channel set that does not",
                 "unknown preset", "unknown topology", "unknown cell family", "unknown sampler",
                 "unknown setpoint scenario"):
        assert item in problems, item
    # (unknown mode: tests/test_train_run.py::test_bad_inputs_exit_2_with_one_line, "--mode half")
    assert len({r.id for r in ROWS}) == len(ROWS)


def test_table_covers_issue_14():
    """Every bad input that issue 14 found giving a traceback or exit-0 garbage has a row."""
    ids = {r.id for r in ROWS}
    for row in ("train-out-not-a-run", "sample-out-exists", "sample-out-is-its-data", "sample-run-json-edited",
                "sample-scheduler-edited", "sample-unet-config-edited", "sample-run-json-nan-norm", "datagen-noise-nan",
                "sample-eta-nan", "train-beta-schedule", "train-schema-version-text", "train-schema-version-list",
                "train-N-text", "resume-config-lr-text", "resume-config-known-5", "resume-negative-step",
                "resume-corrupt-metrics", "sample-device-bogus", "sample-run-json-grid-text", "report-config-not-json",
                "report-config-list", "report-dt-text", "report-seed-text", "report-corrupt-metrics",
                "datagen-seed-negative", "datagen-seed-2**70", "datagen-coupling-nan", "datagen-coupling-inf",
                "datagen-smooth-sigma-inf", "datagen-dt-huge", "sample-out-is-folder", "bench-out-is-a-folder",
                "resume-pickled-state"):
        assert row in ids, row


README = Path(__file__).resolve().parents[1] / "README.md"
RELIABILITY_JSON = Path(__file__).resolve().parents[1] / "data" / "reliability.json"
MARKERS = ("<!-- BEGIN rendered:reliability -->", "<!-- END rendered:reliability -->")


def reliability_data() -> dict:
    """The rows of this file and of ``test_faults.FAULTS`` as JSON-ready data for ``render_reliability``."""
    from test_faults import FAULTS

    subcommands = ("train", "sample", "report", "bench", "demo")
    bad = [{"id": r.id, "problem": r.problem, "command": "python -m " + (f"{r.cli} {r.argv[0]}" if r.argv[0] in
                                                                         subcommands else r.cli),
            "code": 2, "message": r.expect} for r in ROWS]
    faults = [{"id": f.id, "fault": f.fault, "command": f.command, "code": f.code, "message": f.expect,
               "keeps": f.keeps} for f in FAULTS]
    return {"generated_by": ".venv/bin/python tests/test_bad_input.py", "bad_input": bad, "faults": faults}


def _readme_block(text: str) -> str:
    start, end = text.index(MARKERS[0]) + len(MARKERS[0]), text.index(MARKERS[1])
    return text[start:end].strip("\n")


def test_readme_reliability_table_is_rendered_from_the_tests():
    """README's table is the rendering of these rows (regenerate: ``.venv/bin/python tests/test_bad_input.py``),
    data/reliability.json holds the same rows, and README shows no traceback anywhere."""
    from eval.reliability import render_reliability

    data = reliability_data()
    text = README.read_text()
    assert "Traceback" not in text
    assert json.loads(RELIABILITY_JSON.read_text()) == data, "data/reliability.json is stale"
    assert _readme_block(text) == render_reliability(data), "README reliability table is stale"


def write_readme_table() -> None:
    """Write data/reliability.json and the README block from the rows (``python tests/test_bad_input.py``)."""
    from eval.reliability import render_reliability

    data = reliability_data()
    RELIABILITY_JSON.write_text(json.dumps(data, indent=1, ensure_ascii=False) + "\n")
    text = README.read_text()
    start, end = text.index(MARKERS[0]) + len(MARKERS[0]), text.index(MARKERS[1])
    README.write_text(text[:start] + "\n" + render_reliability(data) + "\n" + text[end:])
    print(f"wrote {RELIABILITY_JSON} and the reliability block of {README}")


# -- setpoints outside the reachable range (Python entry points; no command line takes a setpoint) -------
def test_setpoint_beyond_reach_is_refused_by_the_env_and_clipped_by_the_oracle():
    """Documented behaviour: the setpoint environments refuse a setpoint beyond the reachable range
    (InputError, one line); the one-step oracle asked for an unreachable one saturates its actions at ±1."""
    pytest.importorskip("gymnasium")
    from datagen import make_plant
    from datagen.envs import LTIGridVectorEnv
    from datagen.policies import oracle_action
    from datagen.errors import InputError
    from datagen.setpoints import reachable_range

    plant = make_plant("independent", 4, "gain", rng=0)
    reach = reachable_range(plant)
    env = LTIGridVectorEnv(2, plant=plant, horizon=5)
    env.reset(seed=0, options={"setpoint": 0.9 * reach})  # within reach: accepted
    with pytest.raises(InputError, match=r"setpoint beyond the reachable range") as err:
        env.reset(seed=0, options={"setpoint": 1.5 * reach})
    assert "\n" not in str(err.value)
    x = plant.reset(2, np.random.default_rng(0))
    a = oracle_action(plant, x, np.broadcast_to(10 * reach, (2, 4, 4)))
    gain_sign = np.sign(plant.Cbar @ np.linalg.solve(np.eye(plant.n_x) - plant.Abar.toarray(), plant.Bbar.toarray()))
    assert np.array_equal(a, np.broadcast_to(np.diag(gain_sign).reshape(4, 4), (2, 4, 4)))  # saturated at ±1


def test_controller_setpoint_beyond_one_step_is_governed_and_actions_stay_bounded(base):
    """The DDPM controller does not know the plant's range: an unreachable setpoint still gives actions in
    [-1, 1], and with ``governor=True`` the request is clipped to a step of ``step_p95`` toward it."""
    from diffusion import DiffusionController

    rng = np.random.default_rng(0)
    s = rng.normal(0, 0.1, (2, N, N)).astype(np.float32)
    far = np.full((2, N, N), 1e3, np.float32)
    ctrl = DiffusionController.from_pretrained(base.model, steps=2, governor=True)
    win = ctrl.window(s, np.zeros_like(s), s, far)
    np.testing.assert_allclose(win[:, 4], s + 0.1, rtol=1e-6)  # step_p95 = 0.1 in the fixture's run.json
    a = ctrl.act(s, np.zeros_like(s), s, far)
    assert a.dtype == np.float32 and np.abs(a).max() <= 1.0


if __name__ == "__main__":
    write_readme_table()
