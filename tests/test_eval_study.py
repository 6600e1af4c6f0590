"""``python -m eval study`` at toy size: declared protocol, provenance, cells with intervals, refusals."""

import json
import shutil
import subprocess
import sys

import pytest

from eval.protocol import Protocol
from eval.study import StudyConfig, run_study
from eval.study_report import load_study, render_results, require_test

TOY = ["--seeds", "0", "1", "--plants", "2", "--episodes", "3", "--T", "6", "--scenarios", "constant,per-cell",
       "--data-runs", "16", "--data-plants", "2", "--data-steps", "8", "--train-steps", "3", "--batch-size", "8",
       "--N", "4", "--sampler-steps", "2", "--n-boot", "100", "--baselines", "zero,bang-bang"]


def _study(*args):
    return subprocess.run([sys.executable, "-m", "eval", "study", *args], capture_output=True, text=True, timeout=600)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("study")
    res = _study("--split", "test", *TOY, "--work", str(tmp / "work"), "--out", str(tmp / "res" / "toy.json"))
    assert res.returncode == 0, res.stderr
    return tmp, res.stdout, json.loads((tmp / "res" / "toy.json").read_text())


def test_study_json_declares_protocol_provenance_and_cells(toy):
    tmp, out, doc = toy
    p = doc["protocol"]
    assert (p["split"], p["plant_seed"], p["episode_seed"]) == ("test", 2, 2)
    assert p["validation"] == {"name": "validation", "plant_seed": 1, "episode_seed": 1}
    assert p["training_seeds"] == [0, 1] and not p["publishable"]
    assert "2 plants < 8" in p["shortfalls"] and "2 training seeds < 3" in p["shortfalls"]
    assert len(doc["git_commit"] or "x" * 40) == 40 and "torch" in doc["versions"] and "numpy" in doc["versions"]
    assert doc["config"]["train_steps"] == 3 and doc["seeds"]["training"] == [0, 1]
    assert doc["complete"] and len(doc["models"]) == 2 and len(doc["heldout_plants"]) == 2
    assert all(m["training_plants_recorded"] and m["overlapping_plants"] == [] for m in doc["models"])
    assert all(m["step"] == 3 and 0 < m["train_cpu_seconds"] < 600 for m in doc["models"])  # the table states it
    for sc in ("constant", "per-cell"):
        cells = doc["cells"][sc]
        assert list(cells) == ["zero", "bang-bang", "oracle", "ddpm"]
        d = cells["ddpm"]
        assert d["seeds"] == 2 and d["plants"] == 2 and d["episodes"] == 3
        assert d["median_band_reward"] == pytest.approx(sum(d["per_seed"]) / 2)
        assert d["ci"][0] <= d["median_band_reward"] <= d["ci"][1]
        assert d["ratio_to_oracle"] == pytest.approx(d["median_band_reward"] / cells["oracle"]["median_band_reward"])
        assert cells["oracle"]["ratio_ci"] == [1.0, 1.0]
    # progress lines, and the table a user reads
    assert "below the published protocol" in out and "seed 1: trained" in out and "| per-cell |" in out
    assert "TEST split" in doc["markdown"]


def test_validation_study_refuses_a_name_that_could_pass_for_test(toy, tmp_path):
    tmp, _, _ = toy
    res = _study("--split", "validation", *TOY, "--work", str(tmp / "work"), "--out", str(tmp_path / "final.json"))
    assert res.returncode == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "named *validation*" in res.stderr
    doc = {"protocol": Protocol(split="validation").to_dict()}
    with pytest.raises(ValueError, match="only the test split is reported"):
        require_test(doc)


