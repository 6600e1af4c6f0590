"""Reading and presenting a study JSON (``python -m eval study``, ``eval.study``): its markdown table, the
test-split guard, and the README block of the Results section (``render_results``, registered in
``eval.render``).

    from eval.study_report import load_study, render_results
    print(render_results(load_study("data/results/study_gain8_k1.json")))
"""

from __future__ import annotations

import json
from pathlib import Path

from datagen.errors import InputError

__all__ = ["study_markdown", "load_study", "require_test", "render_results"]


def study_markdown(doc: dict) -> str:
    """Markdown table of a study JSON: rows scenarios, columns controllers; cells value (ratio) [ci]."""
    cells = doc["cells"]
    proto = doc["protocol"]
    scen = list(cells)
    ctls = list(next(iter(cells.values())))
    split = proto["split"]
    label = ("TEST split" if split == "test" else
             f"VALIDATION split ({split}: plant seed {proto.get('plant_seed')}, episode seed "
             f"{proto.get('episode_seed')}; not a test result)")
    head = (f"{doc['config']['topology']} `{doc['config']['family']}`, N = {doc['config']['N']}, {label}: "
            f"mean over {len(proto['training_seeds'])} training seeds of the median band reward (ratio to the "
            f"oracle) [95% interval of the ratio], {proto['n_plants']} held-out plants x {proto['episodes']} "
            f"episodes, T = {proto['T']}")
    lead = doc["config"].get("setpoint_lead", 0.0)
    if lead:
        head += f"; `{doc['config']['name']}` with setpoint lead {lead:g}"
    # a first approach of 1 differs from None (the still approach at the first call) where the still approach is not 1
    still = doc["config"].get("still_approach")
    if still not in (None, 1.0):
        head += f", still approach {still:g}"
    first = doc["config"].get("first_approach")
    if first is not None and (first != 1.0 or still not in (None, 1.0)):
        head += f", first approach {first:g}"
    lines = [head, "", "| scenario | " + " | ".join(ctls) + " |", "|---" * (len(ctls) + 1) + "|"]
    for sc in scen:
        row = []
        for c in ctls:
            v = cells[sc][c]
            lo, hi = v["ratio_ci"]
            row.append(f"{v['median_band_reward']:.3f} ({v['ratio_to_oracle']:.2f}) [{lo:.2f}, {hi:.2f}]")
        lines.append(f"| {sc} | " + " | ".join(row) + " |")
    if proto.get("shortfalls"):
        lines += ["", "Below the published protocol: " + "; ".join(proto["shortfalls"]) + "."]
    return "\n".join(lines)


def load_study(path) -> dict:
    """Read a study JSON; ``InputError`` if it is not one."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such study JSON")
    doc = json.loads(p.read_text())
    if doc.get("kind") != "study" or "protocol" not in doc:
        raise InputError(f"{p}: not a study JSON (no protocol)")
    return doc


def require_test(doc: dict, what: str = "results") -> None:
    """Refuse to present a study as a test result unless it ran on the test split."""
    split = doc.get("protocol", {}).get("split")
    if split != "test":
        raise InputError(f"{what} ran on the {split!r} split; only the test split is reported as a result")


def _cell_text(v: dict) -> str:
    lo, hi = v["ratio_ci"]
    return f"{v['median_band_reward']:.3f} ({v['ratio_to_oracle']:.2f}; {lo:.2f}–{hi:.2f})"


def _sampling_words(cfg: dict) -> str:
    """The recipe line's words for ``init_noise`` and ``setpoint_lead`` (nothing at their defaults)."""
    v = cfg.get("init_noise", 1.0)
    lead = cfg.get("setpoint_lead", 0.0)
    how = cfg.get("combine", "median") if cfg.get("samples", 1) > 1 else "median"
    return ("" if how == "median" else " combined cautiously (mean weighted by 1 / a_i², not the median)") + (
        "" if v == 1.0 else (" from the prior's mean (init-noise 0: one deterministic pass)" if v == 0
                                 else f", init-noise {v:g}")) + (
        f", setpoint lead {lead:g} (asked for sp + {lead:g} × the setpoint's last change)" if lead else "") + (
        f", still approach {k:g} (asked for s + {k:g} (sp − s) where the setpoint is still)"
        if (k := cfg.get("still_approach", 1.0)) != 1.0 else "") + (
        f", first approach {f:g} (asked for s + {f:g} (sp − s) at the first call)"
        if (f := cfg.get("first_approach")) is not None else "")


