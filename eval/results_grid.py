"""README block: issue 12's target grid in one table, one row per committed test-split study (``issue12_grid``).

    from eval.results_grid import render_results_grid
    print(render_results_grid({"data/results/study_gain8_cell.json": doc, ...}))

Each row reads one ``eval study`` JSON of the test split: topology, cell family, grid N, the grid its models were
trained on, episodes per plant, its DDPM column's ratio to the oracle per scenario, and issue 12's targets read
from the data (``eval.results_large.targets``): ratio >= 0.95 (0.9 for ``second-order``) in every scenario,
NRMSE within 1.1x the oracle's, not below PID beyond the interval, above the regression MLP where the study has
one. Nothing here is typed: every number comes from the files named in the table.
"""

from __future__ import annotations

import re
from pathlib import Path

from .results_large import NRMSE_TARGET, pid_rule, ratio_target, targets
from .study_report import require_test

__all__ = ["render_results_grid", "ratio_target"]

SCENARIOS = ("zero", "constant", "varying", "per-cell", "fast")


def _lead(cfg: dict) -> float:
    return float(cfg.get("setpoint_lead", 0.0) or 0.0)


def _unlike(doc: dict, reg: str) -> list[str]:
    """What the regression column ``reg`` was run or trained without (or with) unlike ``doc``'s DDPM column:
    ``"lead"`` (another ``--setpoint-lead``), ``"approach"`` (another ``--still-approach`` or ``--first-approach``),
    ``"opening"`` (another ``--opening``), ``"data"`` (other training files than the DDPM's, e.g. of another
    ``--noise`` / ``--noise-low``: the recipe hashes of the files the models record, or where either side's files
    are not so named its config's noise)."""
    cfg = doc["config"]
    other = ((doc.get("parts") or {}).get(reg) or {}).get("config", {})

    def approach(c):
        first = c.get("first_approach")
        return float(c.get("still_approach", 1.0)), None if first is None else float(first)

    def files(models):
        """The recipe hashes of the training files the models record (``eval study`` names each file by the hash of
        its data recipe; a ``--model`` study's config holds only CLI defaults), or None where a file is not so
        named (made elsewhere)."""
        names = [Path(str((m.get("data") or {}).get("path") or "")).name for m in models]
        return sorted(set(names)) if names and all(re.fullmatch(r"[0-9a-f]{10}\.h5", n) for n in names) else None

    mine, theirs = files(doc.get("models") or []), files(((doc.get("parts") or {}).get(reg) or {}).get("models") or [])
    same_files = (mine == theirs if mine and theirs else
                  (float(other.get("noise", 0.3)), other.get("noise_low")) == (float(cfg.get("noise", 0.3)),
                                                                               cfg.get("noise_low")))
    return ([k for k, same in (("lead", _lead(other) == _lead(cfg)),
                               ("approach", approach(other) == approach(cfg)),
                               ("opening", bool(other.get("opening")) == bool(cfg.get("opening"))),
                               ("data", same_files)) if not same])


def unlike_regressions(doc: dict) -> list[str]:
    """The regression columns of ``doc`` run with another setpoint lead or approach than its DDPM column, trained on
    files of another action noise, or declared with
    another ``--opening`` (not like for like)."""
    return [r for r in next(iter(doc["cells"].values())) if r.startswith("regression") and _unlike(doc, r)]


def _row(path: str, doc: dict) -> tuple[str, bool, dict, dict, list[str]]:
    """The table row of one study, whether it meets both targets, its DDPM ratio per scenario, its targets
    (``targets``) and its regression columns that are not like for like (``unlike_regressions``)."""
    require_test(doc, path)
    cfg, cells, proto = doc["config"], doc["cells"], doc["protocol"]
    name = cfg["name"]
    ratios = {sc: cells[sc][name]["ratio_to_oracle"] for sc in cells}
    miss = targets(doc)
    low = miss["ratio"]
    grids = sorted({m.get("grid") for m in doc.get("models", []) if m.get("grid") is not None})
    regs = [k for k in miss if k.startswith("regression")]
    unlike = unlike_regressions(doc)
    cpu = [m["train_cpu_seconds"] for m in doc.get("models", []) if isinstance(m.get("train_cpu_seconds"), (int, float))]
    cols = [cfg["topology"], f"`{cfg['family']}`", str(cfg["N"]), ", ".join(map(str, grids)) or "?",
            f"{proto['episodes']}", f"`{name}`"]
    cols += [f"{ratios[sc]:.2f}" if sc in ratios else "–" for sc in SCENARIOS]
    cols += [f"{len(ratios) - len(low)} of {len(ratios)}" + (f" (not {', '.join(low)})" if low else ""),
             f"{len(ratios) - len(miss['nrmse'])} of {len(ratios)}",
             (("met" if not miss["pid"] else f"not met ({', '.join(miss['pid'])})")
              + (" (paired)" if pid_rule(doc) == "paired" else "")) if "pid" in miss else "–",
             "; ".join(f"{len(ratios) - len(miss[r])} of {len(ratios)}" + ("†" if r in unlike else "")
                       for r in regs) or "–",
             f"{max(cpu) / 60:.1f}" if cpu else "–",
             f"`{path.rsplit('/', 1)[-1]}`"]
    return "| " + " | ".join(cols) + " |", not low and not miss["nrmse"], ratios, miss, unlike


