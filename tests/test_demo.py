"""The README's main command end to end, at toy size: generate -> train (3 modes) -> evaluate -> report."""

import json
import re

from eval.demo import DemoConfig, run_demo
from eval.report import fmt_number, lookup


def test_demo_writes_a_report_whose_numbers_are_metrics_json(tmp_path, capsys):
    cfg = DemoConfig(out=str(tmp_path / "demo"), train_runs=24, train_plants=2, steps=12, train_steps=12,
                     batch_size=16, episodes=2, plants=1, T=8, offline_windows=16)
    page = run_demo(cfg, progress=lambda s: None)
    err = capsys.readouterr().err  # a progress bar per stage, with an ETA
    assert "offline methods: 100%" in err and "closed loop: 100%" in err and "ETA" in err
    metrics = json.loads((page.parent / "metrics.json").read_text())
    table = metrics["closed_loop"]["independent/gain"]
    expected = {"ddpm-full", "ddpm-fixed-target", "ddpm-noisy-target", "zero", "random", "bang-bang", "pid",
                "lqr", "oracle"}
    for scenario in ("zero", "constant", "varying"):
        assert set(table[scenario]) == expected
        assert table[scenario]["oracle"]["ratio_to_oracle"] == 1.0
        for row in table[scenario].values():
            assert 0.1 <= row["median_band_reward"] <= 1.0
            assert len(row["band_rewards"]) == 2
    assert set(metrics["offline"]) == {"ddpm-full", "ddpm-fixed-target", "ddpm-noisy-target"}
    assert len(metrics["offline"]["ddpm-fixed-target"]["partial"]["corr"]) == 5
    assert metrics["models"]["ddpm-full"]["loss_curve"]["step"][-1] == 12
    html = page.read_text()
    cells = re.findall(r'data-key="([^"]+)">([^<]+)<', html)
    assert len(cells) >= 3 * 9 * 3
    for key, shown in cells:
        v = lookup(metrics, key)
        assert shown == fmt_number(v) or (v != v and shown == "n/a: nothing known"), key
    head = metrics["headline"]["scenarios"]
    assert set(head) == {"zero", "constant", "varying"}
    for entry in head.values():  # the opening paragraph's winner is the best non-oracle median
        best = max((c for c in table["varying"] if c != "oracle"), key=lambda c: table["varying"][c]["median_band_reward"])
        assert entry["best"] != "oracle"
    assert head["varying"]["best"] == best
    lo, hi = head["varying"][best]["ratio_ci95"]
    assert lo <= head["varying"][best]["ratio_to_oracle"] <= hi
    assert metrics["figures_show"][-2:] == ["pid", "oracle"] and metrics["figures_show"][0].startswith("ddpm-")
    assert html.count('<img class="fig"') == 3 * 3 + 4  # heatmaps per model and method, loss, box, traces, snapshots
