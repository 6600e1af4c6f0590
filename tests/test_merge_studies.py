"""scripts/merge_studies.py: a second study's column beside the first's, only on the same episodes."""

import copy
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _study(name, value, baselines=("pid",)):
    proto = dict(split="test", n_plants=8, episodes=16, T=50, scenarios=["zero"], training_seeds=[0, 1, 2],
                 plant_seed=2, episode_seed=2)
    cell = lambda v: {"median_band_reward": v, "ratio_to_oracle": v / 0.9}
    cells = {"zero": {name: cell(value), **{b: cell(0.9) for b in baselines}, "oracle": cell(0.9)}}
    return {"kind": "study", "complete": True, "protocol": proto, "config": {"name": name}, "models": [],
            "git_commit": "x" * 40, "cpu_seconds": 10.0, "seconds": 12.0, "cells": cells}


def _run(tmp_path, base, *parts):
    paths = []
    for i, d in enumerate((base, *parts)):
        paths.append(tmp_path / f"s{i}.json")
        paths[-1].write_text(json.dumps(d))
    out = tmp_path / "out.json"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "merge_studies.py"), *map(str, paths), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT)
    return r, out


def test_the_part_column_lands_after_the_base_model_and_sums_the_cost(tmp_path):
    r, out = _run(tmp_path, _study("ddpm", 0.88), _study("regression-mlp", 0.86, baselines=()))
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert list(doc["cells"]["zero"]) == ["ddpm", "regression-mlp", "pid", "oracle"]
    assert doc["cells"]["zero"]["regression-mlp"]["median_band_reward"] == 0.86
    assert doc["cpu_seconds"] == 20.0 and "regression-mlp" in doc["parts"]


def test_other_episodes_a_duplicate_or_baselines_in_the_part_exit_2(tmp_path):
    other = _study("regression-mlp", 0.86, baselines=())
    other["cells"]["zero"]["oracle"]["median_band_reward"] = 0.91
    r, out = _run(tmp_path, _study("ddpm", 0.88), other)
    assert r.returncode == 2 and "oracles differ" in r.stderr and not out.exists()
    r, _ = _run(tmp_path, _study("ddpm", 0.88), _study("ddpm", 0.8, baselines=()))
    assert r.returncode == 2 and "already in the base" in r.stderr
    r, _ = _run(tmp_path, _study("ddpm", 0.88), _study("mlp", 0.8))
    assert r.returncode == 2 and "baseline columns (pid)" in r.stderr
    fewer = copy.deepcopy(_study("mlp", 0.8, baselines=()))
    fewer["protocol"]["n_plants"] = 4
    r, _ = _run(tmp_path, _study("ddpm", 0.88), fewer)
    assert r.returncode == 2 and "n_plants 4 differs" in r.stderr


def test_a_column_of_an_earlier_study_joins_by_file_and_name(tmp_path):
    """``FILE:COLUMN`` takes one model column (the study's own or one merged into it) with its config and models;
    a baseline column or a missing one is refused with exit 2; the earlier study's cost is not added again."""
    old = _study("ddpm", 0.85)
    old["config"] = {"name": "ddpm", "setpoint_lead": 0.0}
    old["parts"] = {"regression-mlp": {"config": {"name": "regression-mlp"}, "models": ["r0"], "git_commit": "y" * 40,
                                       "cpu_seconds": 5.0}}
    old["cells"]["zero"]["regression-mlp"] = {"median_band_reward": 0.8, "ratio_to_oracle": 0.8 / 0.9}
    base = _study("ddpm-lead", 0.89)
    (tmp_path / "old.json").write_text(json.dumps(old))
    (tmp_path / "base.json").write_text(json.dumps(base))
    cmd = lambda *parts: subprocess.run(  # noqa: E731
        [sys.executable, str(ROOT / "scripts" / "merge_studies.py"), str(tmp_path / "base.json"),
         *(f"{tmp_path / 'old.json'}:{p}" for p in parts), "--out", str(tmp_path / "out.json")],
        capture_output=True, text=True, cwd=ROOT)
    r = cmd("ddpm", "regression-mlp")
    assert r.returncode == 0, r.stderr
    doc = json.loads((tmp_path / "out.json").read_text())
    assert list(doc["cells"]["zero"]) == ["ddpm-lead", "ddpm", "regression-mlp", "pid", "oracle"]
    assert doc["cells"]["zero"]["ddpm"]["median_band_reward"] == 0.85
    assert doc["parts"]["ddpm"]["config"]["setpoint_lead"] == 0.0 and doc["parts"]["regression-mlp"]["models"] == ["r0"]
    assert doc["parts"]["ddpm"]["taken_from"].endswith("old.json") and doc["cpu_seconds"] == 10.0
    for bad, why in (("pid", "is a baseline"), ("nope", "no controller column 'nope'")):
        r = cmd(bad)
        assert r.returncode == 2 and why in r.stderr, r.stderr
