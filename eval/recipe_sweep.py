"""One table from several VALIDATION-split ``eval study`` JSONs that differ in one recipe choice each.

    from eval.recipe_sweep import render_recipe_sweep
    print(render_recipe_sweep({"a_validation.json": doc_a, "b_validation.json": doc_b}))

Each study becomes a row: its DDPM column's ratio to the oracle per scenario, with the 95% interval, and their
mean; the recipe fields in which it differs from the first study (the base); and its models' training
CPU-seconds. The row with the highest mean ratio is marked chosen (the selection rule of the README's recipes). Baselines come
from the first study (they do not depend on the recipe). Refuses studies of other splits, plants or episodes, so
a sweep is always read on the same validation episodes.
"""

from __future__ import annotations

from datagen.errors import InputError

from .protocol import is_validation
from .results_large import NRMSE_TARGET, ratio_target

__all__ = ["render_recipe_sweep", "render_nrmse_sweep", "render_pid_sweep", "render_target_sweep", "render_lead_validation", "RECIPE_FIELDS"]

RECIPE_FIELDS = ("family", "topology", "N", "policy", "data_scenario", "noise", "noise_low", "data_runs", "data_plants", "mode", "preset", "train_steps",
                 "lr", "lr_schedule", "batch_size", "target", "history", "opening", "first_weight", "prediction", "sampler", "sampler_steps", "samples",
                 "combine", "init_noise", "governor", "setpoint_lead", "still_approach", "first_approach")
"""Study config fields that make a recipe (the others name files or sizes)."""

SAMPLING_FIELDS = ("sampler", "sampler_steps", "samples", "combine", "init_noise", "governor", "setpoint_lead",
                   "still_approach", "first_approach")
"""The recipe fields of the controller; a study of given models (``--model``) has only these of its own."""

_SAME = ("split", "n_plants", "episodes", "T", "plant_seed", "episode_seed")


def _ddpm_column(doc: dict) -> str:
    return doc["config"]["name"]


def _field(cfg: dict, key: str):
    return cfg.get(key, {"prediction": "epsilon", "init_noise": 1.0, "setpoint_lead": 0.0, "opening": False,
                          "lr_schedule": "constant", "combine": "median", "first_weight": 1,
                          "still_approach": 1.0, "first_approach": None}.get(key))


def _effective(cfg: dict, trained: dict) -> tuple[dict, bool]:
    """``(recipe, known)`` of a study's config. A study of given models (``--model``) gets the training fields of
    the study in the sweep that trained them (``trained``: run folder -> config) and keeps its own sampling
    fields; ``known`` is False for given models no study of the sweep trained."""
    if not cfg.get("models"):
        return cfg, True
    src = trained.get(str(cfg["models"][0]))
    if src is None:
        return cfg, False
    return dict(src, **{k: cfg[k] for k in SAMPLING_FIELDS if k in cfg}, models=cfg["models"], name=cfg["name"]), True


def _diff(base: dict, cfg: dict, known: bool = True) -> str:
    """The recipe fields in which ``cfg`` differs from ``base``. For given models whose training recipe is not
    ``known`` (it is in the models, not the config): the column name and the sampling fields only."""
    out = []
    for k in (RECIPE_FIELDS if known else SAMPLING_FIELDS):
        v = _field(cfg, k)
        if v != _field(base, k):
            out.append(k if v is True else f"no {k}" if v is False else f"{k} {v}")
    if not known and cfg.get("models") != base.get("models"):
        return ", ".join([f"`{cfg['name']}`"] + out)
    return ", ".join(out) if out else "base"


def _code(label: str) -> str:
    """A row label as inline code, unless it already holds code spans (a given model's column name)."""
    return label if "`" in label else f"`{label}`"


def _train_cpu_s(doc: dict) -> float | None:
    vals = [m.get("train_cpu_seconds") for m in doc.get("models", [])]
    vals = [v for v in vals if isinstance(v, (int, float))]
    return sum(vals) / len(vals) if vals else None


