"""The results JSON of the plant-switch study (``eval.plant_switch``): per-cell summaries over training seeds,
bootstrap intervals, the issue's targets, the assembled document, and its README block
(``render_plant_switch``, registered in ``eval.render``).

    from eval.plant_switch_results import render_plant_switch
    print(render_plant_switch(json.load(open("data/results/plant_switch.json"))))
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .plant_switch import PlantSwitchConfig

__all__ = ["render_plant_switch"]


def _finite(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _mean_or_never(vals):
    """Mean over seeds; ``inf`` (never recovered) when any seed's median is."""
    vals = [np.inf if v is None else v for v in vals]
    return float(np.mean(vals))


def _assemble(cfg, proto, models, tunings, cells, t_start, cpu_start, commit, complete: bool) -> dict:
    from datagen.provenance import package_versions

    from .protocol import TEST

    met = {
        "test_split": (cfg.plant_seed, cfg.episode_seed) == (TEST.plant_seed, TEST.episode_seed),
        "plants_ge_8": cfg.plants >= 8,
        "episodes_ge_16": cfg.episodes >= 16,
        "training_seeds_ge_3": len(cfg.train_seeds) >= 3,
        "T_50": cfg.T == 50,
        "bootstrap_interval": True,
    }
    return {
        "section": "plant_switch",
        "protocol": {
            "split": "%s (held-out plant seed %d, episode seed %d)" % (
                "TEST" if met["test_split"] else "VALIDATION", cfg.plant_seed, cfg.episode_seed),
            "plants": cfg.plants, "episodes": cfg.episodes, "T": cfg.T, "training_seeds": list(cfg.train_seeds),
            "scenario": cfg.scenario, "switch_at": cfg.switch_at, "switch_share": cfg.switch_share,
            "switch_scale": cfg.switch_scale,
            "scored_cells": "the cells whose gain the switch changed (every cell for redraw)",
            "recovery": "steps after K until the cell is in its band for 3 consecutive steps (1 = never left it); "
                        "median over changed cells and episodes; never-recovered cells rank above all others, "
                        "null = the median cell never recovered within the episode",
            "band_after": "band reward over the 20 steps after K on the changed cells, median over episodes",
            "ratios": "to the oracle on the same episodes (recovery: > 1 is slower; null when never)",
            "aggregation": "DDPM: mean over training seeds of each per-seed median (a never among seeds gives never)",
            "informed": "only the oracle is told the new plant (from step K); PID/LQR tuned once on training "
                        "plants, bound to the original plant; the DDPM sees only its channels",
            "intervals": "95% percentile bootstrap over plants x training seeds (eval.protocol.bootstrap_interval, "
                         f"{proto.n_boot} replicates, seed {proto.bootstrap_seed}); ratio intervals paired with the "
                         "oracle; recovery resamples plants with all their episodes' changed cells",
            "eval_protocol": proto.to_dict(),
            "met": met,
            "not_met": [k for k, v in met.items() if not v],
            "note": (f"affordable setting for a 2-core CPU budget: DDIM-{cfg.ctl.get('steps', 10)}, "
                     f"{cfg.ctl.get('samples', 1)} sample(s) per action for the plain DDPM rows, "
                     f"{cfg.sign_ctl['samples']} (median) for the sign-aware "
                     f"rows, sign estimator forgetting {cfg.sign_lam}, flip test "
                     f"{cfg.sign_flip_test or 'off'}"
                     + (", reference governor" if cfg.ctl.get("governor") else "")
                     + f"; {cfg.train.get('preset', 'tiny')} preset trained {cfg.train['steps']} steps"
                     + (f", predicting {cfg.train['prediction']}" if cfg.train.get("prediction", "epsilon") != "epsilon"
                        else "")
                     + f", on {cfg.train_topology} {cfg.N}x{cfg.N} data"),
        },
        "config": _config_dict(cfg),
        "provenance": {"git_commit": commit, "versions": package_versions(),
                       "seeds": {"plant": cfg.plant_seed, "episode": cfg.episode_seed,
                                 "training": list(cfg.train_seeds), "baseline_tuning": 0}},
        "models": models,
        "tunings": tunings,
        "cells": cells,
        "targets": _targets(cells, cfg),
        "complete": complete,
        "wall_seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - cpu_start,
    }


