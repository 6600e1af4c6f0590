"""Training runs end to end: exact resume, the run directory, the command line's bad-input answers."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from diffusers import DDPMScheduler, UNet2DModel
from safetensors.torch import load_file

from _tiny_data import write_tiny_dataset
from datagen.errors import InputError
from diffusion.__main__ import main
from diffusion.run import load_run
from diffusion.data import StepBatchSampler
from diffusion.train import TrainConfig, resume_config, train

FAST = dict(preset="tiny", batch_size=16, lr=1e-3, val_every=3, log_every=1, progress=False, val_windows=32)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    # 8 runs -> 7 train runs x 11 windows = 77 windows: 4 steps per epoch at batch 16
    return write_tiny_dataset(tmp_path_factory.mktemp("r") / "d.h5", runs=8, steps=12, grid=8, setpoints=True)


def _weights(run_dir):
    return {f: load_file(run_dir / f) for f in ("checkpoint/unet.safetensors", "checkpoint/ema.safetensors",
                                                "unet/diffusion_pytorch_model.safetensors")}


def test_sampler_order_is_a_function_of_seed_and_step():
    full = StepBatchSampler(77, 16, seed=5)
    it = iter(full)
    first = [next(it) for _ in range(10)]
    it = iter(StepBatchSampler(77, 16, seed=5, start_step=6))  # mid-epoch 1
    assert [next(it) for _ in range(4)] == first[6:]
    assert sorted(sum(first[:4], [])) == sorted(set(sum(first[:4], [])))  # no repeat inside an epoch
    assert first[:4] != first[4:8]  # a fresh permutation each epoch
    two = [StepBatchSampler(77, 8, seed=5, rank=r, world=2).batch_at(1) for r in (0, 1)]
    assert two[0] + two[1] == first[1]  # two processes split the global batch
    with pytest.raises(InputError, match="fewer than one batch"):
        StepBatchSampler(10, 16, seed=0)


@pytest.mark.parametrize("mode", ["fixed-target", "noisy-target"])
def test_resume_equals_an_uninterrupted_run(tmp_path, data, mode):
    whole = train(TrainConfig(data=str(data), out=str(tmp_path / "whole"), mode=mode, steps=7, checkpoint_every=3, **FAST))
    part = train(TrainConfig(data=str(data), out=str(tmp_path / "part"), mode=mode, steps=3, checkpoint_every=3, **FAST))
    assert part.step == 3
    resumed = train(resume_config(tmp_path / "part", {"steps": 7}))  # resumes mid-epoch (4 steps per epoch)
    assert resumed.start_step == 3 and resumed.step == 7
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "part")
    for f in a:
        assert a[f].keys() == b[f].keys()
        for k in a[f]:
            torch.testing.assert_close(a[f][k], b[f][k], rtol=1e-6, atol=1e-7, msg=f"{f}:{k}")
    assert resumed.val_loss == pytest.approx(whole.val_loss, rel=1e-5)
    # the EMA differs from the raw weights (it is the EMA that the run directory holds)
    raw, ema = a["checkpoint/unet.safetensors"], a["unet/diffusion_pytorch_model.safetensors"]
    assert max((raw[k] - ema[k]).abs().max().item() for k in raw) > 1e-4
    lines = [json.loads(ln) for ln in (tmp_path / "part" / "metrics.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in lines] == list(range(1, 8))
    assert set(lines[0]) == {"step", "train_loss", "val_loss", "lr", "seconds", "cpu_seconds"}
    with pytest.raises(InputError, match=f"was trained with mode='{mode}', not 'full'"):
        resume_config(tmp_path / "part", {"steps": 9, "mode": "full"})
    assert resume_config(tmp_path / "part", {"known": ("s_prev", "a_prev", "s", "s_next")}).known is None


def test_a_cosine_lr_schedule_falls_to_zero_and_resumes_on_its_curve(tmp_path, data, monkeypatch):
    """``lr_schedule="cosine"``: the logged lr follows the warm-up, then half a cosine to 0 at ``steps``; a 7-step
    run stopped by SIGINT after step 3 and resumed ends with the uninterrupted run's weights."""
    import os
    import signal

    import diffusion.train as tr
    from datagen.errors import Interrupted
    from diffusion.train_config import lr_factor

    cfg = dict(FAST, mode="fixed-target", lr_schedule="cosine", lr_warmup_steps=2, checkpoint_every=100, steps=7)
    whole = train(TrainConfig(data=str(data), out=str(tmp_path / "whole"), **cfg))
    lines = [json.loads(ln) for ln in (tmp_path / "whole" / "metrics.jsonl").read_text().splitlines()]
    want = [1e-3 * lr_factor(k, 7, 2, "cosine") for k in range(7)]
    assert want[:2] == pytest.approx([5e-4, 1e-3]) and want[2] == want[1] and all(x > y for x, y in zip(want[2:], want[3:]))
    assert want[-1] == pytest.approx(1e-3 * 0.5 * (1 + np.cos(0.8 * np.pi)))  # 0 would be the step after the last
    # each line logs the optimiser's lr after its step, the one the next step uses; 0 after the last
    assert [ln["lr"] for ln in lines] == pytest.approx(want[1:] + [0.0], rel=1e-6, abs=1e-12)
    assert lr_factor(6, 7, 2, "constant") == 1.0 and lr_factor(0, 7, 2, "constant") == 0.5

    step, calls = tr.train_step, []

    def signalled_after_3(state, batch):
        step(state, batch)
        calls.append(1)
        if len(calls) == 3:
            os.kill(os.getpid(), signal.SIGINT)  # recorded by the loop's handler; it stops after this step

    monkeypatch.setattr(tr, "train_step", signalled_after_3)
    with pytest.raises(Interrupted):
        train(TrainConfig(data=str(data), out=str(tmp_path / "part"), **cfg))
    monkeypatch.setattr(tr, "train_step", step)
    resumed = train(resume_config(tmp_path / "part"))
    assert resumed.start_step == 3 and resumed.step == 7
    a, b = _weights(tmp_path / "whole"), _weights(tmp_path / "part")
    for f in a:
        for k in a[f]:
            torch.testing.assert_close(a[f][k], b[f][k], rtol=1e-6, atol=1e-7, msg=f"{f}:{k}")
    assert resumed.val_loss == pytest.approx(whole.val_loss, rel=1e-5)
    # resumed with more steps, the first resumed step already runs on the longer curve
    used = []
    monkeypatch.setattr(tr, "train_step", lambda state, batch: used.append(state.optimizer.param_groups[0]["lr"])
                        or step(state, batch))
    train(resume_config(tmp_path / "whole", {"steps": 10}))
    assert used == pytest.approx([1e-3 * lr_factor(k, 10, 2, "cosine") for k in range(7, 10)], rel=1e-9)
    with pytest.raises(InputError, match="unknown lr schedule 'linear'"):
        train(TrainConfig(data=str(data), out=str(tmp_path / "bad"), **dict(cfg, lr_schedule="linear")))