def _checked(docs: dict) -> list[tuple[str, dict]]:
    """``docs``' items, refused unless all are VALIDATION studies of the same plants and episodes."""
    items = list(docs.items())
    if not items:
        raise InputError("a recipe sweep needs at least one study JSON")
    base_path, base = items[0]
    proto0 = base["protocol"]
    for path, doc in items:
        if doc.get("kind") != "study":
            raise InputError(f"{path}: not an eval study JSON")
        p = doc["protocol"]
        if not is_validation(p.get("split")):
            raise InputError(f"{path}: a recipe sweep reads VALIDATION studies only, this one is {p.get('split')!r}")
        bad = [k for k in _SAME if p.get(k) != proto0.get(k)]
        if bad:
            raise InputError(f"{path}: {bad[0]} {p.get(bad[0])!r} differs from {base_path}'s {proto0.get(bad[0])!r}")
    return items


def _trained(items: list[tuple[str, dict]]) -> dict:
    """Run folder -> config of the studies in ``items`` that trained their model."""
    return {str(d["models"][0]["run_dir"]): d["config"] for _, d in items
            if not d["config"].get("models") and d.get("models") and d["models"][0].get("run_dir")}


def _where(cfg: dict, proto: dict) -> str:
    """A sweep's heading: the grid and the validation split it was read on."""
    return (f"{cfg['topology']} `{cfg['family']}`, N = {cfg['N']}, VALIDATION split (plant seed {proto['plant_seed']}, "
            f"episode seed {proto['episode_seed']}; not test results)")


def _size(proto: dict) -> str:
    """A sweep's episodes and training seeds."""
    return (f"{proto['n_plants']} plants x {proto['episodes']} episodes, T = {proto['T']}, training seeds "
            f"{', '.join(map(str, proto['training_seeds']))}")


def _worst_if_nan(x, worst: float) -> float:
    """``x``, or ``worst`` where it is NaN or missing (a ratio that was not measured reads as the worst)."""
    return worst if x is None or x != x else float(x)


def _sweep_base(docs: dict) -> tuple[list[tuple[str, dict]], dict, dict, list[str]]:
    """``docs``' checked items (``_checked``), the first study's protocol and config, and its scenarios."""
    items = _checked(docs)
    base = items[0][1]
    return items, base["protocol"], base["config"], [s for s in base["protocol"]["scenarios"] if s in base["cells"]]


def _sweep_rows(items: list[tuple[str, dict]], scenarios: list[str], need: dict[str, str] | None = None):
    """Per study of a sweep: its change from the first study, its DDPM cells in ``scenarios`` (refused where one is
    missing, or lacks a key of ``need``: key -> what it is), their band ratios and their NRMSE ratios (NaN: the
    worst)."""
    need = need or {}
    cfg0, trained = items[0][1]["config"], _trained(items)
    out = []
    for _, doc in items:
        name = _ddpm_column(doc)
        cells = [doc["cells"].get(s, {}).get(name) for s in scenarios]
        if any(c is None or any(k not in c for k in need) for c in cells):
            raise InputError(f"{name}: a study of the sweep lacks a scenario of the first"
                             + "".join(f" or its {what}" for what in need.values()))
        out.append((_diff(cfg0, *_effective(doc["config"], trained)), cells, [c["ratio_to_oracle"] for c in cells],
                    [_worst_if_nan(c["nrmse_ratio"], float("inf")) for c in cells]))
    return out