def _config_dict(cfg: PlantSwitchConfig) -> dict:
    d = asdict(cfg)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


def _summarise(per_seed: dict, cfg: PlantSwitchConfig) -> dict:
    first = per_seed[next(iter(per_seed))]
    out = {}
    for name in first:
        seeds = [s for s in per_seed if name in per_seed[s]]
        rows = [per_seed[s][name] for s in seeds]
        keys = ("median_recovery", "recovery_ratio_to_oracle")
        entry = {k: _finite(_mean_or_never([r[k] for r in rows])) for k in keys}
        for k in ("never_recovered", "median_band_after", "band_after_ratio_to_oracle", "median_band_reward",
                  "ratio_to_oracle"):
            entry[k] = float(np.mean([r[k] for r in rows]))
        if len(seeds) > 1 or name.startswith("ddpm"):
            entry["per_seed"] = {str(s): {k: r[k] for k in keys + ("never_recovered", "median_band_after",
                                                                       "band_after_ratio_to_oracle")}
                                 for s, r in zip(seeds, rows)}
        out[name] = entry
    return out


def _by_plant(results: list, values: list) -> np.ndarray | None:
    """Per-seed ``ClosedLoopResult``s and per-episode arrays -> (S, P, ·): each plant's episodes' values,
    flattened (``plant_index`` says which plant an episode ran on); None when plants differ in size."""
    out = []
    for res, v in zip(results, values):
        idx = np.asarray(res.plant_index)
        rows = [np.asarray(v(res, idx == p) if callable(v) else np.asarray(v)[idx == p]).ravel()
                for p in np.unique(idx)]
        if len({r.size for r in rows}) != 1:
            return None
        out.append(np.stack(rows))
    return np.stack(out) if len({o.shape for o in out}) == 1 else None


def _interval(pair):
    return [_finite(x) for x in pair] if pair is not None else None


def _add_intervals(summary: dict, results: dict, proto, rng: np.random.Generator) -> None:
    """Bootstrap intervals of median band-after and median recovery (and their ratios to the oracle)."""
    from .protocol import bootstrap_interval

    def arrays(res_list):
        band = _by_plant(res_list, [r.band_after for r in res_list])
        # recovery of the changed cells of every episode; a fixed share gives every plant as many
        rec = _by_plant(res_list, [lambda r, m: r.recovery[m][r.changed[m]]] * len(res_list))
        return band, rec

    ob, orec = arrays(results["oracle"])
    for name, res_list in results.items():
        band, rec = arrays(res_list)
        ci, rci = bootstrap_interval(band, rng, reference=ob, n_boot=proto.n_boot, confidence=proto.confidence)
        entry = summary[name]
        entry["band_after_ci"], entry["band_after_ratio_ci"] = _interval(ci), _interval(rci)
        entry["band_after_episodes"] = [[[round(float(x), 6) for x in pe] for pe in seed] for seed in band]
        if rec is not None and orec is not None and rec.shape[1:] == orec.shape[1:]:
            with np.errstate(invalid="ignore"):
                ci, rci = bootstrap_interval(rec, rng, reference=orec, n_boot=proto.n_boot,
                                             confidence=proto.confidence)
            entry["recovery_ci"], entry["recovery_ratio_ci"] = _interval(ci), _interval(rci)