def test_study_refuses_models_trained_on_its_heldout_plants(toy, tmp_path):
    tmp, _, doc = toy
    runs = []
    for i, m in enumerate(doc["models"]):
        run = tmp_path / f"run{i}"
        shutil.copytree(m["run_dir"], run)
        rj = json.loads((run / "run.json").read_text())
        rj["data"]["plant_hashes"].append(doc["heldout_plants"][1])  # as if it had trained on held-out plant 1
        from diffusion.run import sign_run_json  # re-signed: run.json's own hash would refuse the edit first

        (run / "run.json").write_text(json.dumps(sign_run_json(rj)))
        runs.append(str(run))
    args = ["--split", "test", *TOY, "--model", ",".join(runs), "--out", str(tmp_path / "x.json")]
    res = _study(*args)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: held-out plants [1] are training plants of")
    assert not (tmp_path / "x.json").exists()
    ok = _study(*args, "--allow-train-data")
    assert ok.returncode == 0, ok.stderr
    again = load_study(tmp_path / "x.json")
    assert again["allow_train_data"] and again["models"][0]["overlapping_plants"] == [1]


def test_study_refuses_a_student_on_its_teachers_training_plants(toy, tmp_path):
    """A distilled student's run.json carries its teacher's training plants: the study's guard refuses them."""
    from diffusion.distill import DistillConfig, distill
    from diffusion.run import sign_run_json

    tmp, _, doc = toy
    students = []
    for i, m in enumerate(doc["models"]):
        teacher = tmp_path / f"teacher{i}"
        shutil.copytree(m["run_dir"], teacher)
        rj = json.loads((teacher / "run.json").read_text())
        rj["data"]["plant_hashes"].append(doc["heldout_plants"][0])  # as if the teacher had trained on plant 0
        (teacher / "run.json").write_text(json.dumps(sign_run_json(rj)))
        out = tmp_path / f"student{i}"
        distill(DistillConfig(model=str(teacher), data=m["data"]["path"], out=str(out), steps=2, batch_size=8,
                              val_every=0, progress=False, teacher_steps=2, teacher_samples=2, pool=16, val_windows=8))
        srj = json.loads((out / "run.json").read_text())
        assert set(rj["data"]["plant_hashes"]) <= set(srj["data"]["plant_hashes"])
        assert srj["data"]["generation_seed"] == rj["data"]["generation_seed"]
        students.append(str(out))
    res = _study("--split", "test", *TOY, "--model", ",".join(students), "--out", str(tmp_path / "s.json"))
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines()[-1].startswith("error: held-out plants [0] are training plants of")
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "s.json").exists()


def test_study_runs_small_models_on_a_larger_grid_tiled_and_renders_the_targets(toy, tmp_path):
    """``--model`` trained at N = 4 controls N = 8 as 4 x 4 tiles; the large-grid renderer reads the targets."""
    from eval.results_large import render_results_large, targets

    tmp, _, doc = toy
    runs = ",".join(m["run_dir"] for m in doc["models"])
    out = tmp_path / "large.json"
    res = _study("--split", "test", *TOY, "--N", "8", "--model", runs, "--tiling", "--out", str(out))
    assert res.returncode == 0, res.stderr
    big = load_study(out)
    assert big["config"]["N"] == 8 and big["config"]["tiling"] and [m["grid"] for m in big["models"]] == [4, 4]
    text = render_results_large(big)
    assert "trained on N = 4 and control N = 8 (as tiles of the trained size)" in text
    miss = targets(big)
    low = [sc for sc in big["cells"] if big["cells"][sc]["ddpm"]["ratio_to_oracle"] < 0.95]
    assert miss["ratio"] == low
    assert (f"{len(big['cells']) - len(low)} of {len(big['cells'])}" in text) and (("not met" in text) == bool(
        low or miss["nrmse"]))


