"""The draft's two claims as tables, built from closed-loop comparisons (issue 5).

(i) **Generalisation**: one controller (a model trained on one topology) evaluated closed loop on held-out
plants of each of the four topologies, its training topology included (plants of its training family it never
saw). Rows: where it was evaluated; columns: scenarios; cells: median band reward and ratio to the oracle on
the same plants.

(ii) **Setpoint tracking** (the analogue of the draft's Table 3): rows the three scenarios, columns the
controllers; cells: median band reward over episodes and its ratio to the oracle.

    from eval.tables import baseline_comparison, tracking_table
    cmp, tunings = baseline_comparison("gain", "independent", N=8)
    print(tracking_table(cmp).markdown())

Reference numbers (the baselines every DDPM controller is compared with) come from::

    python -m eval reference --N 16 --out data/eval_reference_N16.json   # then: python -m eval render
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .baselines import BangBangController, OracleController, RandomController, ZeroController
from .closedloop import ClosedLoopConfig, heldout_plants
from .compare import Comparison, compare

__all__ = [
    "TOPOLOGIES",
    "Table",
    "tracking_table",
    "generalisation_table",
    "run_generalisation",
    "baseline_controllers",
    "baseline_comparison",
    "reference",
    "render_reference",
]

TOPOLOGIES: tuple[str, ...] = ("mimo", "independent", "diffusion", "random")
"""The four grid topologies of DESIGN §2, in table order."""

_KEYS = ("median_band_reward", "ratio_to_oracle", "median_nrmse")


def _fmt(v: float) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.3f}"  # no nan in a user-facing table


@dataclass(frozen=True)
class Table:
    """A results table; ``cells[row][column]`` holds ``median_band_reward``, ``ratio_to_oracle``,
    ``median_nrmse`` (floats)."""

    title: str
    row_label: str
    rows: tuple[str, ...]
    columns: tuple[str, ...]
    cells: Mapping[str, Mapping[str, Mapping[str, float]]]
    note: str = ""
    meta: Mapping = field(default_factory=dict)
    """What the numbers describe: family, topology, N, T, episodes, plants, seeds."""

    def markdown(self, value: str = "both") -> str:
        """Markdown table; ``value`` is ``"both"`` ("0.912 (0.98)": median band reward, ratio to oracle),
        ``"median_band_reward"``, ``"ratio_to_oracle"`` or ``"median_nrmse"``."""
        if value not in ("both",) + _KEYS:
            raise ValueError(f"value must be 'both' or one of {', '.join(_KEYS)}; got {value!r}")
        head = f"| {self.row_label} | " + " | ".join(self.columns) + " |"
        sep = "|---|" + "---|" * len(self.columns)
        lines = [f"**{self.title}**", "", head, sep]
        for r in self.rows:
            vals = []
            for c in self.columns:
                cell = self.cells.get(r, {}).get(c)
                if cell is None:
                    vals.append("–")
                elif value == "both":
                    vals.append(f"{_fmt(cell['median_band_reward'])} ({_fmt(cell['ratio_to_oracle'])})")
                else:
                    vals.append(_fmt(cell[value]))
            lines.append(f"| {r} | " + " | ".join(vals) + " |")
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        """``{row: {column: {median_band_reward, ratio_to_oracle, median_nrmse}}}`` plus title and meta."""
        return {
            "title": self.title,
            "row_label": self.row_label,
            "rows": list(self.rows),
            "columns": list(self.columns),
            "cells": {r: {c: dict(v) for c, v in by.items()} for r, by in self.cells.items()},
            "note": self.note,
            "meta": dict(self.meta),
        }


def _cell(cmp: Comparison, scenario: str, controller: str) -> dict:
    r = cmp.results[scenario][controller]
    return {"median_band_reward": r.median_band_reward, "ratio_to_oracle": cmp.ratio(scenario, controller),
            "median_nrmse": r.median_nrmse}


def _meta(cmp: Comparison, **extra) -> dict:
    c = cmp.config
    return {"T": c.T, "episodes_per_plant": c.episodes, "episode_seed": c.seed, "state_block": c.state_block, **extra}


def tracking_table(cmp: Comparison, controllers: Sequence[str] | None = None, *, title: str | None = None,
                   meta: Mapping | None = None) -> Table:
    """Claim (ii), the analogue of the draft's Table 3: rows scenarios, columns controllers."""
    cols = tuple(controllers or cmp.controllers)
    cells = {s: {c: _cell(cmp, s, c) for c in cols} for s in cmp.scenarios}
    return Table(
        title=title or "Setpoint tracking: median band reward (ratio to the oracle)",
        row_label="scenario",
        rows=tuple(cmp.scenarios),
        columns=cols,
        cells=cells,
        note=("Band reward: 1 inside |s - sp| <= 5% of the setpoint range, else 0.1; mean over cells "
              "and steps t = 1 … T-1 of an episode, median over episodes; in brackets the ratio to the one-step "
              "oracle's median on the same episodes."),
        meta=_meta(cmp, **(meta or {})),
    )


