"""``python -m eval render``: README tables equal their render from committed JSON (issue 11)."""

import json
import subprocess
import sys

import pytest

from eval.bench import render_performance
from eval.render import REGISTRY, ROOT, render_file, render_text
from eval.study_report import render_results
from eval.tables import render_reference


def test_readme_equals_its_render():
    text = (ROOT / "README.md").read_text()
    assert render_text(text) == text, "README.md differs from its render: run `python -m eval render`"


def test_readme_has_no_traceback():
    assert "Traceback (most recent call last)" not in (ROOT / "README.md").read_text()


def _toy(tmp_path):
    (tmp_path / "d.json").write_text(json.dumps({"rows": [1, 2, 3]}))
    readme = tmp_path / "README.md"
    readme.write_text("# t\n\n<!-- BEGIN rendered:toy -->\nstale 9 9 9\n<!-- END rendered:toy -->\n\ntail\n")
    return readme, {"toy": (("d.json",), "tests_render_helper:render_toy")}


def test_render_rewrites_only_the_block_and_check_reports_staleness(tmp_path, monkeypatch, capsys):
    mod = type(sys)("tests_render_helper")
    mod.render_toy = lambda d: f"| n |\n|---|\n| {len(d['rows'])} |"
    monkeypatch.setitem(sys.modules, "tests_render_helper", mod)
    readme, reg = _toy(tmp_path)
    assert render_file(readme, check=True, registry=reg, root=tmp_path) == 1
    assert "differs from its render in toy" in capsys.readouterr().out
    assert render_file(readme, registry=reg, root=tmp_path) == 0
    assert readme.read_text() == "# t\n\n<!-- BEGIN rendered:toy -->\n| n |\n|---|\n| 3 |\n<!-- END rendered:toy -->\n\ntail\n"
    assert render_file(readme, check=True, registry=reg, root=tmp_path) == 0
    (tmp_path / "d.json").write_text(json.dumps({"rows": [1]}))  # the JSON changes: the README is stale again
    assert render_file(readme, check=True, registry=reg, root=tmp_path) == 1


def test_render_refuses_missing_blocks_and_missing_json(tmp_path, monkeypatch):
    from datagen.errors import InputError

    mod = type(sys)("tests_render_helper")
    mod.render_toy = lambda d: "x"
    monkeypatch.setitem(sys.modules, "tests_render_helper", mod)
    readme, reg = _toy(tmp_path)
    with pytest.raises(InputError, match="no block for registered section 'other'"):
        render_text(readme.read_text(), {**reg, "other": (("d.json",), "tests_render_helper:render_toy")}, tmp_path)
    with pytest.raises(InputError, match="not in eval.render.REGISTRY"):
        render_text(readme.read_text(), {}, tmp_path)
    (tmp_path / "d.json").unlink()
    with pytest.raises(InputError, match="d.json: no such JSON"):
        render_text(readme.read_text(), reg, tmp_path)


def test_check_command_exits_1_on_a_stale_copy(tmp_path):
    stale = tmp_path / "README.md"
    stale.write_text((ROOT / "README.md").read_text().replace("<!-- END rendered:results -->",
                                                              "typed by hand\n<!-- END rendered:results -->"))
    res = subprocess.run([sys.executable, "-m", "eval", "render", "--check", "--readme", str(stale)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 1 and "differs from its render in results" in res.stdout


def test_registry_renderers_turn_their_json_into_tables():
    assert set(REGISTRY) >= {"results", "reference-N16", "reference-N8", "performance"}
    bench = json.loads((ROOT / "data/bench/bench_full.json").read_text())
    perf = render_performance(bench)
    tiny = next(r for r in bench["stages"]["control"]["rows"] if r["preset"] == "tiny" and r["B"] == 1)
    assert f"{tiny['ms_per_control_step']:.0f} ms" in perf
    # a target is met only when the whole spread is inside it: a repeat at +7.1% fails "<= 5%"
    spread = bench["stages"]["train"]["presets"]["tiny"]["overhead_per_repeat"]
    assert max(spread) > 0.05 and "tiny not met (the spread crosses it)" in perf
    ref = json.loads((ROOT / "data/eval_reference_N16.json").read_text())
    text = render_reference(ref)
    oracle = ref["tables"]["gain"]["cells"]["varying"]["oracle"]["median_band_reward"]
    assert f"| `gain` | varying |" in text and f"| {oracle:.3f} |" in text


def test_results_render_refuses_a_validation_study():
    from datagen.errors import InputError
    from eval.protocol import Protocol

    with pytest.raises(InputError, match="only the test split is reported"):
        render_results({"protocol": Protocol(split="validation").to_dict(), "config": {}, "cells": {}})
