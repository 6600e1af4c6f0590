"""README block of a study whose models were trained on a smaller grid (issue 12, "train small, control large").

``render_results_large(doc)`` is ``eval.study.render_results`` (tables and readings) plus the lines a user of the
headline needs at another size: the grid the models were trained on and how they control this one (whole grid or
tiled), and issue 12's targets read from the data (>= 0.95x the oracle and NRMSE within 1.1x in every scenario;
not below PID beyond the interval; above the regression baseline); and, for a distilled student column
``<teacher>-student...`` beside its teacher's, issue 13's "within 2% of the teacher in every scenario".
"""

from __future__ import annotations

from datagen.errors import InputError

from .info_limit import BASELINE
from .study_report import render_results

__all__ = ["render_results_large", "render_results_mimo", "targets", "pid_rule", "mimo_targets"]

RATIO_TARGET = 0.95
"""Issue 12: band reward >= 0.95x the oracle's (``gain``, ``first-order``; ``second-order``: see ``ratio_target``)."""
NRMSE_TARGET = 1.1
"""Issue 12: NRMSE within 1.1x the oracle's."""

_PID_RULE = {"paired": "paired DDPM / PID interval",
             "unpaired": "DDPM's own, unpaired interval"}
"""What "not below PID beyond the interval" compares, by ``pid_rule``."""


def ratio_target(family: str) -> float:
    """Issue 12: >= 0.95x the oracle for ``gain`` and ``first-order``, >= 0.9x for ``second-order``."""
    return 0.9 if family == "second-order" else RATIO_TARGET


def pid_rule(doc: dict, name: str | None = None) -> str:
    """How "not below PID beyond the interval" is read for the ``name`` column.

    ``"paired"`` where every scenario's entry has ``vs_pid`` (studies since it existed): below PID when the
    paired 95% interval of DDPM / PID on the same plants and episodes lies wholly below 1. ``"unpaired"`` for
    older files: below PID when PID's median band reward is above the upper end of the DDPM's own interval over
    plants x seeds, which also holds the spread between plants and so is the more lenient reading.
    """
    name = name or doc["config"]["name"]
    return "paired" if all("vs_pid" in c.get(name, {}) for c in doc["cells"].values()) else "unpaired"


def targets(doc: dict, name: str | None = None) -> dict:
    """Issue 12's targets for the ``name`` column (default the study's DDPM): per target, the scenarios missing it."""
    cells = doc["cells"]
    name = name or doc["config"]["name"]
    scen = list(cells)
    d = {sc: cells[sc][name] for sc in scen}
    out = {
        "ratio": [sc for sc in scen if d[sc]["ratio_to_oracle"] < ratio_target(doc["config"].get("family", ""))],
        "nrmse": [sc for sc in scen if d[sc]["nrmse_ratio"] > NRMSE_TARGET],
    }
    if all("pid" in cells[sc] for sc in scen):  # below PID beyond the interval (see ``pid_rule``)
        if pid_rule(doc, name) == "paired":
            out["pid"] = [sc for sc in scen if d[sc]["vs_pid"]["ratio_ci"][1] < 1.0]
        else:
            out["pid"] = [sc for sc in scen if cells[sc]["pid"]["median_band_reward"] > d[sc]["ci"][1]]
    regs = [c for c in cells[scen[0]] if c.startswith("regression")]
    for r in regs:
        out[r] = [sc for sc in scen if d[sc]["median_band_reward"] <= cells[sc][r]["median_band_reward"]]
    return out