def test_study_evaluates_regression_baselines_as_models(toy, tmp_path):
    """Regression run folders (``diffusion.regression``) are models of a study, guarded by their training plants."""
    from diffusion.regression import RegressionConfig, train_regression

    tmp, _, doc = toy
    regs = []
    for i, m in enumerate(doc["models"]):
        out = tmp_path / f"reg{i}"
        train_regression(RegressionConfig(data=m["data"]["path"], out=str(out), network="mlp", hidden=8, steps=3,
                                          batch_size=8, seed=i))
        regs.append(str(out))
    out = tmp_path / "reg.json"
    res = _study("--split", "test", *TOY, "--model", ",".join(regs), "--name", "regression-mlp", "--baselines", "",
                 "--out", str(out))
    assert res.returncode == 0, res.stderr
    r = load_study(out)
    assert list(r["cells"]["constant"]) == ["oracle", "regression-mlp"]
    assert all(m["training_plants_recorded"] for m in r["models"])


def test_cell_recipe_controls_a_held_out_plant_near_the_oracle(tmp_path):
    """Issue 12's toy check of the README's chosen recipe (cell denoiser, v-prediction, fixed-target): trained
    briefly on eight `gain` plants, its closed-loop band reward on a held-out plant is >= 0.9x the one-step
    oracle's and above the zero action's, at zero and constant setpoints (measured 1.00x both; zero action 0.65x, 0.26x)."""
    out = tmp_path / "cell_validation.json"
    res = _study("--split", "validation", "--seeds", "0", "--plants", "1", "--episodes", "4", "--T", "30",
                 "--scenarios", "zero,constant", "--data-runs", "128", "--data-plants", "8", "--train-steps", "600",
                 "--preset", "cell", "--prediction", "v_prediction", "--baselines", "zero", "--n-boot", "100",
                 "--work", str(tmp_path / "work"), "--out", str(out))
    assert res.returncode == 0, res.stderr
    cells = json.loads(out.read_text())["cells"]
    for sc in ("zero", "constant"):
        ddpm, zero = cells[sc]["ddpm"]["ratio_to_oracle"], cells[sc]["zero"]["ratio_to_oracle"]
        print(f"{sc}: ddpm {ddpm:.3f}, zero {zero:.3f} of the oracle")
        assert ddpm >= 0.9 and ddpm > zero, (sc, ddpm, zero)


def test_student_columns_are_judged_against_their_teacher():
    """Issue 13's line in a results block: a ``<teacher>-student`` column is compared with ``<teacher>-k5``
    (the teacher as distillation labels it) when present, else with ``<teacher>``; within 2% per scenario."""
    from eval.results_large import student_gaps, students

    def cell(r):
        return {"ratio_to_oracle": r}

    doc = {"cells": {sc: {"ddpm": cell(1.0), "ddpm-k5": cell(t5), "ddpm-student": cell(s), "pid": cell(1.0)}
                     for sc, t5, s in (("zero", 1.0, 0.99), ("fast", 0.9, 0.87))}}
    assert students(doc) == [("ddpm-student", "ddpm-k5")]
    (_, _, r, within), = student_gaps(doc)
    assert r == pytest.approx([0.99, 0.87 / 0.9]) and within == ["zero"]
    del doc["cells"]["zero"]["ddpm-k5"], doc["cells"]["fast"]["ddpm-k5"]
    assert students(doc) == [("ddpm-student", "ddpm")]
    (_, _, r, within), = student_gaps(doc)
    assert r == pytest.approx([0.99, 0.87]) and within == ["zero"]


