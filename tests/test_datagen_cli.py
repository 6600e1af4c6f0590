"""``python -m datagen`` as a user runs it: summary, exit codes, one-line errors, SIGKILL safety."""

import os
import re
import signal
import subprocess
import sys
import time

import h5py
import pytest

BASE = ["--grid", "8", "--runs", "8", "--steps", "5", "--plants", "1", "--seed", "0"]


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "datagen", *args], capture_output=True, text=True, timeout=120, **kw)


def test_cli_writes_file_and_summary(tmp_path):
    out = tmp_path / "x.h5"
    res = _run(["--topology", "diffusion", *BASE, "--out", str(out), "--policy", "smooth", "--input-block", "2"])
    assert res.returncode == 0, res.stderr
    assert "Wrote" in res.stdout and "32 windows written" in res.stdout and "windows/s" in res.stdout
    assert "8/8" in res.stderr  # tqdm progress over runs
    with h5py.File(out, "r") as f:
        assert f["windows"].shape == (32, 5, 8, 8) and f.attrs["topology"] == "diffusion"


def test_cli_help():
    res = _run(["--help"])
    assert res.returncode == 0 and "--subsystem-block" in res.stdout and "--executor" in res.stdout


def test_cli_bad_inputs_exit_2_one_line(tmp_path):
    existing = tmp_path / "old.h5"
    existing.write_bytes(b"keep me")
    cases = {
        "unknown topology": (["--topology", "ring", *BASE], "unknown topology 'ring'"),
        "unknown family": (["--topology", "independent", *BASE, "--family", "cubic"], "unknown family 'cubic'"),
        "bad block": (["--topology", "independent", *BASE, "--subsystem-block", "3"], "subsystem block size 3"),
        "bad state block": (["--topology", "independent", *BASE, "--state-block", "16"], "state block size 16"),
        "N < 2": (["--topology", "independent", *BASE, "--grid", "1"], "grid size N must be >= 2"),
        "T < 2": (["--topology", "independent", *BASE, "--steps", "1"], "steps T must be >= 2"),
        "unstable": (["--topology", "random", *BASE, "--coupling", "10"], "spectral radius"),
        "missing arg": (["--topology", "random", "--grid", "8"], "required"),
    }
    procs = {}
    for name, (args, _) in cases.items():  # concurrently: each is a fresh interpreter
        out = tmp_path / f"{name.replace(' ', '_')}.h5"
        procs[name] = (out, subprocess.Popen([sys.executable, "-m", "datagen", *args, "--out", str(out)],
                                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    procs["missing folder"] = (tmp_path / "nope" / "x.h5", subprocess.Popen(
        [sys.executable, "-m", "datagen", "--topology", "independent", *BASE, "--out", str(tmp_path / "nope" / "x.h5")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    procs["exists"] = (None, subprocess.Popen(
        [sys.executable, "-m", "datagen", "--topology", "independent", *BASE, "--out", str(existing)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    expect = {k: v[1] for k, v in cases.items()} | {"missing folder": "does not exist", "exists": "--overwrite"}
    for name, (out, proc) in procs.items():
        stdout, stderr = proc.communicate(timeout=120)
        lines = stderr.strip().splitlines()
        assert proc.returncode == 2, (name, stderr)
        assert len(lines) == 1 and "Traceback" not in stderr, (name, stderr)
        assert expect[name] in lines[0], (name, lines[0])
        if out is not None:
            assert not out.exists(), name
    assert existing.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.h5"]  # no temporaries either


def test_sigkill_leaves_no_final_file(tmp_path):
    out = tmp_path / "big.h5"
    proc = subprocess.Popen([sys.executable, "-m", "datagen", "--topology", "diffusion", "--grid", "16",
                             "--runs", "200000", "--steps", "50", "--out", str(out), "--shard-runs", "64",
                             "--no-progress"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    folder = tmp_path / "big.h5.shards"
    deadline = time.time() + 60
    while time.time() < deadline:  # wait until the first shard is complete
        if folder.is_dir() and any(p.name.startswith("shard-") for p in folder.iterdir()):
            break
        time.sleep(0.05)
    else:
        proc.kill()
        pytest.fail("generation never wrote a shard")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()  # no root: nothing under the final name
    assert [p.name for p in tmp_path.iterdir()] == ["big.h5.shards"]
    assert all(re.fullmatch(r"shard-\d{5}\.h5|\.shard-\d{5}\.h5\.\d+\.tmp", p.name) for p in folder.iterdir())
