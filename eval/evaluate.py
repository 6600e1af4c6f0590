"""``python -m eval report``: evaluate trained models offline and in closed loop, write the report.

    python -m eval report --model runs/fixed --model runs/full --data data/heldout.h5 --out reports/x

For each model: the three offline generation methods on held-out windows of ``--data`` (``eval.offline``).
Then, closed loop, on fresh plants of the data's topology and family that no model or baseline saw
(``eval.closedloop.heldout_plants``, the data file's dt, coupling and block): every model as a
``DiffusionController`` beside every baseline (PID and LQR tuned on training plants), in the three setpoint
scenarios, each score also as a ratio to the one-step oracle on the same episodes. ``--generalisation``
adds the same comparison on every topology. Everything shown lands in ``metrics.json``.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path

import h5py
import numpy as np

from datagen.outputs import check_output_parent, claim_output
from datagen.errors import InputError
from datagen.provenance import provenance

from . import figures
from .progress import callback, controller_weight, stage_bar
from .report import write_report

__all__ = ["ReportConfig", "add_report_arguments", "build_report", "evaluate", "headline", "training_overlap"]


@dataclass(frozen=True)
class ReportConfig:
    """What ``eval report`` evaluates and how."""

    models: tuple[str, ...]
    """Run directories (``python -m diffusion train --out``)."""
    data: str
    """Held-out dataset (schema 1 or 2): its windows for offline scores; its topology, family, dt for the plants."""
    out: str = "reports/x"
    """Folder for report.html and metrics.json."""
    episodes: int = 16
    """Closed-loop episodes per plant and scenario."""
    T: int = 50
    """Steps per closed-loop episode."""
    plants: int = 2
    """Fresh held-out plants for closed loop."""
    scenarios: tuple[str, ...] = ("zero", "constant", "varying")
    """Setpoint scenarios (DESIGN §6)."""
    sampler: str = "ddim"
    """Sampler of the DDPM controllers and the offline generation."""
    steps: int | None = 10
    """Denoising steps (None: DDIM 10, DDPM full schedule)."""
    samples: int = 1
    """Samples per control step (median); DESIGN §8."""
    governor: bool = False
    """Reference governor on the DDPM controllers' requested setpoint (DESIGN §8)."""
    setpoint_lead: float = 0.0
    """``eval.baselines.SetpointLead`` around the DDPM controllers: they are asked for ``sp + lead (sp - previous
    sp)`` (0: off; in [0, 2]); the baselines are not wrapped."""
    still_approach: float = 1.0
    """Where a cell's setpoint is still (and at an episode's first call) the DDPM controllers are asked for
    ``s + still_approach (sp - s)`` (``SetpointLead(approach=...)``; in (0, 1]; 1: the setpoint itself)."""
    first_approach: float | None = None
    """At an episode's first call the DDPM controllers are asked for ``s + first_approach (sp - s)`` (in (0, 2];
    ``SetpointLead(first_approach=...)``); None: ``still_approach`` applies there too."""
    offline_windows: int = 256
    """Held-out windows for the offline methods (0: skip offline evaluation)."""
    generalisation: bool = False
    """Also run the closed-loop comparison on every topology (claim i)."""
    baselines: tuple[str, ...] = ("zero", "random", "bang-bang", "pid", "lqr")
    """Baselines beside the oracle."""
    seed: int = 0
    """Seed of plants, episodes, sampling."""
    allow_train_data: bool = False
    """Evaluate even when ``data`` or the closed-loop plants are a model's training plants (the report says so)."""
    progress: bool = True
    """Show a progress bar with an ETA per stage (offline, closed loop, generalisation) on stderr."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "ReportConfig":
        models = tuple(m for spec in args.model for m in spec.split(",") if m)
        return cls(models=models, data=args.data, out=args.out, episodes=args.episodes, T=args.T, plants=args.plants,
                   scenarios=tuple(args.scenarios.split(",")), sampler=args.sampler, steps=args.steps,
                   samples=args.samples, governor=args.governor,
                   setpoint_lead=getattr(args, "setpoint_lead", 0.0),
                   still_approach=getattr(args, "still_approach", 1.0),
                   first_approach=getattr(args, "first_approach", None), offline_windows=args.offline_windows,
                   generalisation=args.generalisation, seed=args.seed,
                   allow_train_data=getattr(args, "allow_train_data", False),
                   progress=not getattr(args, "no_progress", False))


def add_report_arguments(p: argparse.ArgumentParser) -> None:
    """The ``eval report`` options, one per ``ReportConfig`` field."""
    d = {k: f.default for k, f in ReportConfig.__dataclass_fields__.items()}
    p.add_argument("--model", action="append", required=True, help="run directory (repeat, or comma-separate)")
    p.add_argument("--data", required=True, help="held-out dataset (HDF5, schema 1 or 2): offline windows; plant family")
    p.add_argument("--out", default=d["out"], help=f"report folder (default {d['out']})")
    p.add_argument("--episodes", type=int, default=d["episodes"], help="closed-loop episodes per plant and scenario")
    p.add_argument("--T", type=int, default=d["T"], help="steps per closed-loop episode")
    p.add_argument("--plants", type=int, default=d["plants"], help="fresh held-out plants in closed loop")
    p.add_argument("--scenarios", default="zero,constant,varying", help="setpoint scenarios, comma-separated")
    p.add_argument("--sampler", default="ddim", choices=("ddim", "ddpm"), help="sampler of the DDPM controllers")
    p.add_argument("--steps", type=int, default=d["steps"], help="denoising steps (default 10)")
    p.add_argument("--samples", type=int, default=d["samples"], help="samples per control step (median)")
    p.add_argument("--governor", action="store_true", help="reference governor: request at most a step_p95 step toward the setpoint")
    p.add_argument("--setpoint-lead", type=float, default=0.0,
                   help="ask the DDPM controllers for sp + LEAD (sp - previous sp), LEAD in [0, 2] (0: off)")
    p.add_argument("--still-approach", type=float, default=d["still_approach"],
                   help="where a cell's setpoint is still (and at the first call) ask the DDPM controllers for "
                        "s + K (sp - s), K in (0, 1] (default 1: the setpoint)")
    p.add_argument("--first-approach", type=float, default=d["first_approach"],
                   help="at an episode's first call ask the DDPM controllers for s + K (sp - s), K in (0, 2] "
                        "(default: --still-approach applies there too)")
    p.add_argument("--offline-windows", type=int, default=d["offline_windows"],
                   help="held-out windows for the offline methods (0: skip)")
    p.add_argument("--generalisation", action="store_true", help="also run closed loop on every topology")
    p.add_argument("--seed", type=int, default=0, help="seed of plants, episodes and sampling")
    p.add_argument("--allow-train-data", action="store_true",
                   help="evaluate even on a model's training plants (the report then says so)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars (one per stage, with an ETA)")


def _data_info(path: str) -> dict:
    """Topology, family, N and plant settings of a dataset file (InputError when unreadable)."""
    from diffusion.data import check_file

    info = check_file(path)
    with h5py.File(path, "r") as f:
        attrs = dict(f.attrs)
    try:
        cfg = json.loads(attrs.get("config", "{}"))
    except (TypeError, ValueError):
        raise InputError(f"{path}: the 'config' attribute is not JSON; not a dataset from `python -m datagen`") from None
    if not isinstance(cfg, dict):
        raise InputError(f"{path}: the 'config' attribute is not a JSON object; not a dataset from `python -m datagen`")
    missing = [k for k in ("topology", "family", "N") if k not in attrs]
    if missing:
        raise InputError(f"{path}: no {missing[0]!r} attribute; the report needs a dataset from `python -m datagen`")

    def number(key, value, kind):
        try:
            v = kind(value)
        except (TypeError, ValueError):
            v = None
        if v is None or isinstance(value, (str, bytes, bool)) or not np.isfinite(v):
            raise InputError(f"{path}: attribute {key}={value!r} is not a {'number' if kind is float else 'whole number'}")
        return v

    dt = number("dt", attrs.get("dt", cfg.get("dt", 0.1)), float)
    if not 0 < dt <= 100:
        raise InputError(f"{path}: attribute dt={dt} must be in (0, 100] seconds")
    plant_kwargs = {"dt": dt}
    for key, arg in (("coupling", "coupling"), ("boundary", "boundary"), ("subsystem_block", "block")):
        if cfg.get(key) is not None:
            plant_kwargs[arg] = cfg[key]
    if "coupling" in plant_kwargs:
        plant_kwargs["coupling"] = number("config.coupling", plant_kwargs["coupling"], float)
    if "block" in plant_kwargs:
        plant_kwargs["block"] = number("config.subsystem_block", plant_kwargs["block"], int)
    if attrs.get("family") == "random":  # the random family's options (datagen.random_cells), as generated
        plant_kwargs["cell_options"] = {k: cfg[k] for k in ("max_order", "gain_range", "sign", "feedthrough")
                                        if k in cfg}
    N = number("N", attrs["N"], int)
    if N != info.grid:
        raise InputError(f"{path}: attribute N={N} but the arrays say {info.grid}")
    return {"topology": str(attrs["topology"]), "family": str(attrs["family"]), "N": N,
            "plant_kwargs": plant_kwargs, "seed": number("seed", attrs.get("seed", -1), int)}


def training_overlap(data: str, run_config: dict, plants=()) -> list[str]:
    """What of ``data`` (a dataset file) and ``plants`` (closed-loop plants) a model trained on; [] when nothing.

    Uses the plant hashes run.json records (``datagen.fingerprint``). A data file without a ``plants/`` group
    counts as the training file when its generation seed, topology, family and grid equal the training file's.
    """
    from datagen.fingerprint import dataset_fingerprint, overlap_plants

    trained = run_config.get("data") or {}
    hashes = trained.get("plant_hashes") or []
    fp = dataset_fingerprint(data, against=hashes)
    found = []
    if hashes and fp["plant_hashes"]:
        hit = fp["overlap"]
        if hit:
            found.append(f"{data} holds {len(hit)} of its training plants")
    elif trained.get("generation_seed") is not None and not fp["plant_hashes"]:
        same = (fp["seed"], fp["topology"], fp["family"], fp["N"]) == (
            trained.get("generation_seed"), trained.get("topology"), trained.get("family"), trained.get("grid"))
        if same:
            found.append(f"{data} has its training file's seed, topology, family and grid")
    if hashes and plants:
        hit = overlap_plants(plants, hashes)
        if hit:
            found.append(f"closed-loop plants {hit} are training plants")
    if trained.get("path") and os.path.exists(trained["path"]) and os.path.samefile(trained["path"], data):
        found.append(f"{data} is its training file")
    return found


def _held_out_check(cfg: ReportConfig, runs: dict, plants) -> dict:
    """InputError when evaluation data or plants are a model's training plants, unless ``allow_train_data``."""
    problems = {m: training_overlap(cfg.data, run.config, plants) for m, run in runs.items()}
    problems = {m: p for m, p in problems.items() if p}
    if problems and not cfg.allow_train_data:
        m, p = next(iter(problems.items()))
        raise InputError(f"not held out: model {m} trained on these plants ({p[0]}); evaluate on other data "
                         f"or pass --allow-train-data")
    return {"allow_train_data": cfg.allow_train_data, "overlap": problems}


