"""Every Python snippet of README.md runs (issue 20): the shell blocks are ``scripts/readme_check.sh``'s job.

The snippets continue the README's walkthrough, so each runs in a folder holding what the walkthrough made
before it: ``runs/gain16``, a tiny run on a 16×16 grid (random weights: what is checked is that the code
runs and returns what the comments say, not how well it controls). The closed-loop snippet runs at toy size:
``TOY`` replaces its sizes (4 plants × 16 episodes × T = 50, minutes of DDIM) by 1 × 2 × T = 5, and the
test fails if README no longer holds the text it replaces.
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("readme_blocks", ROOT / "scripts" / "readme_blocks.py")
readme_blocks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_blocks)

SNIPPETS = readme_blocks.python_snippets((ROOT / "README.md").read_text())

TOY = {"n=4": "n=1", "ClosedLoopConfig(episodes=16, T=50)": "ClosedLoopConfig(episodes=2, T=5)"}
"""Closed-loop sizes of the compare snippet -> toy sizes."""


def _first_line(s: dict) -> str:
    return next(ln for ln in s["code"].splitlines() if "import" not in ln)[:40]


@pytest.fixture(scope="module")
def walkthrough(tmp_path_factory) -> Path:
    """A folder holding ``runs/gain16``: a tiny fixed-target run for N = 16 (as `python -m diffusion train`
    writes it)."""
    import torch
    from diffusers import DDPMScheduler

    from datagen.schema import CHANNELS
    from diffusion.presets import make_unet
    from diffusion.run import save_run

    root = tmp_path_factory.mktemp("walkthrough")
    torch.manual_seed(0)
    meta = {"mode": "fixed-target", "channels": list(CHANNELS), "known": [c for c in CHANNELS if c != "a"],
            "grid": 16, "preset": "tiny", "norm": {"mean": [0.0] * 5, "std": [1.0] * 5}, "target": "s_next",
            "noisy_target_max_ratio": 0.5, "step_p95": 0.1, "history": 0, "seed": 0, "step": 0, "config": {},
            "versions": {}}
    save_run(root / "runs" / "gain16", make_unet("tiny", 5, 16), DDPMScheduler(num_train_timesteps=50), meta)
    return root


def test_readme_has_the_snippets_this_file_expects():
    assert len(SNIPPETS) >= 4
    assert sum(all(k in s["code"] for k in TOY) for s in SNIPPETS) == 1, "the compare snippet changed; update TOY"


SLOW = ("baseline_controllers",)
"""Snippets that take minutes even at toy size (PID/LQR tuning on training plants at N = 16: ~90 s): slow tests."""


@pytest.mark.parametrize("snippet", [pytest.param(s, marks=pytest.mark.slow) if any(k in s["code"] for k in SLOW)
                                     else s for s in SNIPPETS], ids=[f"README.md:{s['line']}" for s in SNIPPETS])
def test_readme_python_snippet_runs(snippet, walkthrough, monkeypatch, capsys):
    if snippet["skip"]:
        pytest.skip(snippet["skip"])
    if "gymnasium" in snippet["code"]:
        pytest.importorskip("gymnasium")
    code = snippet["code"]
    for old, new in TOY.items():
        code = code.replace(old, new)
    monkeypatch.chdir(walkthrough)
    scope: dict = {}
    exec(compile(code, f"README.md:{snippet['line']}", "exec"), scope)
    # what the comments promise, where a snippet names it
    if "ctrl.act" in code:
        a = scope["a"]
        assert a.shape == (4, 16, 16) and a.dtype == np.float32 and np.abs(a).max() <= 1.0
    if "plant.step" in code:
        assert scope["s"].shape == (16, 8, 8) and scope["x"].shape == (16, scope["plant"].n_x)
    if "tracking_table" in code:
        out = capsys.readouterr().out
        assert all(sc in out for sc in ("zero", "constant", "varying")) and "ddpm" in out


def _check_record(**kw) -> dict:
    rec = {"commit": "0123456789abcdef", "date": "2026-12-16T20:00:00Z", "size": "toy", "result": "pass",
           "exit_code": 0, "wall_seconds": 1445, "commands_ok": 30, "commands_failed": 0, "commands_skipped": 22,
           "commands_not_reached": 0, "first_failure": None,
           "machine": {"cores": 2, "load_average_1min_at_end": 6.1}, "commands": []}
    return {**rec, **kw}


def test_last_readme_check_line_says_pass_or_where_it_failed():
    from eval.readme_status import render_readme_check

    line = render_readme_check(_check_record())
    assert "**pass**" in line and "30 of 30" in line and "22 lines skipped" in line and "24 min 5 s" in line
    assert "`0123456789`" in line and "README_CHECK_SIZE=toy" in line
    fail = render_readme_check(_check_record(result="fail", exit_code=2, commands_ok=7, commands_failed=1,
                                             commands_not_reached=20, first_failure={"line": 205, "readme": "x",
                                                                                     "exit_code": 2}))
    assert "**FAIL**" in fail and "README line 205" in fail and "20 not reached" in fail and "pass" not in fail


def test_committed_readme_check_record_is_consistent():
    """data/readme_check.json as scripts/readme_check.sh writes it: the counts are those of its command list."""
    import json

    rec = json.loads((ROOT / "data" / "readme_check.json").read_text())
    ran = [c for c in rec["commands"] if "exit_code" in c]
    assert rec["commands_ok"] == sum(c["exit_code"] == 0 for c in ran)
    assert rec["commands_failed"] == sum(c["exit_code"] != 0 for c in ran)
    assert rec["commands_skipped"] == sum("skipped" in c for c in rec["commands"])
    assert (rec["result"] == "pass") == (rec["exit_code"] == 0 and rec["commands_failed"] == 0 and rec["commands_ok"] > 0)
    assert all(isinstance(c["seconds"], int) and c["seconds"] >= 0 for c in ran)


def test_readme_timings_paragraph_from_its_json():
    from eval.readme_status import render_readme_timings

    e = {"commit": "abcdef0123456", "date": "2026-12-16T20:00:00Z", "install": "reused: x", "load_average_1min": [3.0, 7.5],
         "exit_code": 0, "wall_seconds": 492.0, "cpu_seconds": 450.0}
    text = render_readme_timings({"machine": {"cores": 2}, "commands": [
        {**e, "name": "demo", "command": "bash scripts/demo.sh", "pipeline_seconds": 437.0},
        {**e, "name": "test", "command": "bash scripts/test.sh", "pytest_summary": "235 passed, 1 skipped",
         "pytest_seconds": 101.0, "test_run_cpu_minutes": 3.71}]})
    assert "`bash scripts/demo.sh` 8 min 12 s wall, 7.50 CPU-min" in text and "pipeline after the install 7 min 17 s" in text
    assert "235 passed, 1 skipped in 1 min 41 s" in text and "3.71 CPU-min" in text and "load average 3–7.5" in text
    assert "downloaded nothing" in text
    assert "FAILED (exit code 1)" in render_readme_timings({"machine": {"cores": 2}, "commands": [{**e, "exit_code": 1,
                                                           "name": "test", "command": "bash scripts/test.sh"}]})


def test_toy_sizes_leave_resume_lines_alone_and_cap_every_long_command():
    cmds = readme_blocks.shell_commands((ROOT / "README.md").read_text(), "toy")
    run = [c["run"] for c in cmds if c["run"]]
    assert any("distill" in r and "--pool 64" in r for r in run)
    assert all("--pool" not in r for r in run if "--resume" in r)  # a resume takes its settings from the run
    for r in run:
        for opt, cap in (("--steps", 1000), ("--episodes", 2), ("--runs", 32)):
            for m in re.finditer(rf"{opt} (\d+)", r):
                if "datagen" in r and opt == "--steps":
                    continue
                assert int(m.group(1)) <= cap, r


def test_printed_tables_show_4_significant_digits_also_inside_lists():
    from datagen.plaintext import format_table

    text = format_table([{"topology": "diffusion", "s": 0.05200888400031545, "repeats": [9882.547001985316, 0.5]}])
    assert "0.05201" in text and "[9883, 0.5]" in text and "9882.547" not in text


def test_toy_appends_only_the_options_a_command_lacks():
    """A README command that names ``--switches`` keeps its own; the toy ``--topologies`` / ``--work`` are added."""
    r = readme_blocks.toy("python -m eval.plant_switch --families gain --switches gain-flip --train-steps 1000 --out a.json")
    assert "--switches gain-flip" in r and "--switches redraw" not in r
    assert "--topologies independent" in r and "--work runs/readme_check_switch" in r and "--train-steps 40" in r
    r = readme_blocks.toy("python -m eval.plant_switch --plants 4 --out a.json")
    assert r.endswith("--topologies independent --switches redraw --work runs/readme_check_switch")
