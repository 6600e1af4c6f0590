"""Output paths (``datagen.outputs``, issues 14 and 20): missing parent folders are created by every
command, one writer per output, finite arrays only, write failures named in one line.

Each command is run in-process (``main(argv)``) at toy size with an output two folders below a fresh
``tmp_path``; the file or folder must appear there. Refusals (a parent below a file, a second writer, NaN)
are asserted as a user sees them.
"""

from __future__ import annotations

import errno
import os
import re
import sys
import types
from pathlib import Path

import h5py
import numpy as np
import pytest

from _tiny_data import write_tiny_dataset
from datagen.outputs import (FailSafeFile, NonFiniteOutput, check_finite, claim_output, lock_path, make_parents,
                             write_failure)
from datagen.errors import InputError


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("out") / "d.h5", runs=4, steps=6, grid=8)


def _main(cli):
    if cli == "datagen":
        from datagen.__main__ import main
    elif cli == "diffusion":
        from diffusion.__main__ import main
    else:
        from eval.__main__ import main
    return main


def test_every_command_creates_the_parents_of_its_output(tmp_path, data, capsys, monkeypatch):
    """datagen, train, sample, report and bench write below folders that did not exist (README's walkthrough
    gave `error: output folder 'runs' does not exist`). The report's evaluation (half a minute of baseline
    tuning) is replaced by the committed sample report's metrics: what is tested is where the page goes."""
    import json

    import eval.evaluate as evaluate

    sample = json.loads((Path(__file__).resolve().parents[1] / "data" / "sample_report" / "metrics.json").read_text())
    monkeypatch.setattr(evaluate, "evaluate", lambda cfg, progress=print: (sample, {}))
    gen = tmp_path / "a" / "b" / "x.h5"
    assert _main("datagen")(["--topology", "independent", "--grid", "4", "--runs", "2", "--steps", "3",
                             "--no-progress", "--out", str(gen)]) == 0
    run = tmp_path / "runs" / "deep" / "r"
    assert _main("diffusion")(["train", "--data", str(data), "--out", str(run), "--steps", "1", "--batch-size", "4",
                               "--val-every", "0", "--no-progress"]) == 0
    samples = tmp_path / "s" / "t" / "s.h5"
    assert _main("diffusion")(["sample", "--model", str(run), "--data", str(data), "--out", str(samples), "--steps",
                               "2", "--limit", "4"]) == 0
    report = tmp_path / "rep" / "one" / "report_data"
    assert _main("eval")(["report", "--model", str(run), "--data", str(data), "--out", str(report), "--episodes", "1",
                          "--plants", "1", "--T", "3", "--offline-windows", "4", "--scenarios", "zero"]) == 0
    assert gen.is_file() and (run / "run.json").is_file() and samples.is_file()
    assert (report / "report.html").is_file() and (report / "metrics.json").is_file()
    capsys.readouterr()


def test_bench_creates_the_parents_of_its_out(tmp_path, monkeypatch, capsys):
    import eval.bench as bench

    fake = types.ModuleType("fake_bench_stage")
    fake.run_bench = lambda quick: {"rows": [{"x": 1.0}]}
    monkeypatch.setitem(sys.modules, "fake_bench_stage", fake)
    monkeypatch.setitem(bench.STAGES, "fake", "fake_bench_stage")
    out = tmp_path / "bench" / "q" / "b.json"
    assert _main("eval")(["bench", "--only", "fake", "--out", str(out)]) == 0
    assert out.is_file() and [p.name for p in out.parent.iterdir()] == ["b.json"]
    capsys.readouterr()


def test_a_refused_command_leaves_no_created_folder(tmp_path, capsys):
    """Bad input below missing folders: one line, exit 2, and the folders it would have made are not left."""
    code = _main("datagen")(["--topology", "diffusion", "--grid", "4", "--runs", "2", "--steps", "3", "--coupling",
                             "5", "--no-progress", "--out", str(tmp_path / "new" / "deeper" / "x.h5")])
    assert code == 2 and "unstable" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_parent_that_cannot_be_created_is_one_line(tmp_path):
    (tmp_path / "f").write_text("a file\n")
    with pytest.raises(InputError, match=r"cannot create output folder .*'.*f' is a file") as err:
        make_parents(tmp_path / "f" / "x" / "y.h5")
    assert "\n" not in str(err.value)
    assert make_parents(tmp_path / "n" / "m" / "y.h5") == [tmp_path / "n", tmp_path / "n" / "m"]


def test_lock_refuses_a_second_writer_and_is_removed(tmp_path):
    out = tmp_path / "sub" / "x.h5"
    with claim_output(out):
        assert lock_path(out).read_text().strip() == str(os.getpid())
        with pytest.raises(InputError, match=rf"being written by another process \(pid {os.getpid()}"):
            with claim_output(out):
                pass
    assert not lock_path(out).exists()
    lock_path(out).write_text("12345\n")  # a stale lock of a killed run: no one holds it
    with claim_output(out):
        pass
    assert not lock_path(out).exists()
    with pytest.raises(RuntimeError):
        with claim_output(tmp_path / "new" / "y.h5"):
            raise RuntimeError("failed")
    assert not (tmp_path / "new").exists()  # the folder it created is removed again


