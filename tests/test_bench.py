"""``python -m eval bench --quick`` smoke run: the JSON has its fields and every ratio is a positive number.

Speeds themselves are never asserted (DEVELOPERS.md: speed targets live in the benchmark, not in tests).
The train and control stages have their own row tests (tests/test_train_bench.py, tests/test_sample_bench.py).
"""

import json
import math

import pytest

from eval.__main__ import main


def test_bench_quick_writes_json_with_positive_ratios(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--only", "datagen,closedloop", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["quick"] is True and res["machine"]["cpu_count"] >= 1
    dg = res["stages"]["datagen"]["rows"]
    assert {r["topology"] for r in dg} == {"mimo", "independent", "diffusion", "random"}
    cl = res["stages"]["closedloop"]["rows"]
    assert [r["controller"] for r in cl] == ["oracle", "pid", "ddpm tiny ddim-10"]
    ratios = [r["ratio"] for r in dg] + [r["sim_ratio"] for r in dg] + [r["ratio_to_oracle_speed"] for r in cl]
    assert all(isinstance(v, float) and math.isfinite(v) and v > 0 for v in ratios)
    printed = capsys.readouterr().out
    assert "== datagen" in printed and "== closedloop" in printed
    # issue 15: one worker and a pool of two give identical arrays; the README block renders from this JSON
    assert all(r["same_arrays"] is True and r["speedup_2w"] > 0 for r in dg)
    from datagen.bench import render_datagen_scale

    table = render_datagen_scale(res)
    assert table.count("| yes |") == 4 and "| diffusion |" in table
    assert "Identical arrays for every worker count and executor in 4 of 4 topologies" in table


@pytest.mark.slow
def test_bench_quick_all_stages(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--out", str(out)]) == 0
    assert set(json.loads(out.read_text())["stages"]) == {"datagen", "train", "control", "closedloop"}