def test_results_grid_reads_each_studys_targets():
    """The README's issue-12 grid: one row per test study, ratio target 0.9 for second-order and 0.95 otherwise,
    read from the data; a validation study is refused."""
    from datagen.errors import InputError
    from eval.results_grid import render_results_grid

    def doc(family, ratio, split="test"):
        c = lambda r, b: {"ratio_to_oracle": r, "median_band_reward": b, "nrmse_ratio": 1.0, "ci": [b, b]}  # noqa: E731
        cells = {sc: {"ddpm": c(ratio, 0.9 * ratio), "pid": c(1.0, 0.9), "oracle": c(1.0, 0.9)}
                 for sc in ("zero", "fast")}
        return {"config": {"name": "ddpm", "family": family, "topology": "independent", "N": 8},
                "protocol": {"split": split, "episodes": 16}, "cells": cells, "models": [{"grid": 8}]}

    text = render_results_grid({"a.json": doc("gain", 0.93), "b.json": doc("second-order", 0.93)})
    rows = [r for r in text.splitlines() if r.startswith("| independent")]
    assert "0 of 2 (not zero, fast)" in rows[0] and "| 2 of 2 | 2 of 2 |" in rows[1]
    assert "both met in 1 of 2 rows" in text and "below PID beyond the interval: met in 0 of 2 rows (not: independent `gain` N = 8, zero, fast;" in text
    with pytest.raises(InputError, match="test split"):
        render_results_grid({"v.json": doc("gain", 1.0, split="validation")})
    # a DDPM column with a setpoint lead beside a regression column without one: marked, and said why
    led = doc("gain", 1.0)
    led["config"]["setpoint_lead"] = 0.5
    for sc in led["cells"]:
        led["cells"][sc]["regression-mlp"] = {"ratio_to_oracle": 0.97, "median_band_reward": 0.87}
    led["parts"] = {"regression-mlp": {"config": {"name": "regression-mlp"}}}
    text = render_results_grid({"l.json": led})
    assert "| 2 of 2† |" in text and "not like for like" in text
    led["parts"]["regression-mlp"]["config"]["setpoint_lead"] = 0.5
    assert "†" not in render_results_grid({"l.json": led})
    # likewise a DDPM trained on the opening windows beside a regression column declared without them
    led["config"]["opening"] = True
    text = render_results_grid({"l.json": led})
    assert "| 2 of 2† |" in text and "differ in the training windows of the episodes' opening (`--opening`), so " \
        "that comparison is not like for like" in text and "setpoint lead (`--setpoint-lead`)" not in text
    led["parts"]["regression-mlp"]["config"]["opening"] = True
    assert "†" not in render_results_grid({"l.json": led})
    # approach factors, or training files of other action noise, are not like for like either
    for key, value, words in (("still_approach", 0.85, "the approach factors (`--still-approach`"),
                              ("first_approach", 1.5, "the approach factors (`--still-approach`"),
                              ("noise_low", 0.0, "their training files")):
        led["config"][key] = value
        text = render_results_grid({"l.json": led})
        assert "| 2 of 2† |" in text and words in text and "opening (`--opening`)" not in text, key
        led["parts"]["regression-mlp"]["config"][key] = value
        assert "†" not in render_results_grid({"l.json": led})
    # where both record their models' training files, those decide, not the config (a --model study's is defaults)
    led["models"] = [{"grid": 8, "data": {"path": "runs/w/data/5280897268.h5"}}]
    led["parts"]["regression-mlp"]["models"] = [{"data": {"path": "runs/w/data/557b4d0382.h5"}}]
    assert "| 2 of 2† |" in render_results_grid({"l.json": led})
    led["parts"]["regression-mlp"]["models"] = [{"data": {"path": "elsewhere/data/5280897268.h5"}}]
    led["parts"]["regression-mlp"]["config"]["noise_low"] = None  # the config differs, the recipe hash does not
    assert "†" not in render_results_grid({"l.json": led})
    led["parts"]["regression-mlp"]["models"] = [{"data": {"path": "runs/pred/data_seed0.h5"}}]  # not hash-named:
    assert "| 2 of 2† |" in render_results_grid({"l.json": led})                               # the configs decide