def render_results_large(doc: dict) -> str:
    """``render_results`` of ``doc`` with the models' training grid, the tiling and the issue's targets (met / not)."""
    text = render_results(doc)
    cfg, cells = doc["config"], doc["cells"]
    grids = sorted({m.get("grid") for m in doc.get("models", []) if m.get("grid") is not None})
    how = "as tiles of the trained size" if cfg.get("tiling") else "whole grid, fully convolutionally"
    lines = [""]
    if grids and grids != [cfg["N"]]:
        lines.append(f"Size: the models were trained on N = {', '.join(map(str, grids))} and control N = {cfg['N']} "
                     f"({how}); PID and LQR are tuned on N = {cfg['N']} training plants.")
    cpu = [m["train_cpu_seconds"] for m in doc.get("models", []) if isinstance(m.get("train_cpu_seconds"), (int, float))]
    if cpu:
        steps = sorted({m.get("step") for m in doc["models"] if m.get("step") is not None})
        lines.append(f"Training: {', '.join(map(str, steps))} steps per model, {max(cpu) / 60:.1f} CPU-minutes at most "
                     f"({len(cpu)} model(s), from each run's metrics.jsonl; issue 12's budget: 30 per model).")
    miss = targets(doc)
    n = len(cells)
    say = lambda k: "met" if not miss[k] else f"not met ({', '.join(miss[k])})"  # noqa: E731
    lines.append(f"Issue 12 targets for `{cfg['name']}`: ≥ {ratio_target(cfg.get('family', ''))}× the oracle in every scenario: "
                 f"{say('ratio')}, {n - len(miss['ratio'])} of {n}; NRMSE within {NRMSE_TARGET}× the oracle's: "
                 f"{say('nrmse')}, {n - len(miss['nrmse'])} of {n}"
                 + (f"; not below PID beyond the {_PID_RULE[pid_rule(doc)]}: {say('pid')}" if "pid" in miss else "")
                 + "".join(f"; above `{r}`: {say(r)}, {n - len(miss[r])} of {n}" for r in miss if r.startswith("regression"))
                 + ".")
    if "pid" in miss and pid_rule(doc) == "paired":
        lines.append(f"`{cfg['name']}` / PID on the same plants and episodes (mean over training seeds of the median band "
                     "reward over PID's, paired 95% interval; \"below\" where it lies wholly below 1): " + "; ".join(
                         f"{sc} {v['ratio']:.4f} [{v['ratio_ci'][0]:.4f}, {v['ratio_ci'][1]:.4f}]"
                         + (" below" if v["ratio_ci"][1] < 1.0 else "")
                         for sc, v in ((sc, cells[sc][cfg["name"]]["vs_pid"]) for sc in cells)) + ".")
    for student, teacher, r, within in student_gaps(doc):
        lines.append(f"Issue 13 target for `{student}` (one network pass per action) against its teacher `{teacher}`: "
                     f"band reward ratio {min(r):.3f}–{max(r):.3f}, within {STUDENT_GAP:.0%} in {len(within)} of {n} "
                     f"scenarios ({'met' if len(within) == n else 'not met'}).")
    return text + "\n".join(lines) + "\n"


STUDENT_GAP = 0.02
"""Issue 13: the student's closed-loop band reward within 2% of its teacher's in every scenario."""


def students(doc: dict) -> list[tuple[str, str]]:
    """``(student, teacher)`` column pairs: a column ``<teacher>-student...`` beside its teacher's, the column
    ``<teacher>-k5`` (the teacher as distillation labels: median of 5 samples) when there is one, else ``<teacher>``."""
    cols = list(doc["cells"][next(iter(doc["cells"]))])
    out = []
    for c in cols:
        base = c.split("-student")[0] if "-student" in c else None
        teacher = next((t for t in (f"{base}-k5", base) if base and t in cols), None)
        if teacher:
            out.append((c, teacher))
    return out


def student_gaps(doc: dict) -> list[tuple[str, str, list[float], list[str]]]:
    """Per :func:`students` pair: ``(student, teacher, ratio per scenario, scenarios within STUDENT_GAP)``, the
    ratio being the student's band reward ratio to the oracle over the teacher's."""
    cells = doc["cells"]
    out = []
    for student, teacher in students(doc):
        r = [cells[sc][student]["ratio_to_oracle"] / cells[sc][teacher]["ratio_to_oracle"] for sc in cells]
        out.append((student, teacher, r, [sc for sc, v in zip(cells, r) if v >= 1 - STUDENT_GAP]))
    return out


