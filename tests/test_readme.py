"""Every Python snippet of README.md runs (issue 20): the shell blocks are ``scripts/readme_check.sh``'s job.

The snippets continue the README's walkthrough, so each runs in a folder holding what the walkthrough made
before it: ``runs/gain16``, a tiny run on a 16×16 grid (random weights: what is checked is that the code
runs and returns what the comments say, not how well it controls). The closed-loop snippet runs at toy size:
``TOY`` replaces its sizes (4 plants × 16 episodes × T = 50, minutes of DDIM) by 1 × 2 × T = 5, and the
test fails if README no longer holds the text it replaces.
"""

from __future__ import annotations

import importlib.util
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