def render_recipe_sweep(docs: dict) -> str:
    """Markdown: one row per study of ``docs`` (path -> study JSON), in the given order."""
    items = _checked(docs)
    base_path, base = items[0]
    proto0 = base["protocol"]
    scenarios = [s for s in proto0["scenarios"] if all(s in d["cells"] for _, d in items)]
    trained = _trained(items)
    cfg0 = base["config"]
    head = (f"{_where(cfg0, proto0)}: ratio of the DDPM's median band reward to the oracle's [95% interval], "
            f"{_size(proto0)}.")
    lines = [head, "", "| recipe (change from the first row) | " + " | ".join(scenarios) + " | mean | train CPU-s |",
             "|---" * (len(scenarios) + 3) + "|"]
    rows, means = [], []
    for path, doc in items:
        cells = doc["cells"]
        name = _ddpm_column(doc)
        row, ratios = [], []
        for s in scenarios:
            c = cells[s].get(name)
            if c is None:
                row.append("n/a")
                continue
            ratios.append(c["ratio_to_oracle"])
            lo, hi = c.get("ratio_ci") or (None, None)
            row.append(f"{c['ratio_to_oracle']:.2f}" + (f" [{lo:.2f}, {hi:.2f}]" if lo is not None else ""))
        means.append(sum(ratios) / len(ratios) if len(ratios) == len(scenarios) else float("-inf"))
        cpu = _train_cpu_s(doc)
        rows.append((_diff(cfg0, *_effective(doc["config"], trained)), row, f"{cpu:.0f}" if cpu is not None else "n/a"))
    best = max(range(len(rows)), key=lambda i: means[i])
    for i, (what, row, cpu) in enumerate(rows):
        mean = f"{means[i]:.3f}" if means[i] != float("-inf") else "n/a"
        what = f"**{what} (chosen)**" if i == best else what
        lines.append(f"| {what} | " + " | ".join(row) + f" | {mean} | {cpu} |")
    baselines = [b for b in cells_names(base) if b != _ddpm_column(base)]
    shown = [b for b in baselines if b != "oracle"]
    if shown:
        lines.append("")
        lines.append("Baselines on the same episodes (ratio to the oracle): " + "; ".join(
            f"{b} " + ", ".join(f"{s} {base['cells'][s][b]['ratio_to_oracle']:.2f}" for s in scenarios)
            for b in shown) + ".")
    return "\n".join(lines) + "\n"


def render_nrmse_sweep(docs: dict) -> str:
    """Markdown: a sweep read by both of issue 12's targets, band reward and NRMSE, for a recipe that meets the
    first and misses the second. Per study of ``docs`` (path -> study JSON, the recipe first) and scenario: the
    ratio of the DDPM's median band reward to the oracle's, then its NRMSE ratio; the mean band ratio and the
    largest NRMSE ratio. The rule (declared before such a sweep is run): among the rows whose mean band ratio is
    at least the first row's (to 4 decimals), the lowest largest NRMSE ratio is chosen."""
    items, proto0, cfg0, scenarios = _sweep_base(docs)
    rows = [(what, band, nrmse, round(sum(band) / len(band), 4), _train_cpu_s(doc))
            for (what, _, band, nrmse), (_, doc) in zip(_sweep_rows(items, scenarios), items)]
    floor = rows[0][3]
    eligible = [i for i, r in enumerate(rows) if r[3] >= floor]
    best = min(eligible, key=lambda i: max(rows[i][2]))
    head = (f"{_where(cfg0, proto0)}, {_size(proto0)}: per scenario the DDPM's band-reward ratio to the oracle "
            f"/ its NRMSE ratio to the oracle's. Chosen: among the rows whose mean band ratio is at least the first "
            f"row's ({floor:.4f}), the lowest largest NRMSE ratio.")
    lines = [head, "", "| recipe (change from the first row) | " + " | ".join(scenarios)
             + " | mean band | largest NRMSE | train CPU-s |", "|---" * (len(scenarios) + 4) + "|"]
    for i, (what, band, nrmse, mean, cpu) in enumerate(rows):
        what = f"**{what} (chosen)**" if i == best else what
        lines.append(f"| {what} | " + " | ".join(f"{b:.4f} / {q:.3f}" for b, q in zip(band, nrmse))
                     + f" | {mean:.4f} | {max(nrmse):.3f} | " + (f"{cpu:.0f}" if cpu is not None else "n/a") + " |")
    lower = [rows[i][0] for i in range(1, len(rows)) if max(rows[i][2]) < max(rows[0][2])]
    kept = [rows[i][0] for i in range(1, len(rows)) if i in eligible]
    lines.append("")
    names = lambda xs: "; ".join(_code(x) for x in xs) or "none"  # noqa: E731  (a row's name may hold commas)
    lines.append("Rows below the first in largest NRMSE ratio: " + names(lower)
                 + ". Rows at or above its mean band ratio: " + names(kept) + ". "
                 + ("So the first row stays." if best == 0 else f"Chosen: {_code(rows[best][0])}."))
    met = [s for s, q in zip(scenarios, rows[best][2]) if q <= NRMSE_TARGET]
    missed = [f"{s} {q:.3f}" for s, q in zip(scenarios, rows[best][2]) if q > NRMSE_TARGET]
    lines.append("")
    lines.append(f"The chosen row's NRMSE ratio is within issue 12's {NRMSE_TARGET:g}x in {len(met)} of {len(scenarios)} scenarios"
                 + (f"; above it in {', '.join(missed)}." if missed else "."))
    return "\n".join(lines) + "\n"


