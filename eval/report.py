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

from datagen.outputs import atomic_path

__all__ = ["render_html", "write_report", "lookup", "fmt_number", "headline_html", "split_sentence", "figure_caption",
           "NUMBER_FORMAT", "NOT_AVAILABLE", "DEFINITIONS"]

NUMBER_FORMAT = "{:.3f}"
"""How every metric is printed in the HTML (the test compares with this rounding)."""


def lookup(metrics: Mapping[str, Any], key: str) -> Any:
    """Value at a dotted ``key`` of ``metrics`` (keys themselves never contain dots)."""
    node: Any = metrics
    for part in key.split("."):
        node = node[int(part)] if isinstance(node, (list, tuple)) else node[part]
    return node


NOT_AVAILABLE = "n/a"
"""What a table shows for an undefined number (with the reason where one is known, e.g. "n/a: nothing known")."""

DEFINITIONS = (
    "Band reward: the share of cell-steps whose output is within 5% of the cell's setpoint range of the setpoint "
    "(1 inside the band, 0.1 outside; averaged over cells and steps, median over episodes; 1 is perfect). "
    "Ratio: a controller's median band reward divided by the one-step oracle's on the same episodes (1 = as good "
    "as the oracle, which inverts the true plant one step ahead). NRMSE: the root-mean-square tracking error "
    "divided by the setpoint range (0 is perfect; 0.05 is a typical error the size of the band).")
"""The one sentence per score the report opens with."""


def _is_missing(value) -> bool:
    return value is None or (isinstance(value, float) and math.isnan(value))


def fmt_number(value) -> str:
    """A metric as the page prints it (``NUMBER_FORMAT``; ``NOT_AVAILABLE`` for None/NaN)."""
    return NOT_AVAILABLE if _is_missing(value) else NUMBER_FORMAT.format(value)


def _num(metrics: Mapping[str, Any], key: str, na: str = NOT_AVAILABLE) -> str:
    value = lookup(metrics, key)
    text = na if _is_missing(value) else NUMBER_FORMAT.format(value)
    return f'<td class="num" data-key="{html.escape(key)}">{html.escape(text)}</td>'


def _span(metrics: Mapping[str, Any], key: str) -> str:
    """A number inside a sentence, with its metrics.json path."""
    return f'<span class="num" data-key="{html.escape(key)}">{html.escape(fmt_number(lookup(metrics, key)))}</span>'


def _table(metrics, rows: list[str], cols: list[str], key_of, row_label: str, caption: str, na_of=None) -> str:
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
            cells.append(_num(metrics, key, na_of(r, c) if na_of else NOT_AVAILABLE))
        body.append(f"<tr><th>{html.escape(r)}</th>{''.join(cells)}</tr>")
    return (f"<table><caption>{html.escape(caption)}</caption><tr><th>{html.escape(row_label)}</th>{head}</tr>"
            + "".join(body) + "</table>")


