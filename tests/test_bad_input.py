"""Every bad input of issue 8, through the command lines, in one table.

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


def _edit_run_json(tmp, b, **changes):
    m = _model_copy(tmp, b)
    cfg = json.loads((m / "run.json").read_text())
    cfg.update(changes)
    (m / "run.json").write_text(json.dumps(cfg))
    return {"model": m}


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
    Row("datagen-out-under-a-file", "datagen", ("--topology", "independent", *GEN[:-1], "{afile}/x.h5"), a_file,
        "does not exist", "a file where the output folder should be"),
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
    Row("train-out-is-the-data-file", "diffusion", ("train", "--data", "{data}", "--out", "{data}", "--steps", "1"),
        nothing, "is a file; a run is a folder", "run directory path is a file"),
    Row("resume-tampered-checkpoint", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"),
        flipped_checkpoint, "unet.safetensors: does not match the sha256 in state.pt", "tampered checkpoint"),
    Row("resume-truncated-checkpoint", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3"),
        truncated_state, "cannot resume from this checkpoint", "truncated checkpoint"),
    Row("resume-other-mode", "diffusion", ("train", "--out", "{run}", "--resume", "--steps", "3", "--mode", "full"),
        trained_run, "was trained with mode='fixed-target', not 'full'", "resume with a different mode"),
    # diffusion sample: bad model directories, mismatches, choices
    Row("sample-missing-weights", "diffusion", SAMPLE, missing_weights, "missing; the run has no model weights",
        "model directory without weights"),
    Row("sample-tampered-weights", "diffusion", SAMPLE, existing_out_and(flipped_weights),
        "does not match the weights_sha256 in run.json", "tampered weights file"),
    Row("sample-no-run-json", "diffusion", SAMPLE, no_run_json, "not a training run (no run.json)",
        "folder that is not a run"),
    Row("sample-run-json-channels", "diffusion", SAMPLE, run_json_history_channels,
        "7 channels s_prev,a_prev,s,a,s_next,s_prev2,a_prev2, but the UNet has 5", "run.json disagrees with its weights"),
    Row("sample-run-json-mode", "diffusion", SAMPLE, run_json_unknown_mode, "unknown mode 'inpaint'",
        "run.json with an unknown mode"),
    Row("sample-channel-not-in-model", "diffusion", (*SAMPLE, "--known", "s_prev,a_prev,s,s_next,s_prev2"), nothing,
        "unknown channel 's_prev2'; the model's channels are s_prev,a_prev,s,a,s_next",
        "channel set that does not match the model"),
    Row("sample-inf-data", "diffusion", SAMPLE, existing_out_and(inf_actions), "'actions' holds NaN or Inf (run 1)",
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


def readme_table() -> str:
    """Markdown rows for README "Reliability" (``python tests/test_bad_input.py`` prints them)."""
    out = ["| bad input | command | what the user sees (stderr, exit code 2) |", "|---|---|---|"]
    for r in ROWS:
        cmd = r.cli if r.cli == "datagen" else f"{r.cli} {r.argv[0]}"
        out.append(f"| {r.problem} | `python -m {cmd}` | `error: …{r.expect}…` |")
    return "\n".join(out)


# -- setpoints outside the reachable range (Python entry points; no command line takes a setpoint) -------
def test_setpoint_beyond_reach_is_refused_by_the_env_and_clipped_by_the_oracle():
    """Documented behaviour: the setpoint environments refuse a setpoint beyond the reachable range
    (InputError, one line); the one-step oracle asked for an unreachable one saturates its actions at ±1."""
    pytest.importorskip("gymnasium")
    from datagen import make_plant
    from datagen.envs import LTIGridVectorEnv
    from datagen.policies import oracle_action
    from datagen.schema import InputError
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
    print(readme_table())


def test_readme_bad_input_table_is_this_table():
    """README "Reliability" shows exactly ``readme_table()`` (regenerate: ``python tests/test_bad_input.py``)."""
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    assert readme_table() in readme and "Traceback" not in readme