def _targets(cells: list, cfg: PlantSwitchConfig) -> dict:
    """The issue's targets per learned / adaptive row (DDPM variants, sign-aware DDPMs, RLS): counts of table
    cells that meet each."""
    out = {}
    names = [f"ddpm-h{h}" for h in cfg.history]
    if getattr(cfg, "sign_aware", False):
        names += [f"sign-ddpm-h{h}" for h in cfg.sign_variants]
    if getattr(cfg, "rls_lam", None) is not None:
        names.append("rls")
    for name in [n for n in names if any(n in c["controllers"] for c in cells)]:
        rec = [c for c in cells if name in c["controllers"]]
        within3 = sum(1 for c in rec if c["controllers"][name]["median_recovery"] is not None
                      and c["controllers"][name]["median_recovery"] <= 3)
        band = sum(1 for c in rec if c["controllers"][name]["band_after_ratio_to_oracle"] >= 0.9)
        flips = [c for c in rec if c["switch"] == "gain-flip"]
        above_pid = sum(1 for c in flips if c["controllers"][name]["median_band_after"]
                        > c["controllers"]["pid"]["median_band_after"])
        flip_recovered = sum(1 for c in flips if c["controllers"][name]["median_recovery"] is not None)
        out[name] = {"cells": len(rec), "recovery_within_3": within3, "band_after_ge_0.9_oracle": band,
                     "gain_flip_cells": len(flips), "gain_flip_band_after_above_pid": above_pid,
                     "gain_flip_recovered": flip_recovered}
    return out


_ORDER = ("ddpm-h0", "ddpm-h2", "sign-ddpm-h0", "sign-ddpm-h2", "rls", "pid", "lqr", "bang-bang", "oracle")


def _rec(v) -> str:
    return "never" if v is None else f"{v:.1f}".rstrip("0").rstrip(".")


def render_plant_switch(data: dict) -> str:
    """Markdown for the README block ``plant_switch``: one row per family x topology x switch; cells
    "median recovery steps / band reward after the switch as a ratio to the oracle"; then readings."""
    cells = data["cells"]
    names = [n for n in _ORDER if n in cells[0]["controllers"]] + \
        [n for n in cells[0]["controllers"] if n not in _ORDER]
    p = data["protocol"]
    lines = [
        f"Plant switch at step K = {p['switch_at']} of T = {p['T']} (`{p['scenario']}` setpoints), {p['split']}, "
        f"{p['plants']} plants x {p['episodes']} episodes, training seeds {p['training_seeds']}. Each cell: median "
        "recovery time in steps on the changed cells (never = the median cell never recovered) / band reward "
        "over the 20 steps after K as a ratio to the oracle [95% bootstrap interval over plants x seeds].",
        "",
        "| family | grid | switch | " + " | ".join(names) + " |",
        "|---|---|---|" + "---|" * len(names),
    ]
    for c in cells:
        vals = []
        for n in names:
            v = c["controllers"].get(n)
            if v is None:
                vals.append("")
                continue
            ci = v.get("band_after_ratio_ci")
            tail = f" [{ci[0]:.2f}, {ci[1]:.2f}]" if n != "oracle" and ci and None not in ci else ""
            vals.append(f"{_rec(v['median_recovery'])} / {v['band_after_ratio_to_oracle']:.2f}{tail}")
        lines.append(f"| `{c['family']}` | {c['topology']} | {c['switch']} | " + " | ".join(vals) + " |")
    lines.append("")
    for name, t in data.get("targets", {}).items():
        lines.append(
            f"- `{name}`: recovery within 3 steps in {t['recovery_within_3']} of {t['cells']} rows; band reward "
            f"after the switch >= 0.9x the oracle in {t['band_after_ge_0.9_oracle']} of {t['cells']}; on gain-flip, "
            f"band reward after the switch above PID's in {t['gain_flip_band_after_above_pid']} of "
            f"{t['gain_flip_cells']} rows, median cell recovered at all in {t.get('gain_flip_recovered', 'n/a')} of "
            f"{t['gain_flip_cells']}.")
    if not data.get("complete", True):
        cfg = data.get("config", {})
        done = {(c["family"], c["topology"], c["switch"]) for c in cells}
        missing = [f"{f} {t} {k}" for f in cfg.get("families", []) for t in cfg.get("topologies", [])
                   for k in cfg.get("switches", []) if (f, t, k) not in done]
        lines.append(f"- Incomplete run: {len(cells)} rows finished; not run (stopped for the CPU budget): "
                     f"{', '.join(missing) or 'none named in the config'}.")
    if p.get("not_met"):
        lines.append(f"- Protocol not met: {', '.join(p['not_met'])} ({p.get('note', '')}).")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------
# command line


