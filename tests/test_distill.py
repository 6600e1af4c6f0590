"""``python -m diffusion distill``: a toy teacher -> one-pass student round trip, resume, bad input (issue 13)."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from _tiny_data import write_tiny_dataset
from diffusion import DiffusionController
from diffusion.__main__ import main
from diffusion.distill import DistillConfig, distill, resume_distill_config, student_input
from diffusion.run import load_run
from diffusion.train import TrainConfig, train

FAST = dict(batch_size=16, lr=1e-3, val_every=2, log_every=1, progress=False, teacher_steps=2, teacher_samples=3,
            pool=48, val_windows=16)


@pytest.fixture(scope="module")
def teacher(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("distill")
    data = write_tiny_dataset(tmp / "d.h5", runs=8, steps=12, grid=8, setpoints=True)
    train(TrainConfig(data=str(data), out=str(tmp / "teacher"), preset="tiny", steps=3, batch_size=16, lr=1e-3,
                      val_every=0, progress=False, val_windows=16))
    return tmp / "teacher", data


def _count_unet_calls(ctrl):
    calls = []
    forward = ctrl.unet.forward

    def counted(*a, **k):
        calls.append(1)
        return forward(*a, **k)

    ctrl.unet.forward = counted
    return calls


def test_student_round_trip_acts_in_one_pass(tmp_path, teacher):
    model, data = teacher
    out = tmp_path / "student"
    r = distill(DistillConfig(model=str(model), data=str(data), out=str(out), steps=4, checkpoint_every=4, **FAST))
    assert r.step == 4 and r.val_action_mae is not None and np.isfinite(r.train_loss)
    meta = json.loads((out / "run.json").read_text())
    assert meta["sampling"] == {"sampler": "ddim", "steps": 1, "samples": 1}
    assert meta["teacher"]["path"] == str(model) and meta["teacher"]["samples"] == 3
    assert meta["teacher"]["weights_sha256"] == json.loads((model / "run.json").read_text())["weights_sha256"]
    assert meta["distill"]["method"] == "median-regression" and meta["config"]["kind"] == "distill"
    assert load_run(out).scheduler.config.prediction_type == "sample"

    ctrl = DiffusionController.from_pretrained(out)  # the student's defaults, nothing passed
    assert ctrl.samples == 1 and len(ctrl._sampling_scheduler.timesteps) == 1
    calls = _count_unet_calls(ctrl)
    rng = np.random.default_rng(0)
    obs = [rng.normal(0, 0.3, (4, 8, 8)).astype(np.float32) for _ in range(4)]
    ctrl.reset(4)
    a = ctrl.act(*obs)
    assert len(calls) == 1
    assert a.shape == (4, 8, 8) and a.dtype == np.float32 and np.isfinite(a).all() and np.abs(a).max() <= 1.0

    # the action is the student's one-pass x0 prediction itself (one DDIM step to abar = 1 returns it unchanged)
    run = load_run(out)
    g = torch.Generator().manual_seed(0)
    x0 = run.normalize(torch.from_numpy(ctrl.window(*obs)))
    x_T = torch.randn(x0.shape, generator=g)
    x_in, t = student_input(x0, x_T, run.known_mask, run.mode, run.scheduler)
    with torch.no_grad():
        direct = run.denormalize(run.unet(x_in, t).sample)[:, run.channels.index("a")].clamp(-1, 1).numpy()
    ctrl.reset(4)
    np.testing.assert_allclose(ctrl.act(*obs), direct, rtol=1e-5, atol=1e-6)

    teacher_ctrl = DiffusionController.from_pretrained(model, samples=3, steps=2)  # a normal run keeps its defaults
    assert teacher_ctrl.samples == 3
    assert DiffusionController.from_pretrained(model).samples == 1
    with pytest.warns(UserWarning, match="distilled for ddim-1"):
        DiffusionController.from_pretrained(out, steps=10)


def test_resume_equals_an_uninterrupted_distillation(tmp_path, teacher):
    model, data = teacher
    base = dict(model=str(model), data=str(data), checkpoint_every=2, **FAST)
    whole = distill(DistillConfig(out=str(tmp_path / "whole"), steps=5, **base))
    distill(DistillConfig(out=str(tmp_path / "part"), steps=2, **base))
    resumed = distill(resume_distill_config(tmp_path / "part", {"steps": 5}))
    assert resumed.start_step == 2 and resumed.step == 5 and resumed.label_seconds > 0
    for f in ("checkpoint/unet.safetensors", "checkpoint/ema.safetensors", "unet/diffusion_pytorch_model.safetensors",
              "distill_targets.safetensors"):
        a, b = load_file(tmp_path / "whole" / f), load_file(tmp_path / "part" / f)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=1e-6, atol=1e-7, msg=f"{f}:{k}")
    assert resumed.val_loss == pytest.approx(whole.val_loss, rel=1e-5)
    steps = [json.loads(ln)["step"] for ln in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4, 5]


def test_requests_relabel_a_share_of_the_pool_at_governor_range_next_states(tmp_path, teacher):
    model, data = teacher
    base = dict(model=str(model), data=str(data), steps=1, checkpoint_every=1, **FAST)
    distill(DistillConfig(out=str(tmp_path / "plain"), **base))
    distill(DistillConfig(out=str(tmp_path / "req"), requests=0.5, **base))
    plain = load_file(tmp_path / "plain" / "distill_targets.safetensors")["train_windows"]
    req = load_file(tmp_path / "req" / "distill_targets.safetensors")["train_windows"]
    run = load_run(model)
    i, j = run.channels.index("s_next"), run.channels.index("s")
    lim = run.config["step_p95"]
    changed = (req[:, i] != plain[:, i]).flatten(1).any(1)
    assert 0.3 < changed.float().mean() < 0.7  # about the share asked for
    others = [c for c in range(len(run.channels)) if c != i]
    torch.testing.assert_close(req[:, others], plain[:, others], rtol=0, atol=0)  # only s_next moves
    step = (req[changed, i] - req[changed, j]).abs()
    assert step.max() <= lim * (1 + 1e-5) and step.mean() > 0.3 * lim  # spread over the governor's range
    assert json.loads((tmp_path / "req" / "run.json").read_text())["config"]["requests"] == 0.5
    from datagen.errors import InputError

    with pytest.raises(InputError, match="requests must be in"):
        distill(DistillConfig(out=str(tmp_path / "bad"), requests=1.5, **base))


def _cli(capsys, *argv):
    code = main(list(argv))
    return code, capsys.readouterr().err.strip().splitlines()


def test_bad_inputs_exit_2_with_one_line(tmp_path, teacher, capsys):
    model, data = teacher
    out = str(tmp_path / "s")
    student = tmp_path / "student"
    distill(DistillConfig(model=str(model), data=str(data), out=str(student), steps=1, **FAST))
    other = write_tiny_dataset(tmp_path / "g4.h5", runs=8, steps=12, grid=4, setpoints=True)
    cases = [
        (["--model", str(tmp_path / "nope"), "--data", str(data)], "no such run directory"),
        (["--model", str(model), "--data", str(tmp_path / "missing.h5")], "no such file"),
        (["--model", str(model), "--data", str(other)], "grid 4x4"),
        (["--model", str(model)], "--data is required"),
        (["--model", str(model), "--data", str(data), "--teacher-samples", "0"], "teacher-samples must be >= 1"),
        (["--model", str(model), "--data", str(data), "--teacher-steps", "2000"], "exceeds the teacher's 1000"),
        (["--model", str(model), "--data", str(data), "--batch-size", "500"], "fewer than one batch of 500"),
        (["--model", str(student), "--data", str(data)], "is itself a distilled student"),
        (["--model", str(model), "--data", str(data), "--steps", "0"], "steps must be >= 1"),
    ]
    for extra, message in cases:
        code, err = _cli(capsys, "distill", "--out", out, "--no-progress", *extra)
        assert code == 2 and len(err) == 1 and message in err[0], (extra, err)
    code, err = _cli(capsys, "distill", "--out", str(student), "--model", str(model), "--data", str(data))
    assert code == 2 and len(err) == 1 and "already holds a run" in err[0]
    code, err = _cli(capsys, "distill", "--out", str(student), "--resume", "--steps", "1")
    assert code == 2 and len(err) == 1 and "already at step 1" in err[0]
    code, err = _cli(capsys, "distill", "--out", str(student), "--resume", "--steps", "3", "--teacher-samples", "7")
    assert code == 2 and len(err) == 1 and "teacher-samples=3, not 7" in err[0]
    code, err = _cli(capsys, "distill", "--out", str(model), "--resume", "--steps", "9")
    assert code == 2 and len(err) == 1 and "not a distilled run" in err[0]
    assert not (tmp_path / "s").exists()


def test_inference_variants_keep_the_sampled_values(tmp_path, teacher):
    """channels-last: the same actions to float tolerance (teacher DDIM, k = 3, and student); bf16 autocast on
    the one-pass student: within 0.02 of float32 (actions in [-1, 1]). A multi-step DDIM chain of an untrained
    teacher amplifies bf16 rounding (sign flips of saturated cells), so bf16 is not asserted there."""
    model, data = teacher
    student = tmp_path / "student"
    distill(DistillConfig(model=str(model), data=str(data), out=str(student), steps=2, **FAST))
    rng = np.random.default_rng(1)
    obs = [rng.normal(0, 0.3, (3, 8, 8)).astype(np.float32) for _ in range(4)]

    def act(run, **kw):
        ctrl = DiffusionController.from_pretrained(run, **kw)
        ctrl.reset(3)
        return ctrl.act(*obs)

    for run, kw in ((model, dict(steps=3, samples=3)), (student, {})):
        ref = act(run, **kw)
        np.testing.assert_allclose(act(run, channels_last=True, **kw), ref, rtol=1e-4, atol=1e-4)
    ref = act(student)
    bf16 = act(student, unet_dtype="bfloat16")
    assert 0 < np.abs(bf16 - ref).max() < 0.02  # bf16 really ran, and moved no action by more than 0.02


def test_student_bench_rows_are_one_pass():
    from diffusion.bench_student import run_student_bench

    res = run_student_bench(quick=True, grids=(8,), batches=(1, 4), variants=("fp32", "channels-last"), repeats=1,
                            skip_slow=False)
    assert [(r["B"], r["variant"]) for r in res["rows"]] == [(1, "fp32"), (1, "channels-last"), (4, "fp32"), (4, "channels-last")]
    assert all(r["unet_passes"] == 1 and r["act_ms"] > 0 and r["ratio_to_bare"] > 0 for r in res["rows"])
    cell = run_student_bench(quick=True, preset="cell", grids=(8,), batches=(2,), variants=("fp32",), repeats=1)
    assert [(r["preset"], r["unet_passes"]) for r in cell["rows"]] == [("cell", 1)]


def test_renderers_read_their_numbers_from_the_data():
    from diffusion.distill_report import render_distill_bench, render_distill_closedloop

    row = dict(preset="tiny", N=32, B=1, variant="fp32", unet_passes=1, act_ms=12.5, bare_unet_ms=10.0,
               ratio_to_bare=1.25, us_per_cell=12.2, cell_actions_per_ms=82.0)
    text = render_distill_bench({"rows": [row, dict(row, B=64, act_ms=200.0, cell_actions_per_ms=327.7)],
                                 "load_average": 3.0, "threads": 1, "cpu_count": 2})
    assert "| 32 | 1 | fp32 | 1 | 12.50 | 10.00 | 1.25 |" in text
    assert "<= 20 ms: met" in text and "328 cell-actions per ms (target >= 500: missed)" in text
    staged = render_distill_bench({"machine": {"threads": {"available_cores": 2}},  # eval bench --only student
                                   "stages": {"student": {"rows": [row], "load_average_start": 0.5,
                                                          "git_commit": "0123456789abcdef"}}})
    assert "| 32 | 1 | fp32 | 1 | 12.50 | 10.00 | 1.25 |" in staged and "commit `0123456789`" in staged

    def r(m, ref):
        return {"median_band_reward": m, "ratio_to_teacher": m / ref}

    res = {s: {"student-1pass": r(m, 0.9), "teacher-ddim10-k5": r(0.9, 0.9), "oracle": r(0.95, 0.9)}
           for s, m in (("zero", 0.9), ("constant", 0.85))}
    text = render_distill_closedloop({"results": res, "controller_seconds": {"student-1pass": 2.0, "teacher-ddim10-k5": 100.0},
                                      "unet_passes_per_act": {"student-1pass": 1, "teacher-ddim10-k5": 50},
                                      "size_note": "2 plants"})
    assert "| constant | 0.850 (0.944) | 0.900 (1.000) | 0.950 (1.056) |" in text
    assert "within 2% in 1 of 2 scenarios" in text and "50× less controller time" in text and "2 plants" in text