def _loss_curve(run_dir: Path) -> dict:
    curve = {"step": [], "train_loss": [], "val_loss": []}
    path = run_dir / "metrics.jsonl"
    if path.is_file():
        for i, line in enumerate(path.read_text().splitlines()):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                if not isinstance(rec, dict) or not isinstance(rec.get("step"), int):
                    raise ValueError("no integer 'step'")
            except ValueError as exc:
                raise InputError(f"{path}: line {i + 1} is not a metrics record ({exc}); fix or delete that line") from None
            curve["step"].append(rec["step"])
            curve["train_loss"].append(rec.get("train_loss"))
            curve["val_loss"].append(rec.get("val_loss"))
    return curve


def _model_names(runs: dict) -> dict[str, str]:
    """``ddpm-<mode>`` per model (run dir -> loaded run), or the run folder's name where modes repeat."""
    modes = {m: run.mode for m, run in runs.items()}
    counts = {v: list(modes.values()).count(v) for v in modes.values()}
    return {m: f"ddpm-{modes[m]}" if counts[modes[m]] == 1 else f"ddpm-{Path(m).name}" for m in runs}


def _controllers(cfg: ReportConfig, runs: dict, names: dict[str, str]) -> dict:
    from diffusion import DiffusionController

    from .baselines import SetpointLead

    ctls = {names[m]: DiffusionController(run, sampler=cfg.sampler, steps=cfg.steps, samples=cfg.samples,
                                          seed=cfg.seed, governor=cfg.governor)
            for m, run in runs.items()}
    return {k: SetpointLead.around(c, cfg.setpoint_lead, cfg.still_approach, cfg.first_approach)
            for k, c in ctls.items()}


