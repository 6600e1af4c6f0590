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
    threads = res["machine"]["threads"]  # what decided the thread counts: environment, cores, pools
    assert threads["env"]["OMP_NUM_THREADS"] == "1" and threads["available_cores"] >= 1 and threads["blas_pools"]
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
    from datagen.bench_render import render_datagen_scale

    table = render_datagen_scale(res)
    assert table.count("| yes |") == 4 and "| diffusion |" in table
    assert "Identical arrays for every worker count and executor in 4 of 4 topologies" in table


@pytest.mark.slow
def test_bench_quick_all_stages(tmp_path):
    out = tmp_path / "bench.json"
    assert main(["bench", "--quick", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["stages"]) == {"build", "datagen", "train", "control", "closedloop"}
    build = res["stages"]["build"]
    assert len(build["rows"]) == 12 and build["newcomer"]["returncode"] == 0


def test_build_table_reads_its_numbers():
    """render_bench_build: one row per family x topology, the reading counts the rows within the target."""
    from datagen.bench_build import render_bench_build

    rows = [{"family": "gain", "topology": t, "N": 32, "make_plant_s": s, "control_cells_s": None if t == "mimo" else 2.0,
             "control_extrapolated": False} for t, s in (("mimo", 0.1), ("diffusion", 0.2), ("random", 0.5))]
    data = {"N": 32, "repeats": 3, "rows": rows, "load_average": 1.0, "threads": {"env": {"OMP_NUM_THREADS": None},
            "available_cores": 2}, "newcomer": {"command": "python -m datagen x", "seconds": 2.5, "target_s": 3.0}}
    md = render_bench_build({"stages": {"build": data}})
    assert "| `gain` | diffusion | 0.200 | – | 2.00 | 10× |" in md
    assert "n/a: one MIMO system" in md and "nan" not in md
    assert "≤ 0.3 s in every repeat in 2 of 3" in md and "no thread environment variable set" in md
    assert "target not met" in md and "≤ 3 s met" in md and "commit not recorded" in md
    # the verdicts come from the repeats: one slow repeat of the command is a miss
    data.update(git_commit="0123456789abcdef", rows=rows[:2])
    data["newcomer"].update(seconds_spread=[2.0, 2.5, 3.4], seconds_runs=[2.0, 2.5, 3.4])
    md = render_bench_build(data)
    assert "target met" in md and "≤ 3 s not met" in md and "max 3.40 s" in md and "`0123456789`" in md


def test_quick_bench_line_says_what_was_measured():
    from eval.bench import render_bench_quick

    data = {"quick": True, "machine": {"threads": {"env": {"OMP_NUM_THREADS": None}, "available_cores": 2,
                                                   "torch_default_threads": 2}},
            "stages": {"datagen": {"wall_seconds": 50.0}, "control": {"wall_seconds": 100.0}}}
    md = render_bench_quick(data)
    assert "| control | 100.0 |" in md and "took 150 s in all: 2-minute target not established" in md
    data["stages"] = {s: {"wall_seconds": 20.0} for s in ("build", "datagen", "train", "control", "closedloop")}
    assert "took 100 s in all: 2-minute target met" in render_bench_quick(data)
    data["total_wall_seconds"] = 130.0  # the whole run, not only the stages, counts
    assert "took 130 s in all: 2-minute target not met" in render_bench_quick(data)
    assert "no thread environment variable set, 2 cores" in md
    del data["machine"]["threads"]
    assert "thread settings not recorded" in render_bench_quick(data)


def test_merge_keeps_other_stages_and_records_each_stages_commit(tmp_path, monkeypatch):
    """``eval bench --merge``: a refreshed stage replaces its old self, the others are kept with their provenance;
    ``datagen.bench --from-eval-bench`` writes the datagen stage of such a JSON with its commit."""
    import sys
    import types

    from eval import bench

    calls = []

    def fake(name):
        mod = types.ModuleType(f"_fake_{name}")
        mod.run_bench = lambda quick: calls.append(name) or {"rows": [{"x": 1.0}], "value": len(calls)}
        monkeypatch.setitem(sys.modules, mod.__name__, mod)
        monkeypatch.setitem(bench.STAGES, name, mod.__name__)

    for name in ("build", "datagen", "train", "control", "closedloop"):
        fake(name)
    out = tmp_path / "b.json"
    out.write_text(json.dumps({"quick": False, "stages": {"train": {"rows": [], "value": "old"},
                                                          "datagen": {"value": "old"}}}))
    res = bench.run_all(["datagen"], quick=False, out=out, merge=True)
    saved = json.loads(out.read_text())
    assert calls == ["datagen"] and saved == json.loads(json.dumps(res))
    assert saved["stages"]["train"] == {"rows": [], "value": "old"} and saved["merged_from"] == ["train"]
    new = saved["stages"]["datagen"]
    assert new["value"] == 1 and "measured_at" in new and "versions" in new and "git_commit" in new
    md = bench.render_performance({**saved, "stages": {"kept": {}, "new": {"git_commit": "abcdef0123456", "measured_at": "T"}}})
    assert "Stages by run: kept: commit not recorded; new: commit `abcdef0123`, T." in md
    with pytest.raises(bench.InputError, match="run the same mode"):
        bench.run_all(["datagen"], quick=True, out=out, merge=True)
    assert main(["bench", "--only", "build", "--out", str(out)]) == 0  # without --merge: only what was run
    assert set(json.loads(out.read_text())["stages"]) == {"build"}


def test_ceiling_counts_a_convolutions_flops_and_renders_its_verdicts():
    """The ceiling stage's FLOP count of a 3x3 convolution is 2 x multiply-adds, and its README reading says a
    target is out of reach only when the arithmetic says so (issue 13)."""
    import torch

    from diffusion.bench_ceiling import counted_flops
    from diffusion.distill_report import render_ceiling

    conv = torch.nn.Conv2d(8, 16, 3, padding=1, bias=False)
    x = torch.randn(2, 8, 10, 10)
    flops, by_op = counted_flops(lambda: conv(x))
    assert flops == 2 * 2 * 16 * 10 * 10 * 8 * 9
    assert set(by_op) == {"aten.convolution"}

    def stage(train_bound, needed_over):
        ceiling = 20.0
        return {"ceiling": {"kernels_gflops": {"mm 1024^3": 19.0, "conv": ceiling}, "best_kernel": "conv",
                            "ceiling_gflops": ceiling},
                "threads": {"cores": 2, "speedups": [1.4, 1.7], "speedup_all_cores": 1.6},
                "rows": [{"workload": "train tiny N=16 B=64", "unit": "steps", "gflop": 23.5, "cpu_s": 1.6,
                          "achieved_gflops": ceiling / train_bound, "share_of_ceiling": 1 / train_bound,
                          "bound": train_bound},
                         {"workload": "forward tiny N=32 B=64", "unit": "passes", "gflop": 31.4, "cpu_s": 2.2,
                          "achieved_gflops": 14.0, "share_of_ceiling": 0.7, "bound": 1.43,
                          "cell_actions_per_ms": 30.0, "needed_gflops": 40.0 * needed_over,
                          "needed_over_ceiling_all_cores": needed_over}]}

    text = render_ceiling(stage(1.43, 5.8))
    assert "70% of the ceiling (at the ceiling's rate 1.43× faster per CPU-second)" in text
    assert "needs 105% of it: out of reach of a faster implementation" in text
    assert "out of reach of this network on this machine (5.8× the ceiling on all 2 cores)" in text
    assert "1.60× the wall steps/s of one thread (repeats 1.40–1.70×" in text
    text = render_ceiling({"stages": {"ceiling": stage(2.5, 0.8)}})
    assert "needs 60% of it: not ruled out by the arithmetic" in text and "within the ceiling on all 2 cores (0.80× of it)" in text


@pytest.mark.slow
def test_bench_ceiling_quick_runs(tmp_path):
    from eval.bench import run_all

    stage = run_all(["ceiling"], quick=True, out=tmp_path / "c.json")["stages"]["ceiling"]
    assert [r["unit"] for r in stage["rows"]] == ["steps", "passes", "passes"]
    for r in stage["rows"]:
        assert r["gflop"] > 0 and r["bound"] == pytest.approx(stage["ceiling"]["ceiling_gflops"] / r["achieved_gflops"])
