"""README blocks of issue 12's experiments, rendered from their committed JSON (``scripts/issue12.py``).

    from eval.render_issue12 import render_issue12
    print(render_issue12(json.load(open("data/results/issue12_large_test.json"))))

One block per experiment JSON: a markdown table (rows: scenarios; columns: controllers; cells: median band
reward and, in brackets, its ratio to the one-step oracle on the same episodes), a line that says what the
numbers are (split, plants x episodes, seeds) and readings computed from the data.
"""

from __future__ import annotations

__all__ = ["render_issue12", "render_issue12_full_mode"]


def _f(v) -> str:
    return "nan" if v is None or v != v else f"{v:.3f}"


def render_issue12(data: dict) -> str:
    """Markdown of one ``scripts/issue12.py`` result (its JSON as a dict)."""
    res = data["results"]
    scen = list(res)
    ctls = list(res[scen[0]])
    lines = [f"| scenario | " + " | ".join(ctls) + " |", "|---|" + "---|" * len(ctls)]
    for s in scen:
        cells = [f"{_f(res[s][c]['median_band_reward'])} ({res[s][c]['ratio_to_oracle']:.2f})" for c in ctls]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    models = data.get("models", {})
    desc = "; ".join(f"`{k}`: {_describe(v)}" for k, v in models.items())
    lines += ["", f"{data['topology']} `{data['family']}`, N = {data['N']}, {data['split']} split (plant and "
                  f"episode seed {data['plant_seed']}), {data['plants']} plant(s) x {data['episodes_per_plant']} "
                  f"episodes, T = {data['T']}, one training seed. {desc}."]
    learned = [c for c in ctls if c in models]
    for c in learned:
        for ref in ("pid", "zero"):
            if ref in ctls:
                above = sum(res[s][c]["median_band_reward"] >= res[s][ref]["median_band_reward"] - 0.005 for s in scen)
                lines.append(f"- `{c}` at or above {ref} (within 0.005) in {above} of {len(scen)} scenarios; "
                             f"ratio to the oracle {min(res[s][c]['ratio_to_oracle'] for s in scen):.2f}-"
                             f"{max(res[s][c]['ratio_to_oracle'] for s in scen):.2f}.")
                break
    return "\n".join(lines)


def _describe(m: dict) -> str:
    model = m.get("model", {})
    cfg = model.get("config", {})
    kind = model.get("arch", {}).get("network", "") + " regression" if model.get("kind") == "regression" else (
        f"DDPM {model.get('mode', '')}")
    trained = f"trained at N = {model.get('grid')}, {model.get('step', cfg.get('steps'))} steps"
    if model.get("mode") == "noisy-target":
        trained += f", clean share {model.get('noisy_target_clean_share', cfg.get('noisy_target_clean_share', 0.0))}"
    if model.get("history"):
        trained += f", history {model['history']}"
    opts = m.get("options", {})
    how = ", tiled" if opts.get("tiling") else (", whole grid" if "grid" in opts else "")
    if opts.get("samples"):
        how += f", median of {opts['samples']}"
    return f"{kind} ({trained}{how})"


def render_issue12_full_mode(data: dict) -> str:
    """Markdown of ``scripts/issue12_full_mode.py``'s JSON: offline recovery of ``a`` by model and resampling."""
    lines = ["| model (training steps) | conditioning | RePaint resample | corr(â, a) | precision@5% | sign |",
             "|---|---|---|---|---|---|"]
    for r in data["rows"]:
        lines.append(f"| {r['model']} ({r['step']}) | {r['conditioning']} | {r['resample']} | {r['corr']:.3f} | "
                     f"{r['precision5']:.3f} | {r['sign']:.3f} |")
    snr = data["ddim_steps"]
    low = sum(d["snr_known"] < 1 for d in snr)
    lines += ["", f"{data['windows']} held-out windows, DDIM-10. The replaced known channels have signal-to-noise "
                  f"ratio ᾱ/(1 − ᾱ) below 1 in {low} of the {len(snr)} DDIM steps (t = "
                  + ", ".join(str(d["t"]) for d in snr if d["snr_known"] < 1) + ")."]
    return "\n".join(lines)