def render_pid_sweep(docs: dict) -> str:
    """Markdown: a sweep read by issue 12's "not below PID" target, for a recipe that meets the ratio and NRMSE
    targets and is below PID in some scenarios. Per study of ``docs`` (path -> study JSON, the recipe first) and
    scenario: the DDPM's band-reward ratio to the oracle, then its paired ratio to PID (``vs_pid``). The rule
    (declared before such a sweep is run): among the rows that meet the ratio and NRMSE targets in every scenario,
    the most scenarios whose paired DDPM / PID ratio is at least 1 (to 4 decimals); ties go to the higher mean band
    ratio (to 4 decimals), then to the earlier row."""
    items, proto0, cfg0, scenarios = _sweep_base(docs)
    floor = ratio_target(cfg0["family"])
    rows = []
    for what, cells, band, nrmse in _sweep_rows(items, scenarios, need={"vs_pid": "paired ratio to PID (vs_pid)"}):
        vs = [round(_worst_if_nan(c["vs_pid"].get("ratio"), float("-inf")), 4) for c in cells]
        ok = all(b >= floor for b in band) and all(q <= NRMSE_TARGET for q in nrmse)
        rows.append((what, band, vs, ok, sum(v >= 1 for v in vs), round(sum(band) / len(band), 4)))
    eligible = [i for i, r in enumerate(rows) if r[3]]
    best = min(eligible, key=lambda i: (-rows[i][4], -rows[i][5], i)) if eligible else None
    head = (f"{_where(cfg0, proto0)}, {_size(proto0)}: per scenario the DDPM's band-reward ratio to the oracle "
            f"/ its paired ratio to PID on the same plants and episodes. Chosen: among the rows that meet the ratio "
            f"(>= {floor:g}) and NRMSE (<= {NRMSE_TARGET:g}x) targets in every scenario, the most scenarios with "
            f"DDPM / PID >= 1 (to 4 decimals, as shown), then the higher mean band ratio (to 4 decimals), then the "
            f"first row (the base) and the earlier row.")
    lines = [head, "", "| recipe (change from the first row) | " + " | ".join(scenarios)
             + " | targets met | DDPM / PID >= 1 | mean band |", "|---" * (len(scenarios) + 4) + "|"]
    for i, (what, band, vs, ok, n, mean) in enumerate(rows):
        what = f"**{what} (chosen)**" if i == best else what
        lines.append(f"| {what} | " + " | ".join(f"{b:.4f} / {v:.4f}" for b, v in zip(band, vs))
                     + f" | {'yes' if ok else 'no'} | {n} of {len(scenarios)} | {mean:.4f} |")
    lines.append("")
    if best is None:
        lines.append("No row meets the ratio and NRMSE targets in every scenario, so none is chosen.")
    else:
        below = [s for s, v in zip(scenarios, rows[best][2]) if v < 1]
        lines.append(("So the first row stays." if best == 0 else f"Chosen: {_code(rows[best][0])}.")
                     + f" Its paired DDPM / PID point estimate is at least 1 in {rows[best][4]} of {len(scenarios)} "
                     + "scenarios" + (f"; below it in {', '.join(below)}." if below else "."))
    return "\n".join(lines) + "\n"