def test_run_directory_round_trips(tmp_path, data):
    res = train(TrainConfig(data=str(data), out=str(tmp_path / "run"), mode="fixed-target", steps=4,
                            checkpoint_every=4, target="mix", history=1, **FAST))
    run = load_run(res.run_dir)
    cfg = run.config
    assert cfg["run_schema"] == 1 and cfg["mode"] == "fixed-target" and cfg["step"] == 4
    assert cfg["channels"] == ["s_prev", "a_prev", "s", "a", "s_next", "s_prev2", "a_prev2"]
    assert cfg["known"] == ["s_prev", "a_prev", "s", "s_next", "s_prev2", "a_prev2"]
    assert cfg["target"] == "mix" and cfg["history"] == 1 and cfg["grid"] == 8 and cfg["preset"] == "tiny"
    assert len(cfg["norm"]["mean"]) == 7 and cfg["step_p95"] > 0 and cfg["noisy_target_max_ratio"] == 0.5
    assert "torch" in cfg["versions"] and cfg["config"]["seed"] == 0 and cfg["config"]["known"] is None
    assert not run.unet.training and isinstance(run.scheduler, DDPMScheduler)
    assert run.scheduler.config.num_train_timesteps == 1000
    # from_pretrained alone gives the same (EMA) weights
    plain = UNet2DModel.from_pretrained(res.run_dir / "unet")
    ema = load_file(res.run_dir / "checkpoint" / "ema.safetensors")
    for name, p in plain.named_parameters():
        assert torch.equal(p, dict(run.unet.named_parameters())[name]) and torch.equal(p, ema[name])
    x = torch.randn(3, 7, 8, 8)
    torch.testing.assert_close(run.denormalize(run.normalize(x)), x)
    assert torch.equal(run.known_mask, torch.tensor([True, True, True, False, True, True, True]))
    with torch.no_grad():
        assert run.unet(run.normalize(x), torch.tensor([10, 500, 999])).sample.shape == (3, 7, 8, 8)


