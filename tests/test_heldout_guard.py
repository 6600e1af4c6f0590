"""Held-out guard: run.json names the plants a model trained on, and evaluation refuses them (issue 11)."""

import copy
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from datagen.fingerprint import dataset_fingerprint, plant_hash
from datagen.generate import GenerateConfig, generate
from datagen.shards import build_plant
from eval.closedloop import heldout_plants
from eval.evaluate import training_overlap


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from diffusion.train import TrainConfig, train

    tmp = tmp_path_factory.mktemp("guard")
    cfg = GenerateConfig(out=str(tmp / "train.h5"), topology="independent", grid=4, family="gain", runs=8, steps=6,
                         plants=2, seed=5)
    generate(cfg)
    train(TrainConfig(data=cfg.out, out=str(tmp / "run"), steps=2, batch_size=4, progress=False, device="cpu",
                      checkpoint_every=10**9, val_every=0))
    other = dataclasses.replace(cfg, out=str(tmp / "other.h5"), seed=6)
    generate(other)
    return tmp, cfg


def test_run_json_records_the_training_plants(trained):
    tmp, cfg = trained
    data = json.loads((tmp / "run" / "run.json").read_text())["data"]
    assert (data["generation_seed"], data["topology"], data["family"]) == (5, "independent", "gain")
    expected = [plant_hash(build_plant(dataclasses.asdict(cfg), p)) for p in range(2)]
    assert data["plant_hashes"] == expected == dataset_fingerprint(cfg.out)["plant_hashes"]
    assert len(set(expected)) == 2


def test_overlap_found_for_the_training_file_and_not_for_fresh_plants(trained):
    tmp, cfg = trained
    rj = json.loads((tmp / "run" / "run.json").read_text())
    assert training_overlap(cfg.out, rj)  # the model's own training file
    fresh = heldout_plants("independent", 4, "gain", n=2, seed=2)
    assert training_overlap(str(tmp / "other.h5"), rj, fresh) == []
    own = [build_plant(dataclasses.asdict(cfg), 1)]
    assert training_overlap(str(tmp / "other.h5"), rj, own) == ["closed-loop plants [0] are training plants"]


def test_eval_report_on_the_training_file_exits_2_with_one_line(trained):
    tmp, cfg = trained
    argv = [sys.executable, "-m", "eval", "report", "--model", str(tmp / "run"), "--data", cfg.out, "--out",
            str(tmp / "rep"), "--episodes", "1", "--plants", "1", "--T", "3", "--offline-windows", "0",
            "--scenarios", "zero"]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "not held out" in lines[0] and "--allow-train-data" in lines[0]
    assert not (tmp / "rep").exists()


def test_allow_train_data_runs_and_the_report_says_so(trained):
    from eval.evaluate import ReportConfig, evaluate

    tmp, cfg = trained
    rc = ReportConfig(models=(str(tmp / "run"),), data=cfg.out, out=str(tmp / "rep2"), episodes=1, plants=1, T=3,
                      offline_windows=0, scenarios=("zero",), baselines=("zero",), allow_train_data=True)
    metrics, _ = evaluate(rc, progress=lambda s: None)
    assert metrics["summary"].startswith("WARNING: evaluated on training data (--allow-train-data)")
    assert metrics["held_out_check"]["allow_train_data"] is True
    assert np.isfinite(metrics["closed_loop"]["independent/gain"]["zero"]["oracle"]["median_band_reward"])