def evaluate(cfg: ReportConfig, progress=None) -> tuple[dict, dict]:
    """Run every evaluation of ``cfg``; returns ``(metrics, figures)`` (JSON-ready dict, name -> PNG bytes).

    ``cfg.progress`` shows one bar per stage with an ETA (``eval.progress``); ``progress``, if given, is also
    called with a one-line message after each step (the demo prints them).
    """
    from .closedloop import ClosedLoopConfig, heldout_plants
    from .compare import compare
    from .tables import TOPOLOGIES, baseline_controllers, run_generalisation

    if not cfg.models:
        raise InputError("give at least one --model")
    ClosedLoopConfig(scenarios=cfg.scenarios, episodes=cfg.episodes, T=cfg.T, seed=cfg.seed)  # checks, before minutes of work
    from .baselines import check_setpoint_factors

    check_setpoint_factors(cfg.setpoint_lead, cfg.still_approach, cfg.first_approach)
    if cfg.plants < 1:
        raise InputError(f"plants must be >= 1, got {cfg.plants}")
    info = _data_info(cfg.data)
    from diffusion.run import load_run

    runs = {m: load_run(m) for m in cfg.models}  # loaded once; a missing or tampered model fails now
    names = _model_names(runs)
    for m, run in runs.items():  # a mismatched model fails now, not after other models' evaluation
        grid = run.config.get("grid")
        if grid is not None and int(grid) != info["N"]:
            raise InputError(f"{cfg.data} has grid {info['N']}; the model {m} was trained on {grid}x{grid}")
    plants = heldout_plants(info["topology"], info["N"], info["family"], n=cfg.plants, seed=cfg.seed,
                            **info["plant_kwargs"])
    held_out = _held_out_check(cfg, runs, plants)  # before minutes of work
    figs: dict[str, bytes] = {}
    warning = ("WARNING: evaluated on training data (--allow-train-data): "
               + "; ".join(f"{m}: {', '.join(p)}" for m, p in held_out["overlap"].items()) + ". "
               if held_out["overlap"] else "")
    metrics: dict = {
        "summary": warning + (f"{len(cfg.models)} model(s) on held-out {info['topology']} `{info['family']}` plants, "
                    f"N = {info['N']}; closed loop: {cfg.plants} fresh plants × {cfg.episodes} episodes × "
                    f"{cfg.T} steps per scenario; {cfg.sampler} {cfg.steps} steps, {cfg.samples} sample(s)"
                    f"{', governor' if cfg.governor else ''}"
                    f"{f', setpoint lead {cfg.setpoint_lead:g}' if cfg.setpoint_lead else ''}"
                    f"{f', still approach {cfg.still_approach:g}' if cfg.still_approach != 1.0 else ''}"
                    f"{f', first approach {cfg.first_approach:g}' if cfg.first_approach is not None else ''}."),
        "provenance": provenance(cfg.seed, asdict(cfg)),
        "data": info,
        "held_out_check": held_out,
        "models": {},
    }
    curves = {}
    for m, name in names.items():
        rj = runs[m].config
        metrics["models"][name] = {"run": str(m), "mode": rj["mode"], "preset": rj.get("preset"),
                                   "target": rj.get("target"), "history": rj.get("history", 0),
                                   "step": rj.get("step"), "known": rj.get("known")}
        curves[name] = _loss_curve(Path(m))
        metrics["models"][name]["loss_curve"] = curves[name]
    if any(c["step"] for c in curves.values()):
        figs["loss"] = figures.loss_curves_png(curves)

    if cfg.offline_windows > 0:
        from .offline import offline_evaluation

        metrics["offline"] = {}
        with stage_bar("offline methods", len(names), cfg.progress) as bar:
            for m, name in names.items():
                res = offline_evaluation(runs[m], cfg.data, windows=cfg.offline_windows, sampler=cfg.sampler,
                                         steps=cfg.steps, seed=cfg.seed)
                bar.advance(1, name)
                if progress:
                    progress(f"offline: {name}")
                channels = res.pop("channels")
                metrics["offline"][name] = {k: v for k, v in res.items() if isinstance(v, dict)}
                for method, r in metrics["offline"][name].items():
                    key = "corr_structure" if method == "complete" else "corr"
                    figs[f"corr-{name}-{method}"] = figures.correlation_heatmap_png(
                        r[key], channels, figures.correlation_title(name, method),
                        **figures.correlation_axes(method))

    baselines, tunings = baseline_controllers(info["family"], info["topology"], info["N"], seed=cfg.seed)
    baselines = {k: v for k, v in baselines.items() if k in cfg.baselines or k == "oracle"}
    metrics["tunings"] = tunings
    ddpm = _controllers(cfg, runs, names)
    ctls = {**ddpm, **baselines}
    cl_cfg = ClosedLoopConfig(scenarios=cfg.scenarios, episodes=cfg.episodes, T=cfg.T, seed=cfg.seed, keep_traces=True)
    weights = [controller_weight(c) for _ in cfg.scenarios for c in ctls.values()]
    with stage_bar("closed loop", sum(weights), cfg.progress) as bar:
        cmp = compare(ctls, plants, cl_cfg, progress=callback(
            bar, weights, (lambda s: progress(f"closed loop: {s}")) if progress else None))
    set_name = f"{info['topology']}/{info['family']}"
    metrics["closed_loop"] = {set_name: cmp.to_dict()}
    metrics["headline"] = headline(cmp, list(ddpm), seed=cfg.seed)
    metrics["headline"]["plant_set"] = set_name
    figs["band-reward"] = figures.band_reward_boxplot_png(cmp.rewards())
    shown = [c for c in (metrics["headline"].get("best_ddpm"), "pid", "oracle") if c and c in cmp.controllers]
    metrics["figures_show"] = shown
    figs["traces"], figs["snapshots"] = _episode_figures(cmp, shown)

    if cfg.generalisation:
        metrics["generalisation"] = {}
        weights = [w for ctl in ddpm.values() for _ in TOPOLOGIES for _ in cfg.scenarios
                   for w in (controller_weight(ctl), 1.0)]
        with stage_bar("generalisation", sum(weights), cfg.progress) as bar:
            report = callback(bar, weights, (lambda s: progress(f"generalisation: {s}")) if progress else None)
            for name, ctl in ddpm.items():
                gen = run_generalisation({name: ctl, "oracle": baselines["oracle"]}, info["family"], info["N"],
                                         trained_on=info["topology"], topologies=TOPOLOGIES, n_plants=cfg.plants,
                                         seed=cfg.seed, config=ClosedLoopConfig(scenarios=cfg.scenarios,
                                                                                episodes=cfg.episodes, T=cfg.T,
                                                                                seed=cfg.seed),
                                         progress=report)
                metrics["generalisation"][name] = {topo: {sc: {k: v for k, v in d[name].items() if k != "band_rewards"}
                                                          for sc, d in c.to_dict().items()} for topo, c in gen.items()}
    return metrics, figs