def render_target_sweep(docs: dict) -> str:
    """Markdown: a sweep read by all three of issue 12's targets at once. Per study of ``docs`` (path -> study JSON,
    the recipe first) and scenario: the DDPM's band-reward ratio to the oracle, its NRMSE ratio and its paired
    ratio to PID (``vs_pid``). A scenario is met where the band ratio reaches the family's floor, the NRMSE ratio
    (to 3 decimals) is at most 1.1 and the paired DDPM / PID 95% interval is not wholly below 1. The rule (declared
    before such a sweep is run): the most scenarios met; ties go to the higher mean band ratio (to 4 decimals),
    then to the earlier row (the first is the base)."""
    items, proto0, cfg0, scenarios = _sweep_base(docs)
    floor = ratio_target(cfg0["family"])
    rows = []
    for what, cells, band, nrmse in _sweep_rows(items, scenarios, need={"vs_pid": "paired ratio to PID (vs_pid)"}):
        band = [_worst_if_nan(b, float("-inf")) for b in band]
        hi = [_worst_if_nan((c["vs_pid"].get("ratio_ci") or [None, None])[1], float("-inf")) for c in cells]
        met = [b >= floor and round(q, 3) <= NRMSE_TARGET and h >= 1 for b, q, h in zip(band, nrmse, hi)]
        vs = [_worst_if_nan(c["vs_pid"].get("ratio"), float("nan")) for c in cells]
        rows.append((what, band, nrmse, vs, met, round(sum(band) / len(band), 4), hi))
    best = min(range(len(rows)), key=lambda i: (-sum(rows[i][4]), -rows[i][5], i))
    head = (f"{_where(cfg0, proto0)}, {_size(proto0)}: per scenario the DDPM's band-reward ratio to the oracle / its "
            f"NRMSE ratio to the oracle's / its paired ratio to PID on the same plants and episodes (* where the "
            f"scenario misses a target: band < {floor:g}, NRMSE > {NRMSE_TARGET:g}x to 3 decimals, or the paired "
            f"95% interval wholly below 1). Chosen: the most scenarios meeting all three, then the higher mean band "
            f"ratio (to 4 decimals), then the first row (the base) and the earlier row.")
    lines = [head, "", "| recipe (change from the first row) | " + " | ".join(scenarios)
             + " | scenarios met | mean band |", "|---" * (len(scenarios) + 3) + "|"]
    for i, (what, band, nrmse, vs, met, mean, _) in enumerate(rows):
        what = f"**{what} (chosen)**" if i == best else what
        lines.append(f"| {what} | " + " | ".join(f"{b:.4f} / {q:.3f} / {v:.4f}{'' if m else ' *'}"
                                                  for b, q, v, m in zip(band, nrmse, vs, met))
                     + f" | {sum(met)} of {len(scenarios)} | {mean:.4f} |")
    missed = [s for s, m in zip(scenarios, rows[best][4]) if not m]
    lines += ["", ("So the first row stays." if best == 0 else f"Chosen: {_code(rows[best][0])}.")
              + f" It meets all three targets in {sum(rows[best][4])} of {len(scenarios)} scenarios"
              + (f"; not in {', '.join(missed)}." if missed else ".")]
    _, band, nrmse, _, met, _, hi = rows[best]
    margins = [(m, s, k, v, t) for s, b, q, h, ok in zip(scenarios, band, nrmse, hi, met) if ok
               for k, v, t, m in (("band ratio", b, floor, b - floor),
                                  ("NRMSE ratio", q, NRMSE_TARGET, NRMSE_TARGET - round(q, 3)),
                                  ("upper end of DDPM / PID", h, 1.0, h - 1.0))]
    if margins:
        m, s, k, v, t = min(margins)
        lines[-1] += f" Its narrowest pass: {s}, {k} {v:.6f} against {t:g} (a margin of {m:.1e})."
    return "\n".join(lines) + "\n"