def validation_summary(parts: list[dict]) -> dict:
    """One JSON of VALIDATION-split plant-switch runs that differ in their recipe (training steps, what the UNet
    predicts, the governor, samples of the sign-aware rows, flip test): per run its recipe and, per family x grid
    x switch, every row's median recovery and band-after ratio. A part that is itself a summary contributes its
    runs unchanged, so a new run can be added to a committed summary. Raises ``InputError`` when a part is not on
    the validation split."""
    from datagen.errors import InputError
    from datagen.provenance import package_versions

    runs = []
    for p in parts:
        if p.get("section") == "plant_switch_validation":
            runs.extend(p["runs"])
            continue
        if not p["protocol"]["split"].startswith("VALIDATION"):
            raise InputError(f"not a validation-split run: {p['protocol']['split']}")
        c = p["config"]
        runs.append({
            "recipe": {"train_steps": c["train"]["steps"], "prediction": c["train"].get("prediction", "epsilon"),
                       "preset": c["train"].get("preset", "tiny"),
                       "governor": bool(c["ctl"].get("governor", False)),
                       "plain_samples": c["ctl"].get("samples", 1),
                       "sign_samples": c.get("sign_samples") or c["ctl"].get("samples", 1),
                       "flip_test": c.get("sign_flip_test"), "sign_lam": c["sign_lam"]},
            "size": f"{c['plants']} plants x {c['episodes']} episodes, training seeds {c['train_seeds']}",
            "git_commit": p["provenance"].get("git_commit"),
            "cells": [{"family": x["family"], "topology": x["topology"], "switch": x["switch"],
                       "rows": {n: {"median_recovery": v["median_recovery"],
                                    "band_after_ratio_to_oracle": v["band_after_ratio_to_oracle"]}
                                for n, v in x["controllers"].items()}} for x in p["cells"]],
        })
    return {"section": "plant_switch_validation",
            "not_test": "VALIDATION numbers (plant seed 1, episode seed 1) for choosing the recipe: not test results",
            "runs": runs, "provenance": {"versions": package_versions(), "parts": len(runs)}}


def _ddpm_rows(runs: list[dict]) -> list[str]:
    """The DDPM row names present in any run: plain ``ddpm-h<H>`` first, then ``sign-ddpm-h<H>``, by H."""
    names = {n for r in runs for c in r["cells"] for n in c["rows"] if n.startswith(("ddpm-", "sign-ddpm-"))}
    return sorted(names, key=lambda n: (n.startswith("sign-"), int(n.rsplit("-h", 1)[1])))


def render_plant_switch_validation(data: dict) -> str:
    """Markdown for the README block ``plant_switch_validation``: one row per recipe x family x grid, every
    DDPM row's "recovery / band-after ratio" (plain and sign-aware, per history variant)."""
    cols = _ddpm_rows(data["runs"])
    lines = ["VALIDATION split (plant seed 1, episode seed 1), not test results. Each cell: median recovery steps / "
             "band reward over the 20 steps after K as a ratio to the oracle. DDPM: what the UNet predicts "
             "(ε: epsilon, v: v-prediction) and whether the reference governor is on.", "",
             "| training steps | DDPM | samples (sign rows) | flip test | family | grid | switch | "
             + " | ".join(cols) + " | size |",
             "|---" * (8 + len(cols)) + "|"]
    for r in data["runs"]:
        rc = r["recipe"]
        ddpm = {"epsilon": "ε", "v_prediction": "v", "sample": "x0"}[rc.get("prediction", "epsilon")]
        ddpm += ", governor" if rc.get("governor") else ""
        ddpm += f", {rc['preset']}" if rc.get("preset", "tiny") != "tiny" else ""
        for c in r["cells"]:
            vals = ["" if (v := c["rows"].get(n)) is None
                    else f"{_rec(v['median_recovery'])} / {v['band_after_ratio_to_oracle']:.2f}" for n in cols]
            lines.append(f"| {rc['train_steps']} | {ddpm} | {rc['sign_samples']} | {rc['flip_test'] or 'off'} | "
                         f"`{c['family']}` | {c['topology']} | {c['switch']} | {' | '.join(vals)} | {r['size']} |")
    return "\n".join(lines)
