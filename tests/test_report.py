"""The HTML report: every figure renders in headless Chromium, every number equals metrics.json."""

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from eval import figures
from eval.report import NUMBER_FORMAT, lookup, write_report

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _synthetic(tmp_path):
    rng = np.random.default_rng(0)
    ctrls = ["oracle", "ddpm", "pid", "zero"]
    rewards = {sc: {c: list(rng.uniform(0.1, 1.0, 12)) for c in ctrls} for sc in ("zero", "constant", "varying")}
    metrics = {
        "summary": "synthetic",
        "provenance": {"seed": 0},
        "closed_loop": {
            "independent/gain": {
                sc: {c: {"median_band_reward": float(np.median(v)), "ratio_to_oracle": float(np.median(v)) / 0.9,
                         "median_nrmse": 0.1 * (i + 1)} for i, (c, v) in enumerate(per.items())}
                for sc, per in rewards.items()
            }
        },
        "offline": {"fixed-target": {m: {"action_precision": 0.5, "sign_precision": 0.9, "action_corr": float("nan")}
                                     for m in ("complete", "partial-a", "pure-setpoint")}},
    }
    corr = np.corrcoef(rng.normal(size=(5, 50)))
    figs = {
        "loss": figures.loss_curves_png({"full": {"step": [1, 2, 3], "train_loss": [1.0, 0.5, 0.3], "val_loss": [None, 0.6, None]}}),
        "band-reward": figures.band_reward_boxplot_png(rewards),
        "traces": figures.tracking_traces_png({"oracle": {"s": [[0, 1, 2]], "sp": [[1, 1, 1]]}}, ["(0, 0)"]),
        "snapshots": figures.grid_snapshots_png({"s": [np.eye(4)] * 2, "a": [np.eye(4)] * 2}, [0, 5]),
        "corr-fixed-target-complete": figures.correlation_heatmap_png(corr, ["s_prev", "a_prev", "s", "a", "s_next"], "c"),
    }
    return write_report(tmp_path / "rep", metrics, figs), metrics, len(figs)


def test_report_numbers_equal_metrics_json(tmp_path):
    page, metrics, _ = _synthetic(tmp_path)
    text = page.read_text()
    stored = json.loads((page.parent / "metrics.json").read_text())
    cells = re.findall(r'data-key="([^"]+)">([^<]+)<', text)
    assert len(cells) == 3 * 3 * 4 + 3 * 3
    for key, shown in cells:
        value = lookup(stored, key)
        expected = "nan" if value != value else NUMBER_FORMAT.format(value)
        assert shown == expected, key


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (scripts/test.sh installs it)")
def test_every_figure_renders_in_headless_chromium(tmp_path):
    page, _, nfig = _synthetic(tmp_path)
    probe = page.parent / "probe.html"
    probe.write_text(page.read_text().replace(
        "</body>",
        "<script>window.addEventListener('load',()=>{const i=[...document.images];"
        "document.body.setAttribute('data-ok',i.filter(x=>x.complete&&x.naturalWidth>0).length);"
        "document.body.setAttribute('data-n',i.length);});</script></body>"))
    out = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000", "--dump-dom", probe.as_uri()],
        capture_output=True, text=True, timeout=120,
    )
    m = re.search(r'data-ok="(\d+)" data-n="(\d+)"', out.stdout)
    assert m, out.stderr[-2000:]
    assert int(m.group(2)) == nfig
    assert int(m.group(1)) == nfig