def cells_names(doc: dict) -> list[str]:
    """Column names of a study's cells (its first scenario's), in order."""
    first = next(iter(doc["cells"].values()))
    return list(first)


def render_lead_validation(docs: dict) -> str:
    """Markdown: one setpoint lead for a cell family on several topologies, chosen on VALIDATION studies.

    ``docs`` (path -> study JSON) holds one study per (topology, lead) with the same models per topology; rows are
    the leads, columns per topology the ratio in ``fast`` and the mean ratio over the scenarios. The chosen lead has
    the highest mean over the topologies' means; the per-topology best is named beside it.
    """
    by: dict[str, dict[float, dict]] = {}
    for path, doc in docs.items():
        if not is_validation(doc.get("protocol", {}).get("split")):
            raise InputError(f"{path}: a lead sweep reads VALIDATION studies only")
        cfg = doc["config"]
        by.setdefault(cfg["topology"], {})[float(cfg.get("setpoint_lead", 0.0) or 0.0)] = doc
    topos = list(by)
    leads = sorted({lead for t in topos for lead in by[t]})
    if any(set(by[t]) != set(leads) for t in topos):
        raise InputError("every topology needs a study for every lead")
    first = next(iter(docs.values()))
    proto, fam = first["protocol"], first["config"]["family"]
    scen = [s for s in proto["scenarios"] if all(s in d["cells"] for d in docs.values())]

    def ratios(doc):
        name = doc["config"]["name"]
        return {s: doc["cells"][s][name]["ratio_to_oracle"] for s in scen}

    mean = {t: {lead: sum(ratios(by[t][lead]).values()) / len(scen) for lead in leads} for t in topos}
    pooled = {lead: sum(mean[t][lead] for t in topos) / len(topos) for lead in leads}
    best = max(leads, key=lambda lead: pooled[lead])
    head = (f"`{fam}` cells, N = {first['config']['N']}, VALIDATION split (plant seed {proto['plant_seed']}, episode "
            f"seed {proto['episode_seed']}; not test results), {proto['n_plants']} plants x {proto['episodes']} episodes, "
            f"T = {proto['T']}, training seed {', '.join(map(str, proto['training_seeds']))}: the same model per topology "
            f"with each setpoint lead; ratio to the oracle in `fast` and the mean over {', '.join(scen)}.")
    cols = [f"{t}: fast | {t}: mean" for t in topos]
    lines = [head, "", "| setpoint lead | " + " | ".join(cols) + " | mean over topologies |",
             "|---" * (2 * len(topos) + 2) + "|"]
    for lead in leads:
        cells = [f"{ratios(by[t][lead])['fast']:.3f} | {mean[t][lead]:.4f}" if "fast" in scen else f"– | {mean[t][lead]:.4f}"
                 for t in topos]
        tag = f"**{lead:g} (chosen)**" if lead == best else f"{lead:g}"
        lines.append(f"| {tag} | " + " | ".join(cells) + f" | {pooled[lead]:.4f} |")
    pid = [f"{t} {by[t][leads[0]]['cells']['fast']['pid']['ratio_to_oracle']:.3f}" for t in topos
           if "fast" in scen and "pid" in by[t][leads[0]]["cells"]["fast"]]
    own = {t: max(leads, key=lambda lead: mean[t][lead]) for t in topos}
    lines.append("")
    lines.append(f"Chosen: lead {best:g}, the highest mean over the topologies ({pooled[best]:.4f}). Chosen per "
                 f"topology the rule would give " + ", ".join(f"{own[t]:g} ({t})" for t in topos) + "."
                 + (f" PID in `fast` on the same episodes: {', '.join(pid)}." if pid else ""))
    return "\n".join(lines) + "\n"