def _img(name: str, png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<figure><img class="fig" id="fig-{html.escape(name)}" alt="{html.escape(alt)}" src="data:image/png;base64,{data}"><figcaption>{html.escape(alt)}</figcaption></figure>'


def figure_caption(name: str, metrics: Mapping[str, Any]) -> str:
    """The caption of a figure in words (``name`` is its key in the figures dict)."""
    shown = metrics.get("figures_show") or []
    who = ", ".join(shown) if shown else "the controllers"
    if name == "band-reward":
        return ("Band reward of every episode, one panel per setpoint scenario and one box per controller "
                "(box: middle half of the episodes, line: median; higher is better, 1 is perfect).")
    if name == "traces":
        return (f"Output s (solid) and setpoint (dashed) of three cells over one episode of the varying scenario, "
                f"for {who} on the same plant and setpoints.")
    if name == "snapshots":
        return (f"The whole grid at the middle step of the same episode: setpoint, output, action and error "
                f"for {who} side by side (rows); colour bars give the units.")
    if name == "loss":
        return "Training loss (thin) and validation loss (dots) of each model over training steps, log scale."
    if name.startswith("corr-"):
        return name
    return name.replace("-", " ")


def headline_html(metrics: Mapping[str, Any]) -> str:
    """The opening paragraph: per scenario the best controller (not the oracle) and the best DDPM controller,
    each with its ratio to the oracle and 95% interval; every name and number carries its metrics.json path."""
    head = metrics.get("headline")
    if not head or not head.get("scenarios"):
        return '<div id="headline"><p>No closed-loop comparison was run.</p></div>'
    n = head.get("episodes")
    sentences = []
    for sc, entry in head["scenarios"].items():
        base = f"headline.scenarios.{sc}"

        def said(name: str, role: str) -> str:
            k = f"{base}.{name}"
            return (f'<b class="ctl" data-name-key="{html.escape(base + "." + role)}">{html.escape(name)}</b> at '
                    f'{_span(metrics, k + ".ratio_to_oracle")} of the oracle (95% interval '
                    f'{_span(metrics, k + ".ratio_ci95.0")}–{_span(metrics, k + ".ratio_ci95.1")}; median band reward '
                    f'{_span(metrics, k + ".median_band_reward")})')

        best, best_d = entry["best"], entry.get("best_ddpm")
        text = (f'<span class="scenario" data-scenario="{html.escape(sc)}">{html.escape(sc.capitalize())} setpoints'
                f'</span>: best is {said(best, "best")}')
        if best_d and best_d != best:
            text += f"; best DDPM controller {said(best_d, 'best_ddpm')}"
        elif best_d:
            text += " (a DDPM controller)"
        sentences.append(text + ".")
    where = html.escape(str(head.get("plant_set", "held-out plants")))
    intro = (f"Who wins on fresh {where} plants (ratio = median band reward over the one-step oracle's on the same "
             f"{n} episodes; 95% interval: paired bootstrap over these episodes, which does not cover the spread "
             f"between plants or training seeds that eval.protocol's intervals include). ")
    items = "".join(f"<li>{t}</li>" for t in sentences)
    split = split_sentence(metrics)
    tail = f'<p id="split">{html.escape(split)}</p>' if split else ""
    return f'<div id="headline"><p>{intro}</p><ul>{items}</ul>{tail}</div>'


def _config(metrics: Mapping[str, Any]) -> dict:
    raw = (metrics.get("provenance") or {}).get("config")
    try:
        val = json.loads(raw) if isinstance(raw, str) else raw
    except json.JSONDecodeError:
        return {}
    return val if isinstance(val, dict) else {}


def split_sentence(metrics: Mapping[str, Any]) -> str:
    """Which split of the results protocol (``eval.protocol``) the closed loop ran on, and whether its size is
    the protocol's published size; "" when the report records no seed."""
    from .protocol import MIN_EPISODES, MIN_PLANTS, MIN_TRAINING_SEEDS, SPLITS

    seed = (metrics.get("provenance") or {}).get("seed")
    if seed is None:
        return ""
    split = next((s.name for s in SPLITS.values() if s.plant_seed == seed and s.episode_seed == seed), None)
    where = (f"the {split} split of the results protocol (held-out plant seed {seed}, episode seed {seed})" if split
             else f"seed {seed}, which is none of the protocol's splits ("
                  + ", ".join(f"{s.name} {s.plant_seed}" for s in SPLITS.values()) + ")")
    cfg = _config(metrics)
    plants, episodes = cfg.get("plants"), cfg.get("episodes")
    size = (f"{plants} plant(s) × {episodes} episodes per scenario, each model one training seed"
            if plants is not None and episodes is not None else "each model one training seed")
    # a report evaluates each model as one training seed, so it is never the published size (>= 3 seeds)
    verdict = (f"below the protocol's published size (≥ {MIN_PLANTS} plants × {MIN_EPISODES} episodes, "
               f"≥ {MIN_TRAINING_SEEDS} training seeds per recipe, as `python -m eval study` runs), so these "
               f"numbers illustrate; they are not published results")
    return f"Closed loop on {where}; {size}: {verdict}."


def _provenance_table(prov: Mapping[str, Any]) -> str:
    """Seed, commit, every config field and package version as rows of a two-column table."""
    rows: list[tuple[str, str]] = []
    for key, label in (("seed", "seed"), ("git_commit", "git commit")):
        if key in prov:
            rows.append((label, str(prov[key])))
    for key, label in (("config", "setting"), ("versions", "package")):
        raw = prov.get(key)
        try:
            val = json.loads(raw) if isinstance(raw, str) else raw
        except json.JSONDecodeError:
            val = raw
        if isinstance(val, dict):
            for k, v in val.items():
                text = ", ".join(map(str, v)) if isinstance(v, (list, tuple)) else ("–" if v is None else str(v))
                rows.append((f"{label}: {k}", text))
        elif val is not None:
            rows.append((label, str(val)))
    for key, val in prov.items():
        if key not in ("seed", "git_commit", "config", "versions"):
            rows.append((str(key), val if isinstance(val, str) else json.dumps(val)))
    body = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(v)}</td></tr>" for k, v in rows)
    return f'<table id="provenance"><caption>How this report was made</caption>{body}</table>'