def test_check_finite_names_the_array():
    check_finite("states", np.zeros(3, np.float32))
    check_finite("index", np.arange(3))
    with pytest.raises(NonFiniteOutput, match=r"out.h5: generated holds 2 NaN or Inf value\(s\); nothing was written"):
        check_finite("generated", np.array([1.0, np.nan, np.inf]), "out.h5")


def test_write_failure_recognises_errors_without_errno(tmp_path):
    """safetensors and torch say a full disk or a size limit only in their message."""
    safetensor_like = type("SafetensorError", (Exception,), {})
    e = write_failure(safetensor_like("Error while serializing: IoError(Os { code: 27, kind: FileTooLarge, message: "
                                      "\"File too large\" })"), tmp_path / "w.safetensors")
    assert isinstance(e, OSError) and e.errno == errno.EFBIG and e.filename == str(tmp_path / "w.safetensors")
    e = write_failure(RuntimeError("... errno = 28, error message = 'No space left on device'"), "x.h5", note="kept")
    assert e.errno == errno.ENOSPC and e.strerror.endswith("; kept")
    e = write_failure(OSError(errno.EACCES, "Permission denied", ".x.h5.77.tmp"), "x.h5")
    assert e.filename == "x.h5"  # the user's path, never the temporary name
    other = ValueError("unrelated")
    assert write_failure(other, "x.h5") is other


def test_failsafe_file_writes_a_normal_hdf5_file(tmp_path):
    raw = FailSafeFile(tmp_path / "f.h5")
    with h5py.File(raw, "w") as f:
        f.create_dataset("a", data=np.arange(10.0), fletcher32=True, chunks=(5,))
        f.attrs["k"] = 3
    raw.close()
    assert raw.failed is None
    with h5py.File(tmp_path / "f.h5", "r") as f:
        assert f["a"][...].tolist() == list(np.arange(10.0)) and f.attrs["k"] == 3


def test_distill_and_regression_create_the_parents_of_their_out(tmp_path, data, capsys):
    """The two other run-writing commands (issue 20: 'distill ... should too'): a student and a regression
    baseline written two folders below a fresh tmp_path."""
    from diffusion.regression import main as regression_main

    teacher = tmp_path / "t"
    assert _main("diffusion")(["train", "--data", str(data), "--out", str(teacher), "--steps", "1", "--batch-size",
                               "4", "--val-every", "0", "--no-progress"]) == 0
    student = tmp_path / "new" / "deeper" / "student"
    assert _main("diffusion")(["distill", "--model", str(teacher), "--data", str(data), "--out", str(student),
                               "--steps", "1", "--pool", "8", "--val-windows", "4", "--batch-size", "4",
                               "--teacher-steps", "1", "--teacher-samples", "1", "--no-progress"]) == 0
    assert (student / "run.json").is_file()
    reg = tmp_path / "r" / "s" / "reg"
    assert regression_main(["--data", str(data), "--network", "mlp", "--steps", "1", "--batch-size", "4",
                            "--out", str(reg)]) == 0
    assert (reg / "regression.json").is_file()
    out = capsys.readouterr().out
    assert "val MSE" in out and not re.search(r"\d\.\d{6,}", out)  # numbers printed to 4 significant digits
    (tmp_path / "file").write_text("x")
    assert regression_main(["--data", str(data), "--network", "mlp", "--steps", "1",
                            "--out", str(tmp_path / "file" / "reg")]) == 2
    assert "cannot create output folder" in capsys.readouterr().err


def test_an_artefact_from_uncommitted_code_names_the_modified_files(tmp_path):
    """``provenance`` records ``git_dirty`` (the tracked .py files that differ from the commit) only when some do:
    a clean tree's attributes are unchanged, an edited one's say which files no commit holds."""
    import importlib.util
    import shutil
    import subprocess

    src = Path(__file__).resolve().parent.parent / "datagen" / "provenance.py"
    repo = tmp_path / "repo"
    (repo / "pkg").mkdir(parents=True)
    shutil.copy(src, repo / "pkg" / "provenance.py")
    (repo / "pkg" / "other.py").write_text("x = 1\n")
    (repo / "notes.md").write_text("data\n")
    git = lambda *a: subprocess.run(["git", "-C", str(repo), *a], check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    spec = importlib.util.spec_from_file_location("_prov_copy", repo / "pkg" / "provenance.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    clean = mod.provenance(0, {"a": 1})
    assert "git_dirty" not in clean and len(clean["git_commit"]) == 40
    (repo / "notes.md").write_text("changed data\n")   # not source: still clean
    (repo / "new.py").write_text("untracked\n")        # untracked: not part of any commit's code either way
    assert "git_dirty" not in mod.provenance(0, {"a": 1})
    (repo / "pkg" / "other.py").write_text("x = 2\n")
    dirty = mod.provenance(0, {"a": 1})
    assert dirty["git_dirty"] == "pkg/other.py" and dirty["git_commit"] == clean["git_commit"]
    (repo / "top.py").write_text("y = 1\n")   # a source file outside the module's own folder counts too
    git("add", "top.py")
    assert mod.source_state() == {"git_commit": clean["git_commit"], "git_dirty": "pkg/other.py top.py"}