def _episode_figures(cmp, shown: list[str]) -> tuple[bytes, bytes]:
    """Tracking traces of three cells of episode 0 (varying scenario if run) and grid snapshots at the
    middle step, for the controllers ``shown`` side by side (best DDPM, PID, oracle)."""
    scenario = "varying" if "varying" in cmp.results else cmp.scenarios[-1]
    by = cmp.results[scenario]
    tr = by[shown[0]].traces
    N = tr["s"].shape[-1]
    cells = [(0, 0), (N // 2, N // 3), (N - 1, N - 1)]
    traces = {c: {"s": [by[c].traces["s"][0, :, i, j].tolist() for i, j in cells],
                  "sp": [by[c].traces["sp"][0, :, i, j].tolist() for i, j in cells]} for c in shown}
    t = tr["a"].shape[1] // 2
    sp = tr["sp"][0, t]
    frames = {c: {"s": by[c].traces["s"][0, t], "a": by[c].traces["a"][0, t], "error": by[c].traces["s"][0, t] - sp}
              for c in shown}
    return (figures.tracking_traces_png(traces, [f"row {i}, column {j}" for i, j in cells]),
            figures.controller_snapshots_png(sp, frames, t))


def headline(cmp, ddpm: list[str], *, seed: int = 0, n_boot: int = 2000) -> dict:
    """Who wins each scenario: the best controller other than the oracle, and the best DDPM controller.

    Returns ``{"scenarios": {scenario: {"best": name, "best_ddpm": name, <name>: {median_band_reward,
    ratio_to_oracle, ratio_ci95}}}, "best_ddpm": name}``: ratios are median band reward over the oracle's
    median on the same episodes, the interval a 95% percentile bootstrap over episodes (paired: the same
    resampled episodes for the controller and the oracle). ``best_ddpm`` overall: highest mean ratio over
    scenarios (the model the traces and snapshots show).
    """
    from .metrics import ratio_interval

    out: dict = {"scenarios": {}, "n_boot": n_boot, "episodes": None}
    for scenario, by in cmp.results.items():
        oracle = by[cmp.oracle].band
        out["episodes"] = int(oracle.size)
        entry: dict = {}
        others = [c for c in by if c != cmp.oracle]
        if not others:
            continue
        best = max(others, key=lambda c: by[c].median_band_reward)
        best_d = max(ddpm, key=lambda c: by[c].median_band_reward) if ddpm else None
        for c in dict.fromkeys(c for c in (best, best_d) if c):  # ordered: same seed, same bytes
            lo, hi = ratio_interval(by[c].band, oracle, n_boot=n_boot, seed=seed)
            entry[c] = {"median_band_reward": by[c].median_band_reward, "ratio_to_oracle": cmp.ratio(scenario, c),
                        "ratio_ci95": [lo, hi]}
        entry["best"], entry["best_ddpm"] = best, best_d
        out["scenarios"][scenario] = entry
    if ddpm:
        out["best_ddpm"] = max(ddpm, key=lambda c: float(np.mean([cmp.ratio(s, c) for s in cmp.scenarios])))
    return out


def build_report(cfg: ReportConfig, progress=None) -> Path:
    """Evaluate as ``cfg`` says and write ``report.html`` + ``metrics.json`` to ``cfg.out``; returns the page."""
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} is a file; the report needs a folder")
    if out.is_dir():
        if not os.access(out, os.W_OK):
            raise InputError(f"output folder {str(out)!r} is not writable")
    else:
        check_output_parent(out)  # the folder and its missing parents are created once the report is ready
    metrics, figs = evaluate(cfg, progress=progress)
    with claim_output(out / "report.html", lock=False):  # creates the missing folders, one line if it cannot
        return write_report(out, metrics, figs)