def test_eval_report_setpoint_lead_wraps_only_the_ddpm_and_leaves_constant_setpoints_alone(trained):
    """``eval report --setpoint-lead``: a constant setpoint gives the same DDPM scores as no lead, a moving one
    (``fast``) does not; the baselines are the same; the summary names the lead; a bad lead exits 2 at once."""
    from eval.evaluate import ReportConfig, evaluate

    tmp, cfg = trained
    base = dict(models=(str(tmp / "run"),), data=cfg.out, episodes=2, plants=1, T=6, offline_windows=0,
                scenarios=("constant", "fast"), baselines=("pid",), allow_train_data=True, progress=False)
    runs = {lead: evaluate(ReportConfig(out=str(tmp / f"lead{lead}"), setpoint_lead=lead, **base),
                           progress=lambda s: None)[0] for lead in (0.0, 0.5)}
    cl = {lead: m["closed_loop"]["independent/gain"] for lead, m in runs.items()}
    ddpm = [k for k in cl[0.0]["constant"] if k.startswith("ddpm")][0]
    assert cl[0.5]["constant"][ddpm]["median_band_reward"] == cl[0.0]["constant"][ddpm]["median_band_reward"]
    assert cl[0.5]["fast"][ddpm]["median_nrmse"] != cl[0.0]["fast"][ddpm]["median_nrmse"]
    same = ("median_band_reward", "median_nrmse")
    assert [cl[0.5]["fast"]["pid"][k] for k in same] == [cl[0.0]["fast"]["pid"][k] for k in same]
    assert "setpoint lead 0.5" in runs[0.5]["summary"] and "setpoint lead" not in runs[0.0]["summary"]
    argv = [sys.executable, "-m", "eval", "report", "--model", str(tmp / "run"), "--data", cfg.out, "--out",
            str(tmp / "bad"), "--setpoint-lead", "3", "--allow-train-data"]
    res = subprocess.run(argv, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and "setpoint_lead" in res.stderr
    assert not (tmp / "bad").exists()


def test_eval_report_takes_the_approach_factors_of_a_study_recipe(trained):
    """``eval report --still-approach`` / ``--first-approach`` (the recipes chosen through ``eval study``): a still
    setpoint gives other DDPM scores than without them, the baselines' are unchanged, the summary names both, and
    a factor out of range exits 2 with one line before any work."""
    from eval.evaluate import ReportConfig, evaluate

    tmp, cfg = trained
    base = dict(models=(str(tmp / "run"),), data=cfg.out, episodes=2, plants=1, T=6, offline_windows=0,
                scenarios=("zero",), baselines=("pid",), allow_train_data=True, progress=False)
    plain = evaluate(ReportConfig(out=str(tmp / "plain"), **base), progress=lambda s: None)[0]
    both = evaluate(ReportConfig(out=str(tmp / "both"), still_approach=0.5, first_approach=1.5, **base),
                    progress=lambda s: None)[0]
    cl = {k: m["closed_loop"]["independent/gain"]["zero"] for k, m in (("plain", plain), ("both", both))}
    ddpm = [k for k in cl["plain"] if k.startswith("ddpm")][0]
    assert cl["both"][ddpm]["median_nrmse"] != cl["plain"][ddpm]["median_nrmse"]
    assert cl["both"]["pid"]["median_nrmse"] == cl["plain"]["pid"]["median_nrmse"]
    assert "still approach 0.5, first approach 1.5" in both["summary"] and "approach" not in plain["summary"]
    first = evaluate(ReportConfig(out=str(tmp / "first"), first_approach=1.5, **base), progress=lambda s: None)[0]
    cl["first"] = first["closed_loop"]["independent/gain"]["zero"]
    assert cl["first"][ddpm]["median_nrmse"] != cl["plain"][ddpm]["median_nrmse"]  # the first call alone
    assert "first approach 1.5" in first["summary"] and "still approach" not in first["summary"]
    for flag, value, name in (("--still-approach", "1.5", "still_approach"), ("--first-approach", "0", "first_approach")):
        argv = [sys.executable, "-m", "eval", "report", "--model", str(tmp / "run"), "--data", cfg.out, "--out",
                str(tmp / "bad"), flag, value, "--allow-train-data"]
        res = subprocess.run(argv, capture_output=True, text=True, timeout=300)
        assert res.returncode == 2 and res.stderr.strip().count("\n") == 0 and name in res.stderr
        assert not (tmp / "bad").exists()


def _nudged(plant, ulps: int):
    """The same plant with every cell value moved ``ulps`` float64 steps up (another machine's BLAS last bits)."""
    p = copy.deepcopy(plant)
    for name in ("cell_A", "cell_B", "cell_C"):
        a = np.asarray(getattr(p, name), dtype=np.float64).copy()
        for _ in range(ulps):
            a = np.nextafter(a, np.inf)
        setattr(p, name, a)
    return p


def test_the_guard_still_sees_a_training_plant_whose_last_bits_differ_and_reads_older_float64_hashes():
    from datagen.fingerprint import hash_kind, overlap_plants

    plants = heldout_plants("independent", 8, "first-order", n=3, seed=2)
    recorded = [plant_hash(p) for p in plants]
    assert {hash_kind(h) for h in recorded} == {"f32"} and all(h.startswith("sha256f32:") for h in recorded)
    # a few ulps in every cell value (what two machines' expm gave for the same seeds): the same hash
    nudged = [_nudged(p, 3) for p in plants]
    assert [plant_hash(p) for p in nudged] == recorded
    assert overlap_plants(nudged, recorded[1:2]) == [1]
    # the exact float64 hash that older run.json files record does not survive that, but still matches itself
    old = [plant_hash(p, "f64") for p in plants]
    assert [plant_hash(p, "f64") for p in nudged] != old and all(h.startswith("sha256:") for h in old)
    assert overlap_plants(plants, old[2:]) == [2] and overlap_plants(plants, [recorded[0], old[2]]) == [0, 2]
    # a different plant is a different hash
    other = heldout_plants("independent", 8, "first-order", n=3, seed=1)
    assert overlap_plants(other, recorded) == []
    with pytest.raises(ValueError, match="not a plant hash"):
        hash_kind("md5:00")
