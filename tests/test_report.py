"""The HTML report: every figure renders in headless Chromium, every number equals metrics.json."""

import json
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from eval import figures
from eval.report import NOT_AVAILABLE, fmt_number, lookup, write_report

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
        "offline": {"fixed-target": {m: {"action_precision": float("nan") if m == "complete" else 0.5,
                                         "sign_precision": 0.9, "action_corr": float("nan")}
                                     for m in ("complete", "partial-a", "pure-setpoint")}},
        "headline": {"plant_set": "independent/gain", "episodes": 12, "scenarios": {
            "zero": {"best": "pid", "best_ddpm": "ddpm", "pid": {"median_band_reward": 0.9, "ratio_to_oracle": 0.99,
                                                              "ratio_ci95": [0.95, 1.01]},
                     "ddpm": {"median_band_reward": 0.8, "ratio_to_oracle": 0.88, "ratio_ci95": [0.8, 0.93]}},
            "varying": {"best": "ddpm", "best_ddpm": "ddpm",
                        "ddpm": {"median_band_reward": 0.7, "ratio_to_oracle": 1.02, "ratio_ci95": [0.97, 1.1]}}}},
        "figures_show": ["ddpm", "pid", "oracle"],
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
    cells = re.findall(r'<td class="num" data-key="([^"]+)">([^<]+)<', text)
    assert len(cells) == 3 * 3 * 4 + 3 * 3
    for key, shown in cells:
        value = lookup(stored, key)
        if key.startswith("offline.") and ".complete." in key and value != value:
            assert shown == "n/a: nothing known", key  # complete generation: nothing known, no precision
        else:
            assert shown == fmt_number(value), key
    assert not re.search(r"\bnan\b", re.sub(r'src="data:[^"]+"', "", text), re.I)  # no nan a reader sees
    assert NOT_AVAILABLE in text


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


def _headline_claims(page_text: str) -> list[tuple[str, str]]:
    """(metrics key, text shown) of every controller name and number in the opening paragraph."""
    para = re.search(r'<div id="headline">(.*?)</div>', page_text, re.S)
    assert para, "no opening paragraph"
    names = re.findall(r'data-name-key="([^"]+)">([^<]+)<', para.group(1))
    nums = re.findall(r'data-key="([^"]+)">([^<]+)<', para.group(1))
    return names + nums


def _check_headline(page_text: str, metrics: dict) -> None:
    claims = _headline_claims(page_text)
    assert claims
    for key, shown in claims:
        value = lookup(metrics, key)
        assert shown == (value if isinstance(value, str) else fmt_number(value)), key
    for scenario, entry in metrics["headline"]["scenarios"].items():
        assert f"headline.scenarios.{scenario}.best" in dict(claims)  # every scenario names its winner
        best = entry["best"]
        assert f"headline.scenarios.{scenario}.{best}.ratio_ci95.1" in dict(claims)  # with its interval


def test_opening_paragraph_names_the_winner_with_ratio_and_interval(tmp_path):
    page, _, _ = _synthetic(tmp_path)
    text = page.read_text()
    stored = json.loads((page.parent / "metrics.json").read_text())
    _check_headline(text, stored)
    head = text.index('id="headline"')
    assert head < text.index("<h2>") and head < text.index('id="definitions"') < text.index("<h2>")
    assert "Band reward:" in text and "Ratio:" in text and "NRMSE:" in text
    assert text.index('id="provenance"') > text.index("<h2>Provenance</h2>")
    assert "<th>seed</th><td>0</td>" in text


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (scripts/test.sh installs it)")
def test_opening_paragraph_in_the_browser_matches_metrics_json(tmp_path):
    """What a reader sees first, rendered by headless Chromium: every name and number equals metrics.json."""
    page, _, _ = _synthetic(tmp_path)
    out = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", f"--user-data-dir={tmp_path / 'profile'}",
         "--virtual-time-budget=3000", "--dump-dom", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )
    assert '<div id="headline">' in out.stdout, out.stderr[-2000:]
    _check_headline(out.stdout, json.loads((page.parent / "metrics.json").read_text()))


class _Opening(HTMLParser):
    """What a reader sees in ``<div id="headline">``: its text, and (key, shown text) of every element that names
    a controller (``data-name-key``) or shows a number (``data-key``)."""

    def __init__(self):
        super().__init__()
        self.depth, self.key, self.claims, self.text = 0, None, [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if self.depth or (tag == "div" and a.get("id") == "headline"):
            self.depth += tag == "div"
            key = a.get("data-key") or a.get("data-name-key")
            if key:
                self.key, self.buf = key, ""

    def handle_endtag(self, tag):
        if self.depth and tag == "div":
            self.depth -= 1
        if self.key and tag in ("b", "span"):
            self.claims.append((self.key, self.buf))
            self.key = None

    def handle_data(self, data):
        if self.depth:
            self.text.append(data)
            if self.key:
                self.buf += data


SAMPLE = Path(__file__).resolve().parents[1] / "data" / "sample_report"


def test_committed_sample_report_opening_paragraph_matches_its_metrics_json():
    """data/sample_report as a browser parses it (html.parser): the opening paragraph names, per scenario, the
    best controller and the best DDPM controller with their ratio and interval, each equal to metrics.json; it
    says which split it ran on; the traces show the best DDPM, PID and the oracle; no `nan` is shown."""
    page = (SAMPLE / "report.html").read_text()
    metrics = json.loads((SAMPLE / "metrics.json").read_text())
    parser = _Opening()
    parser.feed(page)
    claims = dict(parser.claims)
    assert claims, "no opening paragraph"
    for key, shown in parser.claims:
        value = lookup(metrics, key)
        assert shown == (value if isinstance(value, str) else fmt_number(value)), key
    scen = metrics["headline"]["scenarios"]
    assert set(scen) >= {"zero", "constant", "varying"}
    for sc, entry in scen.items():
        for role in ("best", "best_ddpm"):
            name = entry[role]
            assert claims[f"headline.scenarios.{sc}.{role}"] == name
            for k in ("ratio_to_oracle", "ratio_ci95.0", "ratio_ci95.1"):
                assert f"headline.scenarios.{sc}.{name}.{k}" in claims, (sc, name, k)
        assert entry["best"] != "oracle"
        assert metrics["models"].get(entry["best_ddpm"]), entry["best_ddpm"]  # a DDPM model of this report
    text = " ".join(parser.text)
    assert "test split" in text and "below the protocol's published size" in text
    assert page.index('id="headline"') < page.index("<h2>")
    assert metrics["figures_show"] == [metrics["headline"]["best_ddpm"], "pid", "oracle"]
    visible = re.sub(r'src="data:[^"]+"', "", page)
    assert not re.search(r"\bnan\b", visible, re.I)
    assert 'id="provenance"' in visible and "corr-" not in re.sub(r'id="fig-[^"]+"', "", visible)


def test_split_sentence_names_the_protocol_split():
    from eval.report import split_sentence

    assert "test split" in split_sentence({"provenance": {"seed": 2, "config": '{"plants": 8, "episodes": 16}'}})
    assert "validation split" in split_sentence({"provenance": {"seed": 1}})
    assert "validation2 split" in split_sentence({"provenance": {"seed": 3}})
    assert "validation3 split" in split_sentence({"provenance": {"seed": 4}})
    assert "validation4 split" in split_sentence({"provenance": {"seed": 5}})
    assert "none of the protocol's splits (validation 1, validation2 3, validation3 4, validation4 5, test 2)" in split_sentence(
        {"provenance": {"seed": 0}})
    assert split_sentence({}) == ""