def render_results_grid(docs: dict) -> str:
    """Markdown: one row per study of ``docs`` (path -> study JSON), in the given order, and a count."""
    head = ("| topology | family | N | trained at N | episodes per plant | DDPM | " + " | ".join(SCENARIOS)
            + " | ratio target met | NRMSE within 1.1× | not below PID | above regression MLP | train CPU-min | file |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    met, unlike, pid_rows, pid_miss, paired = 0, False, 0, [], 0
    low, gap = None, None  # (ratio, where) of the lowest DDPM ratio; (|DDPM - regression|, where) of the largest gap
    for path, doc in docs.items():
        row, ok, ratios, miss, unlike_here = _row(path, doc)
        lines.append(row)
        unlike = unlike or bool(unlike_here)
        met += ok
        cfg, cells = doc["config"], doc["cells"]
        where = lambda sc: f"{cfg['topology']} `{cfg['family']}` N = {cfg['N']}, {sc}"  # noqa: E731
        pid = miss.get("pid")
        if pid is not None:
            pid_rows += 1
            paired += pid_rule(doc) == "paired"
            pid_miss += [where(", ".join(pid))] if pid else []
        for sc, r in ratios.items():
            c = cells[sc]
            if low is None or r < low[0]:
                low = (r, where(sc))
            for reg in (k for k in c if k.startswith("regression") and k not in unlike_here):
                d = abs(r - c[reg]["ratio_to_oracle"])
                if gap is None or d > gap[0]:
                    gap = (d, where(sc))
    read = (f"Ratio to the one-step oracle's median band reward (test split, mean over training seeds). Targets: ≥ 0.95× "
            f"(`second-order`: ≥ 0.9×) in every scenario and NRMSE within {NRMSE_TARGET}× the oracle's: both met in "
            f"{met} of {len(docs)} rows. Lowest DDPM ratio: {low[0]:.2f} ({low[1]}).")
    if pid_rows:
        read += (f" Not below PID beyond the interval: met in {pid_rows - len(pid_miss)} of {pid_rows} rows"
                 + (f" (not: {'; '.join(pid_miss)})." if pid_miss else ".")
                 + (f" \"(paired)\": read on the paired 95% interval of DDPM / PID on the same plants and episodes "
                    f"({paired} of {pid_rows} rows); the other rows' files have no paired interval, and PID's median "
                    f"is read against the upper end of the DDPM's own interval." if paired else ""))
    if gap is not None:
        read += (f" Largest gap between the DDPM and a regression MLP compared like for like, either way: {gap[0]:.3f} "
                 f"of the oracle ({gap[1]}).")
    if unlike:
        kinds = {k for path, doc in docs.items() for r in unlike_regressions(doc) for k in _unlike(doc, r)}
        what = " or ".join(t for k, t in (("lead", "the setpoint lead (`--setpoint-lead`)"),
                                          ("approach", "the approach factors (`--still-approach`, `--first-approach`)"),
                                          ("opening", "the training windows of the episodes' opening (`--opening`)"),
                                          ("data", "their training files (e.g. another `--noise`, `--noise-low`)"))
                           if k in kinds)
        read += (f" †: the DDPM column and the regression MLP beside it differ in {what}, so that comparison is not "
                 "like for like.")
    return "\n".join(lines) + "\n\n" + read + (" Episodes per plant below 16 are below the protocol (each N = 32 "
                                               "episode has 1024 cells).")