def test_tampered_or_missing_weights_are_refused(tmp_path, data):
    res = train(TrainConfig(data=str(data), out=str(tmp_path / "run"), steps=1, checkpoint_every=1, **FAST))
    weights = res.run_dir / "unet" / "diffusion_pytorch_model.safetensors"
    raw = bytearray(weights.read_bytes())
    raw[-5] ^= 0xFF  # one float of the last tensor
    weights.write_bytes(bytes(raw))
    with pytest.raises(InputError, match="does not match the weights_sha256"):
        load_run(res.run_dir)
    weights.unlink()
    with pytest.raises(InputError, match="missing"):
        load_run(res.run_dir)
    with pytest.raises(InputError, match="not a training run"):
        load_run(tmp_path)


def _cli(capsys, *argv):
    code = main(list(argv))
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def test_bad_inputs_exit_2_with_one_line(tmp_path, data, capsys):
    text = tmp_path / "notes.h5"
    text.write_text("not a dataset\n")
    out = str(tmp_path / "o")
    cases = [
        (["--data", str(tmp_path / "missing.h5")], "no such file"),
        (["--data", str(text)], "not an HDF5 file"),
        (["--data", str(data), "--preset", "paper"], "use --preset tiny or small"),
        (["--data", str(data), "--mode", "half"], "invalid choice: 'half'"),
        (["--data", str(data), "--known", "s,x"], "unknown channel 'x'"),
        (["--data", str(data), "--known", "s_prev,a_prev,s,a,s_next"], "every channel is known"),
        (["--data", str(data), "--batch-size", "500"], "fewer than one batch of 500"),
        (["--data", str(data), "--history", "11"], "no window with history 11"),
        (["--data", str(data), "--num-workers", "-1"], "num-workers must be >= 0"),
        (["--data", str(data), "--lr", "0"], "lr must be > 0"),
    ]
    for extra, message in cases:
        code, err = _cli(capsys, "train", "--out", out, "--steps", "2", "--no-progress", *extra)
        assert code == 2 and len(err) == 1 and message in err[0], (extra, err)
    code, err = _cli(capsys, "train", "--out", str(tmp_path / "never"), "--resume", "--steps", "3")
    assert code == 2 and err == [f"error: {tmp_path / 'never'}: no such run directory"]


def test_nan_loss_stops_with_exit_2_and_keeps_the_last_good_checkpoint(tmp_path, data, capsys, monkeypatch):
    import diffusion.train as tr

    real, calls = tr.diffusion_loss, []

    def sometimes_nan(*args, **kwargs):
        calls.append(1)
        loss = real(*args, **kwargs)
        return loss * float("nan") if len(calls) == 5 else loss

    monkeypatch.setattr(tr, "diffusion_loss", sometimes_nan)
    out = tmp_path / "nan"
    code, err = _cli(capsys, "train", "--data", str(data), "--out", str(out), "--steps", "8", "--batch-size", "16",
                     "--checkpoint-every", "2", "--log-every", "1", "--no-progress")
    assert code == 2 and len(err) == 1
    assert "loss became nan by step 5" in err[0] and "last good checkpoint (step 4)" in err[0]
    assert json.loads((out / "run.json").read_text())["step"] == 4
    run = load_run(out)
    assert all(torch.isfinite(p).all() for p in run.unet.parameters())


def test_command_line_trains_and_prints_a_summary(tmp_path, data, capsys):
    out = tmp_path / "cli"
    before = torch.get_num_threads()
    code = main(["train", "--data", str(data), "--out", str(out), "--mode", "full", "--steps", "3",
                 "--batch-size", "16", "--no-progress", "--threads", "2"])
    printed = capsys.readouterr().out
    assert code == 0
    assert f"{out}: full tiny, steps 0->3, train loss" in printed and "steps/s" in printed
    assert printed.rstrip().endswith(", 2 torch threads") and torch.get_num_threads() == before
    rj = json.loads((out / "run.json").read_text())
    assert rj["mode"] == "full" and np.isfinite(rj["train_loss"])