def generalisation_table(comparisons: Mapping[str, Comparison], controller: str, *, title: str | None = None,
                         meta: Mapping | None = None) -> Table:
    """Claim (i): one controller on each evaluation set (rows), scenarios as columns.

    ``comparisons`` maps an evaluation-set label (e.g. a topology, "independent (trained)") to a
    ``Comparison`` that contains ``controller`` and the oracle, run on that set's held-out plants.
    """
    rows = tuple(comparisons)
    if not rows:
        raise ValueError("no evaluation sets to tabulate")
    scen = tuple(next(iter(comparisons.values())).scenarios)
    cells = {r: {s: _cell(cmp, s, controller) for s in cmp.scenarios} for r, cmp in comparisons.items()}
    first = next(iter(comparisons.values()))
    return Table(
        title=title or f"Generalisation of {controller}: median band reward (ratio to the oracle) on held-out plants",
        row_label="evaluated on",
        rows=rows,
        columns=scen,
        cells=cells,
        note="Each row: plants none of which the controller was trained or tuned on; the oracle runs on the same episodes.",
        meta=_meta(first, controller=controller, **(meta or {})),
    )


def run_generalisation(
    controllers: Mapping[str, object],
    family: str,
    N: int,
    trained_on: str | None = None,
    *,
    topologies: Sequence[str] = TOPOLOGIES,
    n_plants: int = 2,
    seed: int = 0,
    config: ClosedLoopConfig | None = None,
    plant_kwargs: Mapping | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Comparison]:
    """Compare ``controllers`` on held-out plants of ``family`` in every topology.

    Returns ``{label: Comparison}`` in ``topologies`` order; the training topology's label is suffixed
    " (trained)". Feed it to ``generalisation_table``.
    """
    out = {}
    for topo in topologies:
        plants = heldout_plants(topo, N, family, n=n_plants, seed=seed, **(plant_kwargs or {}))
        label = f"{topo} (trained)" if topo == trained_on else topo
        out[label] = compare(controllers, plants, config, progress=progress)
    return out


def baseline_controllers(family: str, topology: str = "independent", N: int = 8, *, seed: int = 0,
                         tune_N: int | None = None, plant_kwargs: Mapping | None = None,
                         learned: Mapping[str, str] | None = None) -> tuple[dict, dict]:
    """Every baseline of issue 5, PID and LQR tuned for ``family``/``topology`` on training plants.

    ``plant_kwargs`` (dt, block, coupling, ... of ``make_plant``) shape the training plants; pass the same
    ones as for the held-out plants. ``learned`` adds the learned non-diffusion baselines of issue 12:
    name -> run folder of ``diffusion.regression`` (e.g. ``{"regression-unet": "runs/reg"}``), loaded with
    ``grid=None`` so a model trained on a smaller grid acts on this one. Returns ``(controllers, tunings)``:
    name -> controller in table order (zero, random, bang-bang, pid, lqr, the learned ones, oracle) and
    name -> ``Tuning.to_dict()`` for the tuned ones.
    """
    from .tuning import tune

    tn = tune_N or N
    pid = tune("pid", family, topology, tn, seed=seed, plant_kwargs=plant_kwargs)
    lqr = tune("lqr", family, topology, tn, seed=seed, plant_kwargs=plant_kwargs)
    controllers = {
        "zero": ZeroController(),
        "random": RandomController(seed),
        "bang-bang": BangBangController(),
        "pid": pid.controller(),
        "lqr": lqr.controller(),
    }
    if learned:
        from diffusion.regression import RegressionController

        for name, path in learned.items():
            controllers[name] = RegressionController.from_pretrained(path, grid=None)
    controllers["oracle"] = OracleController()
    return controllers, {"pid": pid.to_dict(), "lqr": lqr.to_dict()}


def baseline_comparison(family: str, topology: str = "independent", N: int = 8, *, n_plants: int = 4,
                        seed: int = 0, config: ClosedLoopConfig | None = None, plant_kwargs: Mapping | None = None,
                        progress: Callable[[str], None] | None = None) -> tuple[Comparison, dict]:
    """Tune PID and LQR on training plants, then compare every baseline on ``n_plants`` held-out plants.

    Returns ``(Comparison, tunings)``.
    """
    controllers, tunings = baseline_controllers(family, topology, N, seed=seed, plant_kwargs=plant_kwargs)
    plants = heldout_plants(topology, N, family, n=n_plants, seed=seed, **(plant_kwargs or {}))
    return compare(controllers, plants, config, progress=progress), tunings