def test_not_below_pid_reads_the_paired_interval_where_the_study_kept_one():
    """``_cells`` gives every column but PID and the oracle a ``vs_pid`` entry (paired DDPM / PID ratio) without
    changing the other numbers; ``targets`` then reads it, and older files keep the unpaired reading."""
    from types import SimpleNamespace

    import numpy as np

    from eval.results_grid import render_results_grid
    from eval.results_large import pid_rule, render_results_large, targets
    from eval.protocol import stack_results, summarise_cell
    from eval.study import _cells

    rng = np.random.default_rng(5)
    plants, eps = 8, 16
    idx = np.repeat(np.arange(plants), eps)
    level = rng.uniform(0.3, 0.9, size=plants)[idx]

    def run(scale, noise=0.002):
        band = np.clip(scale * level + rng.normal(0, noise, size=idx.size), 0, 1)
        return SimpleNamespace(plant_index=idx, band=band, nrmse=1 - band)

    oracle, pid = run(1.0, 0.0), run(0.995, 0.0)
    res = {sc: {"oracle": [oracle], "pid": [pid], "ddpm": [run(0.975) for _ in range(3)]} for sc in ("zero", "fast")}
    proto = Protocol(split="test", n_plants=plants, episodes=eps)
    cells = _cells(res, proto)
    for sc in cells:
        assert "vs_pid" not in cells[sc]["pid"] and "vs_pid" not in cells[sc]["oracle"]
        v = cells[sc]["ddpm"].pop("vs_pid")
        assert v["ratio"] == pytest.approx(cells[sc]["ddpm"]["median_band_reward"] / cells[sc]["pid"]["median_band_reward"])
        assert v["ratio_ci"][1] < 1.0  # 2% below PID on every plant: beyond the paired interval
        assert cells[sc]["ddpm"]["ci"][1] > cells[sc]["pid"]["median_band_reward"]  # hidden by the unpaired one
        i = list(cells).index(sc)
        before = summarise_cell(*stack_results(res[sc]["ddpm"]), *stack_results([oracle]),
                                np.random.default_rng([proto.bootstrap_seed, i + 1, 2]), n_boot=proto.n_boot)
        assert cells[sc]["ddpm"] == before  # the other numbers are those of a study before ``vs_pid``
        cells[sc]["ddpm"]["vs_pid"] = v
    doc = {"config": StudyConfig(out="p.json", name="ddpm", N=8, topology="independent", family="gain").to_dict(),
           "protocol": proto.to_dict(), "cells": cells, "models": [{"grid": 8}]}
    assert pid_rule(doc) == "paired" and targets(doc)["pid"] == ["zero", "fast"]
    text = render_results_grid({"p.json": doc})
    assert "not met (zero, fast) (paired)" in text and "(1 of 1 rows)" in text
    v = cells["fast"]["ddpm"]["vs_pid"]
    block = render_results_large(doc)
    assert "beyond the paired DDPM / PID interval: not met (zero, fast)" in block
    assert f"fast {v['ratio']:.4f} [{v['ratio_ci'][0]:.4f}, {v['ratio_ci'][1]:.4f}] below" in block
    for sc in cells:
        del cells[sc]["ddpm"]["vs_pid"]
    assert pid_rule(doc) == "unpaired" and targets(doc)["pid"] == []
    assert "(paired)" not in render_results_grid({"u.json": doc})