def render_results(doc: dict) -> str:
    """README block of a test-split study JSON: band-reward and NRMSE tables, with readings from the data.

    Refuses (``InputError``) a study that did not run on the test split.
    """
    require_test(doc, "the README's Results study")
    cfg, proto, cells = doc["config"], doc["protocol"], doc["cells"]
    scen = list(cells)
    ctls = list(next(iter(cells.values())))
    name = cfg["name"]
    order = [name] + [c for c in ctls if c not in (name, "oracle")] + ["oracle"]
    seeds = proto["training_seeds"]
    lines = [
        f"**{cfg['topology']} `{cfg['family']}`, N = {cfg['N']}, test split** (held-out plant seed "
        f"{proto['plant_seed']}, episode seed {proto['episode_seed']}): {proto['n_plants']} plants × "
        f"{proto['episodes']} episodes × T = {proto['T']} per scenario, {len(seeds)} training seeds "
        f"({', '.join(map(str, seeds))}). Cells: mean over training seeds of the median band reward "
        f"(ratio to the oracle; {proto['confidence']:.0%} bootstrap interval of the ratio over plants × seeds). "
        f"Baselines and the oracle do not depend on a training seed.",
        "",
        "| scenario | " + " | ".join(order) + " |",
        "|---|" + "---|" * len(order),
    ]
    for sc in scen:
        lines.append(f"| {sc} | " + " | ".join(_cell_text(cells[sc][c]) for c in order) + " |")
    lines += ["", "Normalised tracking RMSE (|s − sp| / setpoint range; median over episodes, mean over seeds; "
              "in brackets the ratio to the oracle's, > 1 is worse):", "",
              "| scenario | " + " | ".join(order) + " |", "|---|" + "---|" * len(order)]
    for sc in scen:
        lines.append(f"| {sc} | " + " | ".join(f"{cells[sc][c]['median_nrmse']:.3f} ({cells[sc][c]['nrmse_ratio']:.2f})"
                                               for c in order) + " |")
    lines.append("")
    d = {sc: cells[sc][name] for sc in scen}
    ratios = [d[sc]["ratio_to_oracle"] for sc in scen]
    worst = min(scen, key=lambda sc: d[sc]["ratio_to_oracle"])
    lines.append(f"Reading: `{name}` reaches {min(ratios):.2f}–{max(ratios):.2f} of the oracle (lowest: {worst}, "
                 f"interval {d[worst]['ratio_ci'][0]:.2f}–{d[worst]['ratio_ci'][1]:.2f}).")
    for b in [c for c in order if c not in (name, "oracle")]:
        above = [sc for sc in scen if d[sc]["median_band_reward"] > cells[sc][b]["median_band_reward"]]
        clear = [sc for sc in above if d[sc]["ci"][0] > cells[sc][b]["median_band_reward"]]
        lines.append(f"- above {b} in {len(above)} of {len(scen)} scenarios"
                     + (f" ({', '.join(above)})" if above and len(above) < len(scen) else "")
                     + f"; with the lower end of its interval above {b}'s value in {len(clear)}.")
    beyond = [(sc, c) for sc in scen for c in order if c != "oracle" and cells[sc][c]["ratio_to_oracle"] > 1.005]
    if beyond:
        why = ("when the setpoint moves every step" if {sc for sc, _ in beyond} <= {"fast"} else
               "when the setpoint moves every step or a cell has more than one state")
        lines.append(f"- ratios above 1 ({', '.join(sorted({sc for sc, _ in beyond}))}; "
                     f"{', '.join(dict.fromkeys(c for _, c in beyond))}): the one-step oracle is greedy, not "
                     f"optimal, {why}.")
    lines.append("")
    if cfg.get("models"):  # trained elsewhere: the data and training fields of the config were not used
        lines.append(f"Models: {len(cfg['models'])} run folders given to the study (`--model`, one per training "
                     f"seed); controller {cfg['sampler'].upper()}-{cfg['sampler_steps']}, {cfg['samples']} "
                     f"sample(s){_sampling_words(cfg)}. How they were made and chosen: {doc.get('recipe_choice') or 'not recorded'}.")
    else:
        how = (f"{cfg['data_scenario']} setpoints, noise {cfg['noise']}"
               + (f" (each run's level uniform in [{cfg['noise_low']:g}, {cfg['noise']:g}])"
                  if cfg.get("noise_low") is not None else "") + ", " if cfg["policy"] == "setpoint" else "")
        lines.append(f"Recipe: `{cfg['policy']}` policy data ({how}"
                     f"{cfg['data_runs']} runs × {cfg['data_steps']} steps on {cfg['data_plants']} plants per training "
                     f"seed), `{cfg['mode']}` `{cfg['preset']}`"
                     + (f" predicting {cfg['prediction']}" if cfg.get("prediction", "epsilon") != "epsilon" else "")
                     + f", channel 5 = `{cfg['target']}`, {cfg['train_steps']} "
                     f"steps at lr {cfg['lr']:g}"
                     + (f" ({cfg['lr_schedule']} schedule)" if cfg.get("lr_schedule", "constant") != "constant" else "")
                     + (f", each run's first window {cfg['first_weight']}x" if cfg.get("first_weight", 1) != 1 else "")
                     + f", batch {cfg['batch_size']}; controller {cfg['sampler'].upper()}-"
                     f"{cfg['sampler_steps']}, {cfg['samples']} sample(s){_sampling_words(cfg)}{', governor' if cfg['governor'] else ''}. "
                     f"How it was chosen: {doc.get('recipe_choice') or 'not recorded'}.")
    status = "complete" if doc.get("complete") else "INCOMPLETE (a run was cut short)"
    short = proto.get("shortfalls") or []
    lines.append(f"Run: {status}; {doc.get('seconds', 0) / 60:.0f} min wall, {doc.get('cpu_seconds', 0) / 60:.0f} "
                 f"CPU-min; commit `{str(doc.get('git_commit'))[:10]}`"
                 + (f"; below the published protocol: {'; '.join(short)}" if short else "; meets the protocol")
                 + (" ; evaluated with --allow-train-data" if doc.get("allow_train_data") else "") + ".")
    return "\n".join(lines)