def test_real_command_exits_2_with_one_line(tmp_path):
    """``python -m diffusion`` in a subprocess: bad input is exit code 2 and one stderr line, no traceback."""
    res = subprocess.run([sys.executable, "-m", "diffusion", "train", "--data", str(tmp_path / "none.h5"),
                          "--out", str(tmp_path / "o"), "--steps", "3"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    assert res.stderr.strip() == f"error: {tmp_path / 'none.h5'}: no such file"


def test_refuses_to_overwrite_a_run(tmp_path, data, capsys):
    out = tmp_path / "once"
    assert _cli(capsys, "train", "--data", str(data), "--out", str(out), "--steps", "1", "--batch-size", "16",
                "--no-progress")[0] == 0
    code, err = _cli(capsys, "train", "--data", str(data), "--out", str(out), "--steps", "3")
    assert code == 2 and len(err) == 1 and "already holds a run; add --resume" in err[0]
    # --overwrite replaces it: a new run from step 0, nothing of the old one left in metrics.jsonl
    assert _cli(capsys, "train", "--data", str(data), "--out", str(out), "--steps", "2", "--batch-size", "16",
                "--log-every", "1", "--val-every", "0", "--seed", "1", "--overwrite", "--no-progress")[0] == 0
    import json

    assert json.loads((out / "run.json").read_text())["config"]["seed"] == 1
    assert [json.loads(ln)["step"] for ln in (out / "metrics.jsonl").read_text().splitlines()] == [1, 2]


def test_tensorboard_is_optional(tmp_path, data, capsys):
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        code, err = _cli(capsys, "train", "--data", str(data), "--out", str(tmp_path / "tb"), "--steps", "1",
                         "--batch-size", "16", "--tensorboard")
        assert code == 2 and len(err) == 1 and "needs the tensorboard package" in err[0]
        assert not (tmp_path / "tb").exists()
    else:
        train(TrainConfig(data=str(data), out=str(tmp_path / "tb"), steps=2, tensorboard=True, **FAST))
        assert any((tmp_path / "tb" / "tensorboard").iterdir())


def test_run_json_is_complete_only_when_training_ends(tmp_path, data, monkeypatch):
    """Issue 17: run.json written at an intermediate checkpoint says complete: false, and from_pretrained
    warns on it; the last step's save marks it complete (no warning)."""
    import warnings

    import diffusion.train as train_mod
    from diffusion import DiffusionController

    real, calls = train_mod.train_step, []

    def crash_on_third(state, batch):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("killed")
        real(state, batch)

    monkeypatch.setattr(train_mod, "train_step", crash_on_third)
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), steps=4, checkpoint_every=2, **FAST)
    with pytest.raises(RuntimeError, match="killed"):
        train(cfg)
    stored = json.loads((tmp_path / "run" / "run.json").read_text())
    assert stored["step"] == 2 and stored["complete"] is False
    with pytest.warns(UserWarning, match="incomplete run"):
        DiffusionController.from_pretrained(tmp_path / "run")
    monkeypatch.setattr(train_mod, "train_step", real)
    train(resume_config(tmp_path / "run", {"steps": 4}))
    assert json.loads((tmp_path / "run" / "run.json").read_text())["complete"] is True
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DiffusionController.from_pretrained(tmp_path / "run")


def test_prediction_is_recorded_loaded_and_fixed_on_resume(tmp_path, data, capsys):
    out = tmp_path / "x0"
    code = main(["train", "--data", str(data), "--out", str(out), "--steps", "2", "--batch-size", "16",
                 "--prediction", "sample", "--checkpoint-every", "1", "--no-progress"])
    assert code == 0
    assert load_run(out).scheduler.config.prediction_type == "sample"
    assert json.loads((out / "run.json").read_text())["config"]["prediction"] == "sample"
    from diffusion import DiffusionController

    ctrl = DiffusionController.from_pretrained(out, steps=2)
    z = np.zeros((2, 8, 8), np.float32)
    a = ctrl.act(z, z, z, z + 0.1)
    assert a.shape == (2, 8, 8) and np.all(np.abs(a) <= 1)
    capsys.readouterr()
    code, err = _cli(capsys, "train", "--out", str(out), "--resume", "--steps", "3", "--prediction", "epsilon")
    assert code == 2 and len(err) == 1 and "prediction='sample'" in err[0], err
    code, err = _cli(capsys, "train", "--data", str(data), "--out", str(tmp_path / "bad"), "--steps", "2",
                     "--prediction", "x1", "--no-progress")
    assert code == 2 and len(err) == 1 and "invalid choice: 'x1'" in err[0], err