def test_study_cache_resumes_a_killed_training_instead_of_using_it(tmp_path, monkeypatch):
    """A cached model folder whose run.json says ``complete: false`` (its training was killed) is trained again,
    resuming its checkpoint, or from scratch when it has none; a complete one is used as it is."""
    import json

    import diffusion.train as dtrain
    from diffusion.run import cached_run_options
    from eval.study import StudyConfig, _data_recipe, _hash, _make_model, _train_recipe

    cfg = StudyConfig(work=str(tmp_path), out=str(tmp_path / "s.json"))
    data = tmp_path / "data" / f"{_hash(_data_recipe(cfg, 0))}.h5"
    data.parent.mkdir(parents=True)
    data.write_bytes(b"")  # exists: not generated again
    out = tmp_path / "models" / _hash(dict(_train_recipe(cfg, 0), data=data.name))
    assert cached_run_options(out) == {}
    (out / "checkpoint").mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"complete": False}))
    calls = []

    class _Res:
        step, train_loss = cfg.train_steps, 0.5

    def fake_train(c):
        calls.append(c)
        (out / "run.json").write_text(json.dumps({"complete": True}))
        return _Res()

    monkeypatch.setattr(dtrain, "train", fake_train)
    _make_model(cfg, 0, log=lambda s: None)
    assert len(calls) == 1 and calls[0].resume is True and calls[0].steps == cfg.train_steps
    _make_model(cfg, 0, log=lambda s: None)
    assert len(calls) == 1  # complete now: used as it is
    (out / "run.json").write_text(json.dumps({"complete": False}))
    import shutil

    shutil.rmtree(out / "checkpoint")
    assert cached_run_options(out) == {"overwrite": True}  # killed before its first checkpoint: start again


def test_setpoint_lead_wraps_the_learned_controller_only(toy, tmp_path):
    """``--setpoint-lead``: the DDPM column is asked for sp + lead × the setpoint's last change, so on constant
    setpoints its scores equal the plain study's; the JSON and the recipe line record it; the baselines are never
    wrapped; a lead outside [0, 2] is refused with exit 2 and one line."""
    tmp, _, doc = toy
    models = ",".join(m["run_dir"] for m in doc["models"])
    out = tmp_path / "lead.json"
    res = _study("--split", "test", *TOY, "--model", models, "--setpoint-lead", "0.5", "--out", str(out))
    assert res.returncode == 0, res.stderr
    led = load_study(out)
    assert led["config"]["setpoint_lead"] == 0.5 and "setpoint lead 0.5" in led["markdown"]
    assert "setpoint lead 0.5 (asked for sp + 0.5" in render_results(led)
    for sc in ("constant", "per-cell"):
        for name in ("ddpm", "zero", "bang-bang", "oracle"):
            assert led["cells"][sc][name]["per_seed"] == doc["cells"][sc][name]["per_seed"], (sc, name)
    bad = _study("--split", "test", *TOY, "--model", models, "--setpoint-lead", "3", "--out", str(tmp_path / "b.json"))
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and "setpoint_lead" in bad.stderr


def test_still_approach_changes_the_learned_column_only_and_validation2_is_a_split_of_its_own(toy, tmp_path):
    """``--still-approach k`` (still setpoints: asked for s + k (sp - s)) changes only the DDPM column, and is
    recorded in the JSON and the recipe line; ``--split validation2`` runs on its own plants and episodes (seed
    3), and its file must say validation; k outside (0, 1] (``--first-approach``: (0, 2]) exits 2 with one line."""
    tmp, _, doc = toy
    models = ",".join(m["run_dir"] for m in doc["models"])
    out = tmp_path / "still.json"
    res = _study("--split", "test", *TOY, "--model", models, "--still-approach", "0.5", "--out", str(out))
    assert res.returncode == 0, res.stderr
    st = load_study(out)
    assert st["config"]["still_approach"] == 0.5 and "still approach 0.5 (asked for s + 0.5" in render_results(st)
    for name in ("zero", "bang-bang", "oracle"):
        assert st["cells"]["constant"][name]["per_seed"] == doc["cells"]["constant"][name]["per_seed"], name
    assert st["cells"]["constant"]["ddpm"]["per_seed"] != doc["cells"]["constant"]["ddpm"]["per_seed"]
    for flag, value, field in (("--still-approach", "0", "still_approach"), ("--first-approach", "3", "first_approach")):
        bad = _study("--split", "test", *TOY, "--model", models, flag, value, "--out", str(tmp_path / "b.json"))
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1 and field in bad.stderr
    named = _study("--split", "validation2", *TOY, "--model", models, "--out", str(tmp_path / "v2.json"))
    assert named.returncode == 2 and "validation" in named.stderr
    v2 = tmp_path / "v2_validation2.json"
    assert _study("--split", "validation2", *TOY, "--model", models, "--out", str(v2)).returncode == 0
    p = load_study(v2)["protocol"]
    assert (p["split"], p["plant_seed"], p["episode_seed"]) == ("validation2", 3, 3)


