"""Faults injected into real runs (issue 8): SIGKILL, full disks, unwritable folders; determinism; scale-out.

What a user would notice, each asserted:
- a generation killed with SIGKILL (1 or 2 workers) leaves no file under the final name, its workers exit by
  themselves, and a rerun of the same command with another worker count keeps the complete shards untouched,
  computes the rest and writes the same arrays and attributes as an uninterrupted run (``git_commit``
  aside: other commits may land in between; ``config`` aside its ``workers``);
- a training killed with SIGKILL after its first checkpoint, then ``--resume``d, ends with the weights and
  the loss curve of an uninterrupted run;
- a full disk or a read-only folder gives one clear stderr line and leaves no partial file;
- same seed, same training loss curve; the dask and accelerate paths give what the single process gives;
- no source file can execute code from a data or model file (no pickle, no unsafe torch.load).

The full-disk and read-only tests mount a small tmpfs, so they need root (they skip otherwise; as root
``chmod`` does not stop writes). The existing ``tests/test_datagen_cli.py::test_sigkill_leaves_no_final_file``
kills one worker without a rerun; ``tests/test_datagen_generate.py::test_same_seed_same_arrays_any_worker_count``
and ``::test_dask_process_cluster_same_arrays`` (slow) already compare worker counts and the dask executor,
and ``::test_dask_scheduler_address`` a running scheduler; they are not repeated.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from _tiny_data import write_tiny_dataset

ROOT = Path(__file__).resolve().parents[1]


# -- helpers -------------------------------------------------------------------------------------------------
def _file_contents(path: Path) -> tuple[dict, dict]:
    """(arrays, attrs) of every dataset and attribute in an HDF5 file, ``git_commit`` left out."""
    arrays, attrs = {}, {}

    def visit(name, obj):
        if isinstance(obj, h5py.Dataset):
            arrays[name] = obj[...]
        attrs.update({f"{name}@{k}": v for k, v in obj.attrs.items()})

    with h5py.File(path, "r") as f:
        attrs.update({f"@{k}": v for k, v in f.attrs.items() if k != "git_commit"})
        f.visititems(visit)
    return arrays, attrs


def _assert_same_file(a: Path, b: Path) -> None:
    (xa, aa), (xb, ab) = _file_contents(a), _file_contents(b)
    assert sorted(xa) == sorted(xb)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k]), k
    assert sorted(aa) == sorted(ab)
    for k in aa:
        assert np.array_equal(np.asarray(aa[k]), np.asarray(ab[k])), k


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for(cond, timeout: float, what: str, proc=None) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended (code {proc.returncode}) before {what}: {proc.stderr.read()[-2000:]}")
        time.sleep(0.02)
    pytest.fail(f"timed out waiting for {what}")


@contextmanager
def _tmpfs(path: Path, size: str, readonly: bool = False):
    """A small tmpfs at ``path`` (root only; the test skips where mounting is not allowed)."""
    path.mkdir()
    opts = f"size={size}" + (",ro" if readonly else "")
    if os.geteuid() != 0:
        pytest.skip("needs root to mount a small tmpfs")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _cli(name: str):
    if name == "datagen":
        from datagen.__main__ import main
    elif name == "diffusion":
        from diffusion.__main__ import main
    else:
        from eval.__main__ import main
    return main


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


# -- SIGKILL during generation -----------------------------------------------------------------------------
# Runs the real CLI with each shard slowed down (and marked on disk once simulated), so the test can kill it
# mid-file. With a fork pool the patched function is what the workers run too.
SLOW_DATAGEN = """
import pathlib, sys, time
import datagen.shards as shards
real, marks = shards.simulate_shard, pathlib.Path(sys.argv[1])
def slow(cfg, start, stop):
    out = real(cfg, start, stop)
    (marks / str(start)).touch()
    time.sleep(0.15)
    return out
