"""The self-contained HTML report and its ``metrics.json`` (issue 5).

``write_report(out_dir, metrics, figures)`` writes ``report.html`` (figures embedded as base64 PNG) and
``metrics.json``. Every number the HTML shows is rendered from ``metrics`` by ``render_html`` and carries a
``data-key`` attribute holding its dotted path in ``metrics.json``, so a test can check that the page and the
file agree. Computation lives elsewhere (``eval.evaluate``); this module only presents.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
from pathlib import Path
from typing import Any, Mapping

from datagen.schema import atomic_path

__all__ = ["render_html", "write_report", "lookup", "NUMBER_FORMAT"]

NUMBER_FORMAT = "{:.3f}"
"""How every metric is printed in the HTML (the test compares with this rounding)."""


def lookup(metrics: Mapping[str, Any], key: str) -> Any:
    """Value at a dotted ``key`` of ``metrics`` (keys themselves never contain dots)."""
    node: Any = metrics
    for part in key.split("."):
        node = node[part]
    return node


def _num(metrics: Mapping[str, Any], key: str) -> str:
    value = lookup(metrics, key)
    text = "nan" if value is None or (isinstance(value, float) and math.isnan(value)) else NUMBER_FORMAT.format(value)
    return f'<td class="num" data-key="{html.escape(key)}">{text}</td>'


def _table(metrics, rows: list[str], cols: list[str], key_of, row_label: str, caption: str) -> str:
    head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
    body = []
    for r in rows:
        cells = []
        for c in cols:
            key = key_of(r, c)
            try:
                lookup(metrics, key)
            except (KeyError, TypeError):
                cells.append("<td>–</td>")
                continue
            cells.append(_num(metrics, key))
        body.append(f"<tr><th>{html.escape(r)}</th>{''.join(cells)}</tr>")
    return (f"<table><caption>{html.escape(caption)}</caption><tr><th>{html.escape(row_label)}</th>{head}</tr>"
            + "".join(body) + "</table>")


def _img(name: str, png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<figure><img class="fig" id="fig-{html.escape(name)}" alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def _closed_loop_sections(metrics) -> list[str]:
    out = []
    cl = metrics.get("closed_loop", {})
    for model_set, by_scenario in cl.items():
        scenarios = list(by_scenario)
        controllers = list(next(iter(by_scenario.values()))) if scenarios else []
        base = f"closed_loop.{model_set}"
        out.append(f"<h3>Setpoint tracking on {html.escape(model_set)} (median band reward over episodes)</h3>")
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.median_band_reward",
                          "scenario", "median band reward (DESIGN §6)"))
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.ratio_to_oracle",
                          "scenario", "ratio to the one-step oracle"))
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.median_nrmse",
                          "scenario", "median normalised tracking RMSE"))
    return out


def _generalisation_section(metrics) -> list[str]:
    gen = metrics.get("generalisation")
    if not gen:
        return []
    out = ["<h2>Generalisation (claim i)</h2>"]
    for model, by_target in gen.items():
        targets = list(by_target)
        scenarios = list(next(iter(by_target.values()))) if targets else []
        out.append(_table(metrics, targets, scenarios,
                          lambda r, c, m=model: f"generalisation.{m}.{r}.{c}.ratio_to_oracle",
                          "evaluated on", f"model {model}: band reward as a ratio to the oracle"))
    return out


def _offline_section(metrics, figures) -> list[str]:
    off = metrics.get("offline")
    if not off:
        return []
    out = ["<h2>Offline generation (held-out windows)</h2>"]
    for model, by_method in off.items():
        methods = list(by_method)
        out.append(_table(metrics, methods, ["action_precision", "sign_precision", "action_corr"],
                          lambda r, c, m=model: f"offline.{m}.{r}.{c}", "method",
                          f"model {model}: action precision@5%, sign precision, corr(â, a)"))
        figs = [_img(k, v, k) for k, v in figures.items() if k.startswith(f"corr-{model}-")]
        out.append('<div class="row">' + "".join(figs) + "</div>")
    return out


def render_html(metrics: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    """The report page: provenance, tables rendered from ``metrics``, every figure of ``figures``."""
    prov = metrics.get("provenance", {})
    prov_rows = "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(json.dumps(v) if not isinstance(v, str) else v)}</td></tr>"
                        for k, v in prov.items())
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>Setpoint diffusion report</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
        "table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}"
        "td.num{text-align:right;font-family:monospace}caption{text-align:left;font-weight:bold}"
        ".row{display:flex;flex-wrap:wrap;gap:6px}figure{margin:4px}figcaption{font-size:11px;color:#555}</style>",
        "</head><body><h1>Setpoint diffusion report</h1>",
        f"<p>{html.escape(metrics.get('summary', ''))}</p>",
        f"<table><caption>provenance</caption>{prov_rows}</table>",
        "<h2>Closed-loop control (held-out plants)</h2>",
    ]
    parts += _closed_loop_sections(metrics)
    for name in ("band-reward", "traces", "snapshots"):
        if name in figures:
            parts.append(_img(name, figures[name], name))
    parts += _generalisation_section(metrics)
    parts += _offline_section(metrics, figures)
    if "loss" in figures:
        parts += ["<h2>Training</h2>", _img("loss", figures["loss"], "training and validation loss per mode")]
    shown = {"band-reward", "traces", "snapshots", "loss"}
    rest = [k for k in figures if k not in shown and not k.startswith("corr-")]
    parts += [_img(k, figures[k], k) for k in rest]
    parts.append("</body></html>")
    return "\n".join(parts)


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = atomic_path(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_report(out_dir: str | os.PathLike, metrics: Mapping[str, Any], figures: Mapping[str, bytes]) -> Path:
    """Write ``report.html`` and ``metrics.json`` into ``out_dir`` (created), each atomically.

    Returns the path of ``report.html``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _atomic_write(out / "metrics.json", json.dumps(metrics, indent=1, sort_keys=False, allow_nan=True).encode())
    page = out / "report.html"
    _atomic_write(page, render_html(metrics, figures).encode("utf-8"))
    return page