def _closed_loop_sections(metrics) -> list[str]:
    out = []
    cl = metrics.get("closed_loop", {})
    for model_set, by_scenario in cl.items():
        scenarios = list(by_scenario)
        controllers = list(next(iter(by_scenario.values()))) if scenarios else []
        base = f"closed_loop.{model_set}"
        out.append(f"<h3>Setpoint tracking on {html.escape(model_set)} (median band reward over episodes)</h3>")
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.median_band_reward",
                          "scenario", "Median band reward over episodes (1 is perfect)"))
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.ratio_to_oracle",
                          "scenario", "Band reward as a ratio to the one-step oracle on the same episodes"))
        out.append(_table(metrics, scenarios, controllers, lambda r, c: f"{base}.{r}.{c}.median_nrmse",
                          "scenario", "Median normalised tracking RMSE (error over setpoint range; 0 is perfect)"))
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
                          f"Model {model}: share of generated actions within 0.1 of the true one (action "
                          f"precision), with the right sign (sign precision), and their correlation corr(â, a)",
                          na_of=lambda r, c: "n/a: nothing known" if r == "complete" else NOT_AVAILABLE))
        from .figures import correlation_caption

        prefix = f"corr-{model}-"
        figs = [_img(k, v, correlation_caption(model, k[len(prefix):])) for k, v in figures.items() if k.startswith(prefix)]
        out.append('<div class="row">' + "".join(figs) + "</div>")
    return out


def render_html(metrics: Mapping[str, Any], figures: Mapping[str, bytes]) -> str:
    """The report page: who wins (headline), what the scores mean, tables rendered from ``metrics``, every
    figure of ``figures`` with a caption in words, and the provenance as a table."""
    prov = metrics.get("provenance", {})
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>Setpoint diffusion report</title>",
        "<style>body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em}"
        "table{border-collapse:collapse;margin:.6em 0}td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}"
        "td.num{text-align:right;font-family:monospace}caption{text-align:left;font-weight:bold}"
        ".row{display:flex;flex-wrap:wrap;gap:6px}figure{margin:4px}figcaption{font-size:11px;color:#555}</style>",
        "</head><body><h1>Setpoint diffusion report</h1>",
        headline_html(metrics),
        f'<p id="definitions">{html.escape(DEFINITIONS)}</p>',
        f"<p>{html.escape(metrics.get('summary', ''))}</p>",
    ]
    for name in ("traces", "snapshots"):
        if name in figures:
            parts.append(_img(name, figures[name], figure_caption(name, metrics)))
    parts.append("<h2>Closed-loop control (held-out plants)</h2>")
    parts += _closed_loop_sections(metrics)
    if "band-reward" in figures:
        parts.append(_img("band-reward", figures["band-reward"], figure_caption("band-reward", metrics)))
    parts += _generalisation_section(metrics)
    parts += _offline_section(metrics, figures)
    if "loss" in figures:
        parts += ["<h2>Training</h2>", _img("loss", figures["loss"], figure_caption("loss", metrics))]
    shown = {"band-reward", "traces", "snapshots", "loss"}
    rest = [k for k in figures if k not in shown and not k.startswith("corr-")]
    parts += [_img(k, figures[k], figure_caption(k, metrics)) for k in rest]
    parts += ["<h2>Provenance</h2>", _provenance_table(prov), "</body></html>"]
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
