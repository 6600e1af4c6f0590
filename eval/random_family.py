"""README table of issue 18's measurement (``scripts/random_family.py`` -> ``data/results/random_family.json``).

    from eval.random_family import render_random_family
    print(render_random_family(json.load(open("data/results/random_family.json"))))

A pure function of the committed JSON: a markdown table (rows = controllers, columns = scenarios; cell = mean
over training seeds of the median band reward, in brackets the ratio to the one-step oracle with its 95%
bootstrap interval) and one-line readings computed from the numbers.
"""

from __future__ import annotations

__all__ = ["render_random_family"]

_DDPM = "ddpm (no plant knowledge)"


def _cell(v: dict) -> str:
    lo, hi = v["ratio_ci95"]
    return f"{v['mean']:.3f} ({v['ratio']:.2f} [{lo:.2f}, {hi:.2f}])"


def render_random_family(data: dict) -> str:
    """Markdown table and readings of ``data`` (the JSON ``scripts/random_family.py`` writes)."""
    scen = data["scenarios"]
    names = list(next(iter(scen.values())))
    cols = list(scen)
    prot = data["protocol"]
    lines = [f"| controller | {' | '.join(cols)} |", "|---|" + "---|" * len(cols)]
    for n in names:
        lines.append(f"| {n} | " + " | ".join(_cell(scen[c][n]) for c in cols) + " |")
    pid = next((n for n in names if n.startswith("pid")), None)
    rls = next((n for n in names if n.startswith("rls")), None)
    reads = []
    if _DDPM in names:
        hit = [c for c in cols if scen[c][_DDPM]["ratio"] >= 0.9]
        reads.append(f"DDPM >= 0.9x oracle in {len(hit)} of {len(cols)} scenarios"
                     + (f" ({', '.join(hit)})" if hit else "") + ".")
        if pid:
            above = [c for c in cols if scen[c][_DDPM]["mean"] >= scen[c][pid]["mean"]]
            below = [c for c in cols if c not in above]
            overlap = [c for c in below if scen[c][_DDPM]["ratio_ci95"][1] >= scen[c][pid]["ratio_ci95"][0]]
            reads.append(f"DDPM at least as good as PID given the sign in {len(above)} of {len(cols)} scenarios"
                         + (f"; below it in {', '.join(below)}, with overlapping 95% intervals in "
                            f"{len(overlap)} of {len(below)}" if below else "") + ".")
        if rls:
            above = [c for c in cols if scen[c][_DDPM]["mean"] >= scen[c][rls]["mean"]]
            reads.append(f"DDPM at least as good as the model-free RLS baseline in {len(above)} of {len(cols)}.")
    if _DDPM in names and pid:
        target = [c for c in ("zero", "constant", "varying") if c in cols]
        ok = len(target) == 3 and prot["split"] == "test" and all(
            scen[c][_DDPM]["ratio"] >= 0.9 and scen[c][_DDPM]["mean"] >= scen[c][pid]["mean"] for c in target)
        line = (f"Issue 18's target (>= 0.9x oracle and >= PID in zero, constant and varying, test split): "
                f"{'met' if ok else 'not met'}")
        paired = [data.get("paired", {}).get(c, {}).get(pid) for c in target]
        if not ok and len(target) == 3 and prot["split"] == "test" and all(paired):
            # the grid's rule (issue 12): below PID only where the paired interval of DDPM / PID lies wholly below 1
            ok_paired = all(scen[c][_DDPM]["ratio"] >= 0.9 and v["ratio_ci95"][1] >= 1 for c, v in zip(target, paired))
            line += (" by the medians; by the grid's rule (not below PID beyond the paired 95% interval of DDPM / "
                     f"PID), {'met' if ok_paired else 'not met'}")
        reads.append(line + ".")
    for c in cols:
        for ref, v in data.get("paired", {}).get(c, {}).items():
            if ref == pid and _DDPM in names and scen[c][_DDPM]["mean"] < scen[c][pid]["mean"]:
                lo, hi = v["ratio_ci95"]
                reads.append(f"On the same episodes in {c}, DDPM / PID = {v['ratio']:.3f} [{lo:.3f}, {hi:.3f}] "
                             "(paired 95% interval), "
                             + ("which includes 1." if lo <= 1 <= hi else f"entirely {'below' if hi < 1 else 'above'} 1."))
    norm = data.get("setting", {}).get("normalisation", {}).get("norm", "none")
    est = data.get("setting", {}).get("normalisation", {}).get("estimator", "GainEstimator()")
    est = "GainEstimator" if est == "eval.adaptive.GainEstimator()" else est.replace("eval.adaptive.", "")
    split = prot["split"] if prot["split"] == "test" else f"{prot['split'].upper()} (not test)"
    setting = (f"{split} split (plant seed {prot['plant_seed']}, episode seed {prot['episode_seed']}), "
               f"{prot['plants']} plants x {prot['episodes']} episodes, T = {prot['T']}, "
               f"{prot['training_seeds']} DDPM training seeds; per-cell normalisation: "
               + {"none": "none (raw windows, probe).",
                  "true": f"training windows in true-DC-gain units, control through {est} (plant-blind).",
                  "estimator": f"{est} units in training and control (plant-blind)."}.get(norm, norm + "."))
    short = [s for s in prot.get("not_met", []) if "plants x" in s or "training seed" in s]
    if short:
        setting += " Below the protocol: " + "; ".join(short) + "."
    return "\n".join(lines) + "\n\n" + setting + " " + " ".join(reads) + "\n"


def _chosen_mean(rows: list[dict], chosen: str, best: dict) -> str:
    """Where the chosen variant is not the best line's, both mean ratios to four places (else nothing)."""
    mean = lambda r: sum(r["ratio_to_oracle"].values()) / len(r["ratio_to_oracle"])  # noqa: E731
    row = next((r for r in rows if r["variant"] == chosen), None)
    if row is None or row is best:
        return ""
    return f" (mean ratio {mean(row):.4f}, against {mean(best):.4f} for {best['variant']})"


def render_random_family_validation(data: dict) -> str:
    """Markdown table of the validation sweep (``data/results/random_family_validation.json``): variant, what
    it is, episodes, and the ratio to the oracle per scenario; one line naming the best plant-blind variant."""
    rows = data["rows"]
    cols = list(rows[0]["ratio_to_oracle"])
    lines = [f"| variant | what | size | {' | '.join(cols)} |", "|---|---|---|" + "---|" * len(cols)]
    for r in rows:
        lines.append(f"| {r['variant']} | {r['what']} | {r['size']} | "
                     + " | ".join(f"{r['ratio_to_oracle'][c]:.2f}" for c in cols) + " |")
    blind = [r for r in rows if "TRUE" not in r["what"] and not r["variant"].startswith("rls")]
    best = max(blind, key=lambda r: sum(r["ratio_to_oracle"].values()))
    hit = [c for c in cols if best["ratio_to_oracle"][c] >= 0.9]
    sp = data["split"]
    return ("\n".join(lines) + f"\n\n{sp['name']} split (plant seed {sp['plant_seed']}, episode seed "
            f"{sp['episode_seed']}), one training seed: not test results. Best plant-blind DDPM variant: "
            f"{best['variant']} (mean ratio {sum(best['ratio_to_oracle'].values()) / len(cols):.2f}), >= 0.9x "
            f"the oracle in {len(hit)} of {len(cols)} scenarios."
            + (f" Chosen: {data['chosen']['variant']}{_chosen_mean(rows, data['chosen']['variant'], best)} "
               f"({data['chosen']['why']})." if data.get("chosen") else "")
            + "\n")