def reference(families: Sequence[str] = ("gain", "first-order"), topology: str = "independent", N: int = 16,
              *, n_plants: int = 4, episodes: int = 16, T: int = 50, seed: int = 0,
              progress: Callable[[str], None] | None = None) -> dict:
    """The baselines' tracking tables per family: the reference a DDPM controller is compared with.

    Returns a JSON-ready dict ``{"tables": {family: Table.to_dict()}, "tunings": {family: {pid, lqr}},
    "markdown": str, "provenance": {...}}``. Same arguments, same numbers.
    """
    from datagen.provenance import provenance

    cfg = ClosedLoopConfig(episodes=episodes, T=T, seed=seed)
    tables, tunings, parts = {}, {}, []
    for fam in families:
        cmp, tun = baseline_comparison(fam, topology, N, n_plants=n_plants, seed=seed, config=cfg, progress=progress)
        meta = {"family": fam, "topology": topology, "N": N, "heldout_plants": n_plants,
                "plants": f"eval.closedloop.heldout_plants({topology!r}, {N}, {fam!r}, n={n_plants}, seed={seed})"}
        t = tracking_table(cmp, title=f"{topology} `{fam}` plants, N = {N}, T = {T}: median band reward "
                                      f"(ratio to oracle), {n_plants} held-out plants × {episodes} episodes",
                           meta=meta)
        tables[fam], tunings[fam] = t.to_dict(), tun
        parts.append(t.markdown())
        parts.append(f"PID tuned on training plants: {tun['pid']['params']} (training score "
                     f"{tun['pid']['score']:.3f}); LQR: {tun['lqr']['params']} (training score {tun['lqr']['score']:.3f})")
    args = {"families": list(families), "topology": topology, "N": N, "n_plants": n_plants, "episodes": episodes,
            "T": T, "seed": seed}
    prov = provenance(seed, args)
    return {"tables": tables, "tunings": tunings, "markdown": "\n\n".join(parts), "provenance": prov}


_REF_COLUMNS = (("zero", "zero"), ("random", "random"), ("bang-bang", "bang-bang"), ("pid", "PID"), ("lqr", "LQR"),
                ("oracle", "oracle"))


def render_reference(data: dict) -> str:
    """README block of a ``reference(...)`` JSON: one markdown table over families x scenarios, and readings.

    Cells: median band reward (ratio to the oracle); the oracle column shows its median alone.
    """
    import json

    cfg = json.loads(data["provenance"]["config"])
    lines = [f"Baselines alone ({cfg['topology']} plants, N = {cfg['N']}, T = {cfg['T']}, {cfg['n_plants']} held-out "
             f"plants × {cfg['episodes']} episodes, seed {cfg['seed']}; median band reward, ratio to the oracle in "
             f"brackets; `python -m eval reference --N {cfg['N']} --out data/eval_reference_N{cfg['N']}.json`, "
             f"commit `{str(data['provenance'].get('git_commit', 'unknown'))[:10]}`):", "",
             "| family | scenario | " + " | ".join(h for _, h in _REF_COLUMNS) + " |",
             "|---|---|" + "---|" * len(_REF_COLUMNS)]
    ties = []
    for fam, t in data["tables"].items():
        for sc in t["rows"]:
            vals = []
            for key, _ in _REF_COLUMNS:
                c = t["cells"][sc].get(key)
                if c is None:
                    vals.append("–")
                elif key == "oracle":
                    vals.append(_fmt(c["median_band_reward"]))
                else:
                    vals.append(f"{_fmt(c['median_band_reward'])} ({c['ratio_to_oracle']:.2f})")
            lines.append(f"| `{fam}` | {sc} | " + " | ".join(vals) + " |")
            best = max((k for k, _ in _REF_COLUMNS if k != "oracle" and k in t["cells"][sc]),
                       key=lambda k: t["cells"][sc][k]["ratio_to_oracle"])
            ties.append((fam, sc, best, t["cells"][sc][best]["ratio_to_oracle"]))
    lines.append("")
    for fam in data["tables"]:
        rows = [x for x in ties if x[0] == fam]
        at_oracle = sum(1 for x in rows if x[3] >= 0.995)
        lines.append(f"`{fam}`: the best baseline is within 0.5% of the oracle in {at_oracle} of {len(rows)} "
                     f"scenarios (" + ", ".join(f"{sc}: {b} {r:.2f}" for _, sc, b, r in rows) + ").")
    return "\n".join(lines)