slow.__module__, slow.__qualname__ = real.__module__, real.__qualname__
shards.simulate_shard = slow
from datagen.__main__ import main
sys.exit(main(sys.argv[2:]))
"""


@pytest.mark.parametrize("workers, rerun", [(1, 2), (2, 1)])
def test_sigkill_during_generation_then_rerun_keeps_complete_shards(tmp_path, workers, rerun, capsys):
    """Kill a generation, rerun the same command with another worker count: the complete shards are kept (the
    same files, untouched), only the others are computed, and the dataset equals an uninterrupted run."""
    out = tmp_path / "d.h5"
    argv = ["--topology", "diffusion", "--grid", "8", "--runs", "40", "--steps", "10", "--plants", "2", "--seed", "5",
            "--policy", "setpoint", "--shard-runs", "2", "--no-progress", "--out", str(out)]
    main = _cli("datagen")
    assert main([*argv, "--workers", str(workers)]) == 0  # the uninterrupted run, at the same path
    ref = tmp_path / "ref"
    ref.mkdir()
    for name in ("d.h5", "d.h5.shards"):  # moved together: the root still reads its shards
        os.replace(tmp_path / name, ref / name)

    marks = tmp_path / "marks"
    marks.mkdir()
    folder = tmp_path / "d.h5.shards"
    proc = subprocess.Popen([sys.executable, "-c", SLOW_DATAGEN, str(marks), *argv, "--workers", str(workers)],
                            cwd=ROOT, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: len(list(marks.iterdir())) >= 3 * workers and len(list(folder.glob("shard-*.h5"))) >= 2, 60,
              "three shards per worker", proc)
    workers_pids = _children(proc.pid)
    assert len(workers_pids) >= (workers if workers > 1 else 0)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists()  # no root: nothing under the final name
    _wait_for(lambda: not any(_alive(p) for p in workers_pids), 20, "orphaned workers to exit")
    complete = {p.name: (p.stat().st_ino, p.stat().st_mtime_ns) for p in folder.glob("shard-*.h5")}
    assert 2 <= len(complete) < 20

    capsys.readouterr()
    assert main([*argv, "--workers", str(rerun)]) == 0  # the same command, another worker count
    summary = capsys.readouterr().out
    assert f"root + 20 shards in {folder}/, {len(complete)} kept from an earlier run" in summary, summary
    for name, stamp in complete.items():  # kept, not rewritten
        p = folder / name
        assert (p.stat().st_ino, p.stat().st_mtime_ns) == stamp, name
    (xa, aa), (xb, ab) = _file_contents(out), _file_contents(ref / "d.h5")
    assert sorted(xa) == sorted(xb) and {"states", "actions", "setpoints", "x0", "run_plant", "windows"} <= set(xa)
    for k in xa:
        assert xa[k].dtype == xb[k].dtype and np.array_equal(xa[k], xb[k]), k
    ca, cb = json.loads(aa.pop("@config")), json.loads(ab.pop("@config"))
    assert {**ca, "workers": 0} == {**cb, "workers": 0} and sorted(aa) == sorted(ab)
    for k in aa:
        assert np.array_equal(np.asarray(aa[k]), np.asarray(ab[k])), k
    assert sorted(p.name for p in folder.iterdir()) == [f"shard-{k:05d}.h5" for k in range(20)]  # no temporaries
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5", "d.h5.shards", "marks", "ref"]


def test_a_flipped_bit_in_a_generated_file_is_refused(tmp_path, capsys):
    """Every array datagen writes carries a Fletcher-32 checksum per chunk: one flipped bit in ``states`` (a
    plausible float, invisible to the NaN/shape checks) makes training refuse the file instead of using it."""
    good = tmp_path / "good.h5"
    assert _cli("datagen")([*GEN[:-1], "--runs", "8", "--out", str(good), "--no-progress", "--single-file"]) == 0
    capsys.readouterr()
    with h5py.File(good, "r") as f:
        assert all(f[n].fletcher32 for n in ("states", "actions", "x0", "run_plant"))
        offset = f["states"].id.get_chunk_info(3).byte_offset
    raw = bytearray(good.read_bytes())
    raw[offset + 100] ^= 0x01
    bad = tmp_path / "bad.h5"
    bad.write_bytes(bytes(raw))  # (a flipped bit in a shard of a schema-2 root: tests/test_datagen_shards.py)
    code = _cli("diffusion")(["train", "--data", str(bad), "--out", str(tmp_path / "run"), "--steps", "1"])
    line = _one_line(capsys)
    assert code == 2 and "cannot be read, truncated or corrupt" in line, line
    assert not (tmp_path / "run").exists()


# -- SIGKILL during training, then --resume ----------------------------------------------------------------
@pytest.fixture(scope="module")
def train_data(tmp_path_factory):
    # 4 runs of 6 steps: 3 training runs x 5 windows, 3 steps per epoch at batch 4
    return write_tiny_dataset(tmp_path_factory.mktemp("train") / "d.h5", runs=4, steps=6, grid=8)


def _train_argv(data, out, steps=9):
    return ["train", "--data", str(data), "--out", str(out), "--steps", str(steps), "--checkpoint-every", "3",
            "--batch-size", "4", "--log-every", "1", "--val-every", "3", "--lr", "1e-3", "--no-progress"]


def _losses(run: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["train_loss"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]


def test_sigkill_during_training_then_resume_gives_the_same_weights(tmp_path, train_data, capsys):
    main = _cli("diffusion")
    ref = tmp_path / "ref"
    assert main(_train_argv(train_data, ref)) == 0

    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "diffusion", *_train_argv(train_data, run)], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: (run / "run.json").exists(), 240, "the first checkpoint", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    killed_at = json.loads((run / "run.json").read_text())["step"]
    assert killed_at in (3, 6)

    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--steps", "9", "--no-progress"]) == 0
    assert f"steps {killed_at}->9" in capsys.readouterr().out
    for f in ("unet/diffusion_pytorch_model.safetensors", "checkpoint/unet.safetensors", "checkpoint/ema.safetensors"):
        a, b = load_file(ref / f), load_file(run / f)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(b[k], a[k], rtol=1e-5, atol=1e-6, msg=f"{f}:{k}")
    got, want = _losses(run), _losses(ref)
    assert [s for s, _ in got] == list(range(1, 10)) == [s for s, _ in want]
    np.testing.assert_allclose([v for _, v in got], [v for _, v in want], rtol=1e-5)
    from diffusion.run import load_run

    assert load_run(run).config["step"] == 9
    stray = [p.name for p in run.iterdir() if p.name not in {"unet", "scheduler", "checkpoint", "run.json", "metrics.jsonl"}]
    assert all(n.startswith(".") for n in stray), stray  # leftovers of the dead run are hidden, never read


def test_killed_between_the_renames_of_a_folder_swap(tmp_path, train_data, capsys):
    """``replace_dir`` swaps a finished folder in with two renames; a kill between them leaves no
    ``checkpoint/`` (or ``unet/``) but ``.checkpoint.old.<pid>``: loading and ``--resume`` restore it."""
    from diffusion.run import load_run

    main = _cli("diffusion")
    run = tmp_path / "run"
    assert main(_train_argv(train_data, run, steps=3)) == 0
    for name in ("checkpoint", "unet"):
        os.replace(run / name, run / f".{name}.old.99999")
    (run / ".checkpoint.tmp").mkdir()
    (run / ".checkpoint.tmp" / "state.pt").write_bytes(b"half a file")  # the newer one, being written
    assert load_run(run).config["step"] == 3  # unet/ restored, and its hash matches run.json
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--steps", "6", "--no-progress"]) == 0
    assert "steps 3->6" in capsys.readouterr().out
    assert sorted(p.name for p in run.iterdir()) == ["checkpoint", "metrics.jsonl", "run.json", "scheduler", "unet"]


def test_same_seed_same_training_loss_curve(tmp_path, train_data):
    main = _cli("diffusion")
    for name in ("a", "b"):
        assert main(_train_argv(train_data, tmp_path / name, steps=3)) == 0
    a, b = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert len(a) == 3 and a == b  # bit-identical on CPU
    assert a != _losses_other_seed(tmp_path, train_data)


def _losses_other_seed(tmp_path, data):
    assert _cli("diffusion")([*_train_argv(data, tmp_path / "c", steps=3), "--seed", "1"]) == 0
    return _losses(tmp_path / "c")


# -- full disk and read-only folders -----------------------------------------------------------------------
GEN = ["--topology", "independent", "--grid", "8", "--runs", "64", "--steps", "20", "--no-progress"]


def test_full_disk_is_refused_before_generation_writes(tmp_path, capsys):
    with _tmpfs(tmp_path / "full", "256k") as full:
        code = _cli("datagen")([*GEN, "--out", str(full / "x.h5")])
        line = _one_line(capsys)
        assert code == 2 and "MiB free; the dataset needs about 1.7 MiB" in line, line
        assert list(full.iterdir()) == []


def test_disk_filling_during_generation_leaves_no_file(tmp_path):
    """The free-space check skipped, so the disk fills while HDF5 writes. No file under the final name and no
    temporary is left; the last stderr line says what happened. (HDF5 itself may still print
    'Exception ignored' lines and crash at exit after a failed write, h5py issue 914; hence a subprocess.)"""
    with _tmpfs(tmp_path / "full", "256k") as full:
        code = ("import sys, datagen.generate as g; g.estimated_bytes = lambda *a: 0\n"
                "from datagen.__main__ import main; sys.exit(main(sys.argv[1:]))")
        res = subprocess.run([sys.executable, "-c", code, *GEN, "--out", str(full / "x.h5")], cwd=ROOT,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode != 0
        assert f"error: {full / 'x.h5'}: No space left on device; no file was written" in res.stderr
        assert list(full.iterdir()) == []


def test_full_disk_is_refused_before_sampling(tmp_path, train_data, capsys):
    from test_bad_input import _save_random_run

    model = _save_random_run(tmp_path / "model")
    with _tmpfs(tmp_path / "full", "64k") as full:
        code = _cli("diffusion")(["sample", "--model", str(model), "--data", str(train_data), "--out",
                                  str(full / "s.h5"), "--steps", "2"])
        line = _one_line(capsys)
        assert code == 2 and "MiB free; the samples need up to" in line, line
        assert list(full.iterdir()) == []


def test_full_disk_during_training_keeps_the_last_checkpoint(tmp_path, train_data, capsys):
    """First checkpoint + run files fit (13 MB), the second checkpoint does not: one line, exit 1, the partial
    checkpoint removed, checkpoint/ and run.json still those of step 3, and the run loads."""
    from diffusion.run import load_run

    with _tmpfs(tmp_path / "full", "18m") as full:
        run = full / "run"
        code = _cli("diffusion")(_train_argv(train_data, run, steps=6))
        line = _one_line(capsys)
        assert code == 1 and "No space left on device" in line and "last complete checkpoint" in line, line
        assert sorted(p.name for p in run.iterdir()) == ["checkpoint", "metrics.jsonl", "run.json", "scheduler", "unet"]
        assert load_run(run).config["step"] == 3
        assert torch.load(run / "checkpoint" / "state.pt", weights_only=True)["step"] == 3


@pytest.mark.parametrize("cli, argv, expect", [
    ("datagen", [*GEN, "--out", "{ro}/x.h5"], "is not writable"),
    ("diffusion", ["train", "--data", "{data}", "--out", "{ro}/run", "--steps", "1"], "is not writable"),
    ("diffusion", ["sample", "--model", "{model}", "--data", "{data}", "--out", "{ro}/s.h5"], "is not writable"),
    ("eval", ["report", "--model", "{model}", "--data", "{data}", "--out", "{ro}/rep"], "is not writable"),
], ids=["datagen", "train", "sample", "report"])
def test_read_only_output_folder(tmp_path, train_data, cli, argv, expect, capsys):
    model = tmp_path / "model"
    if "{model}" in argv:
        from test_bad_input import _save_random_run

        _save_random_run(model)
    with _tmpfs(tmp_path / "ro", "1m", readonly=True) as ro:
        values = {"ro": ro, "data": train_data, "model": model}
        code = _cli(cli)([a.format(**values) for a in argv])
        line = _one_line(capsys)
        assert code == 2 and expect in line, line
        assert list(ro.iterdir()) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores chmod; the read-only tmpfs test covers root")
def test_chmod_unwritable_output_folder(tmp_path, capsys):
    folder = tmp_path / "locked"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        assert _cli("datagen")([*GEN, "--out", str(folder / "x.h5")]) == 2
        assert "is not writable" in _one_line(capsys)
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o700)


# -- scale-out ---------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_accelerate_launch_two_cpu_processes_trains_with_the_same_cli(tmp_path, train_data):
    """``accelerate launch ... -m diffusion train ...`` with 2 processes on this CPU-only machine.

    ``--multi_gpu --num_processes 2`` goes through torchrun; with no GPU the trainer runs the two processes as
    MULTI_CPU (gloo): one run directory, one summary, the checkpoint records world size 2 and resuming with two
    processes continues it. ``--cpu --num_processes 2`` trains too, but accelerate's simple launcher starts
    more than one process only with ``--mpirun_hostfile`` (MPI), so it runs ONE process (world size 1)."""
    import shutil

    accelerate = shutil.which("accelerate") or str(Path(sys.executable).parent / "accelerate")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def launch(kind, *argv):
        cmd = [accelerate, "launch", kind, "--num_processes", "2", "--num_machines", "1", "--mixed_precision", "no",
               "--dynamo_backend", "no", "-m", "diffusion", *argv]
        t0 = time.time()
        res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
        assert res.returncode == 0, res.stderr[-3000:]
        return res, time.time() - t0

    def world(run):
        return torch.load(run / "checkpoint" / "state.pt", weights_only=True)["world_size"]

    train = ["--steps", "4", "--checkpoint-every", "2", "--batch-size", "2", "--log-every", "1", "--no-progress"]
    run = tmp_path / "run"
    res, seconds = launch("--multi_gpu", "train", "--data", str(train_data), "--out", str(run), *train)
    assert res.stdout.count("steps 0->4") == 1  # one summary, from the main process
    cfg = json.loads((run / "run.json").read_text())
    assert cfg["step"] == 4 and np.isfinite(cfg["train_loss"])
    assert world(run) == 2
    assert sorted(p.name for p in (run / "checkpoint").glob("rng_rank*.pt")) == ["rng_rank0.pt", "rng_rank1.pt"]
    res, _ = launch("--multi_gpu", "train", "--out", str(run), "--resume", "--steps", "6", "--no-progress")
    assert "steps 4->6" in res.stdout and json.loads((run / "run.json").read_text())["step"] == 6

    cpu = tmp_path / "cpu"
    res, cpu_seconds = launch("--cpu", "train", "--data", str(train_data), "--out", str(cpu), *train)
    assert json.loads((cpu / "run.json").read_text())["step"] == 4
    assert world(cpu) == 1 and "accelerate launch --cpu started ONE process" in res.stderr  # said, not silent
    print(f"accelerate launch --multi_gpu --num_processes 2 (CPU, gloo): 4 steps in {seconds:.1f} s, world size 2; "
          f"--cpu --num_processes 2: {cpu_seconds:.1f} s, world size {world(cpu)}")


# -- nothing executes code from a data or model file -------------------------------------------------------
UNSAFE = [
    (re.compile(r"^\s*(import|from)\s+(c?pickle|dill|cloudpickle|joblib|shelve|marshal)\b", re.M), "pickle-like import"),
    (re.compile(r"\bpickle\.loads?\("), "pickle load"),
    (re.compile(r"allow_pickle\s*=\s*True"), "np.load(allow_pickle=True)"),
    (re.compile(r"\b(?<!\.)(eval|exec)\s*\("), "eval/exec"),
    (re.compile(r"\byaml\.(unsafe_)?load\((?![^)]*SafeLoader)"), "yaml.load without SafeLoader"),
]


def _torch_loads_without_weights_only(text: str) -> list[str]:
    """Every ``torch.load(...)`` call (balanced parentheses) that does not pass ``weights_only=True``."""
    bad = []
    for m in re.finditer(r"\btorch\.load\(", text):
        depth, i = 1, m.end()
        while depth and i < len(text):
            depth += {"(": 1, ")": -1}.get(text[i], 0)
            i += 1
        call = text[m.start():i]
        if not re.search(r"weights_only\s*=\s*True", call):
            bad.append(call)
    return bad


def test_no_source_file_can_execute_code_from_a_data_or_model_file():
    sources = [p for pkg in ("datagen", "diffusion", "eval") for p in sorted((ROOT / pkg).rglob("*.py"))]
    sources += sorted((ROOT / "scripts").rglob("*.py"))
    assert len(sources) > 20
    found = []
    for path in sources:
        text = path.read_text()
        code = re.sub(r'("""|\'\'\')[\s\S]*?\1', "", text)  # docstrings may mention what is banned
        code = re.sub(r"#.*", "", code)
        for pattern, what in UNSAFE:
            found += [f"{path.relative_to(ROOT)}: {what}: {m.group(0).strip()}" for m in pattern.finditer(code)]
        found += [f"{path.relative_to(ROOT)}: torch.load without weights_only=True: {c}"
                  for c in _torch_loads_without_weights_only(code)]
    assert not found, "\n".join(found)
    # and the checker itself catches what it must
    assert _torch_loads_without_weights_only("x = torch" + ".load(p, map_location='cpu')")
    assert not _torch_loads_without_weights_only("torch.load(f(p), weights_only=True)")
    assert UNSAFE[3][0].search("eval(open(p).read())") and not UNSAFE[3][0].search("model.eval()")