def test_opening_reaches_the_trainer_and_keys_a_model_folder_of_its_own(tmp_path, monkeypatch):
    """``--opening`` goes into the training recipe (so into the model's cache folder name) only when set: every
    model trained before the option existed keeps its folder; with it, the trainer is asked for it."""
    import dataclasses

    import diffusion.train as dtrain
    from eval.study import StudyConfig, _data_recipe, _hash, _make_model, _train_recipe

    cfg = StudyConfig(work=str(tmp_path), out=str(tmp_path / "s.json"), history=2)
    assert "opening" not in _train_recipe(cfg, 0)
    on = dataclasses.replace(cfg, opening=True)
    assert _train_recipe(on, 0)["opening"] is True
    data = tmp_path / "data" / f"{_hash(_data_recipe(on, 0))}.h5"
    data.parent.mkdir(parents=True)
    data.write_bytes(b"")
    calls = []

    class _Res:
        step, train_loss = cfg.train_steps, 0.5

    monkeypatch.setattr(dtrain, "train", lambda c: calls.append(c) or _Res())
    out = _make_model(on, 0, log=lambda s: None)
    assert calls[0].opening is True and calls[0].history == 2
    assert out.name != _hash(dict(_train_recipe(cfg, 0), data=data.name))
    assert "lr_schedule" not in _train_recipe(cfg, 0)  # the same for --lr-schedule and --first-weight
    assert "first_weight" not in _train_recipe(cfg, 0)
    calls.clear()
    _make_model(dataclasses.replace(cfg, first_weight=4), 0, log=lambda s: None)
    assert calls[0].first_weight == 4
    from datagen.errors import InputError

    for bad, match in ((dict(combine="mean"), "unknown combine 'mean'"), (dict(lr_schedule="step"), "unknown lr schedule"),
                       (dict(noise_low=0.5), r"noise-low must be in \[0, noise = 0.3\]"),
                       (dict(first_weight=0), "first-weight must be an integer >= 1")):
        with pytest.raises(InputError, match=match):  # refused up front, before any file is generated
            dataclasses.replace(cfg, **bad)
    cos = dataclasses.replace(on, lr_schedule="cosine")
    out2 = _make_model(cos, 0, log=lambda s: None)
    assert calls[1].lr_schedule == "cosine" and out2.name not in (out.name, _hash(dict(_train_recipe(cfg, 0), data=data.name)))


def test_the_study_header_names_a_first_approach_of_one_only_where_it_differs_from_none():
    """``first_approach`` 1 asks for the plain setpoint at the first call: the same as None unless the still
    approach is not 1, and only then does the header name it."""
    from eval.study_report import study_markdown

    cell = {"median_band_reward": 0.9, "ratio_to_oracle": 1.0, "ratio_ci": [0.99, 1.01]}
    doc = lambda **cfg: {"protocol": {"split": "test", "training_seeds": [0], "n_plants": 8, "episodes": 16, "T": 50},  # noqa: E731
                         "config": dict(topology="independent", family="gain", N=8, name="d", **cfg),
                         "cells": {"zero": {"d": cell, "oracle": cell}}}
    head = lambda **cfg: study_markdown(doc(**cfg)).splitlines()[0]  # noqa: E731
    assert "approach" not in head(still_approach=1.0, first_approach=1.0)
    assert head(still_approach=0.85, first_approach=1.0).endswith(", still approach 0.85, first approach 1")
    assert head(still_approach=0.85).endswith(", still approach 0.85")
    assert head(first_approach=1.5).endswith(", first approach 1.5")