def render_fastdiag(data: dict) -> str:
    """``eval.render_issue12.render_issue12`` of the data-coverage diagnosis, with its readings from the data.

    Columns ``teacher-varying`` / ``teacher-fast`` (the headline data and the wider ``fast``-scenario data) and
    ``mlp-varying`` (the regression baseline on the headline data): per scenario, how much the wider data moves
    the teacher's ratio to the oracle, and where the regression MLP beats both teachers.
    """
    from .render_issue12 import render_issue12

    res = data["results"]
    scen = list(res)
    r = lambda sc, c: res[sc][c]["ratio_to_oracle"]  # noqa: E731
    gain = {sc: r(sc, "teacher-fast") - r(sc, "teacher-varying") for sc in scen}
    up = [f"{sc} {gain[sc]:+.2f}" for sc in scen if gain[sc] > 0.02]
    down = [f"{sc} {gain[sc]:+.2f}" for sc in scen if gain[sc] < -0.02]
    same = [sc for sc in scen if abs(gain[sc]) <= 0.02]
    lines = [render_issue12(data), "",
             "Reading (ratio to the oracle, wider `fast` data minus headline data, teacher): "
             f"better in {', '.join(up) or 'none'}; worse in {', '.join(down) or 'none'}; within 0.02 in "
             f"{', '.join(same) or 'none'}."]
    if "mlp-varying" in res[scen[0]]:
        beats = [f"{sc} ({r(sc, 'mlp-varying'):.2f} vs {max(r(sc, 'teacher-varying'), r(sc, 'teacher-fast')):.2f})"
                 for sc in scen if r(sc, "mlp-varying") > max(r(sc, "teacher-varying"), r(sc, "teacher-fast")) + 0.02]
        lines.append(f"- the regression MLP on the headline data beats both teachers in {len(beats)} of {len(scen)} "
                     f"scenarios{': ' + ', '.join(beats) if beats else ''}.")
    return "\n".join(lines)


LIMIT = BASELINE
"""Column of ``eval.info_limit.FiveChannelLimit``: the plant-blind, memoryless five-channel limit of ``mimo`` grids."""


def mimo_targets(doc: dict, name: str | None = None) -> dict:
    """Issue 12's ``mimo`` target for the ``name`` column: per reading, the scenarios missing it.

    ``zero``: the DDPM's median band reward below the zero action's (point estimates); ``zero_beyond``: the zero
    action above the upper end of the DDPM's interval (below it beyond the interval).
    """
    cells = doc["cells"]
    name = name or doc["config"]["name"]
    d = {sc: cells[sc][name] for sc in cells}
    z = {sc: cells[sc]["zero"]["median_band_reward"] for sc in cells}
    return {"zero": [sc for sc in cells if d[sc]["median_band_reward"] < z[sc]],
            "zero_beyond": [sc for sc in cells if z[sc] > d[sc]["ci"][1]]}


def render_results_mimo(doc: dict) -> str:
    """``render_results`` of a ``mimo`` study with the information limit beside the oracle and issue 12's mimo target
    (a DDPM at least as good as the zero action), read from the data."""
    cells, cfg = doc["cells"], doc["config"]
    first = next(iter(cells.values()))
    if cfg.get("topology") != "mimo" or LIMIT not in first or "zero" not in first:
        raise InputError("a mimo results block needs a mimo study with the zero and five-channel-limit columns")
    text = render_results(doc)
    name, n = cfg["name"], len(cells)
    lim = [cells[sc][LIMIT]["ratio_to_oracle"] for sc in cells]
    of_lim = [cells[sc][name]["median_band_reward"] / cells[sc][LIMIT]["median_band_reward"] for sc in cells]
    gap = max(cells, key=lambda sc: cells[sc]["oracle"]["median_band_reward"] - cells[sc][LIMIT]["median_band_reward"])
    miss = mimo_targets(doc)
    say = lambda k: "met" if not miss[k] else f"not met ({', '.join(miss[k])})"  # noqa: E731
    lines = ["",
             f"Information limit (`{LIMIT}`, `eval.info_limit`: the best plant-blind one-step action a controller can "
             f"take from the five channels alone, a multiple of the last action): {min(lim):.2f}–{max(lim):.2f} of the "
             f"oracle, the widest gap in `{gap}`. The oracle and LQR know the plant; a memoryless controller that did not "
             f"see it cannot close that gap from the five channels (the derivation is in `eval.info_limit`). "
             f"`{name}` reaches {min(of_lim):.2f}–{max(of_lim):.2f} of the limit.",
             f"Issue 12 mimo target for `{name}`: at least the zero action: {say('zero')}, {n - len(miss['zero'])} of "
             f"{n} scenarios; not below it beyond the interval: {say('zero_beyond')}, "
             f"{n - len(miss['zero_beyond'])} of {n}."]
    return text + "\n".join(lines) + "\n"
