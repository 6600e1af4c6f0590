"""Plant-switch study (issue 16): who follows a plant that changes at step K of every episode?

For every cell family x grid topology x switch kind, the DDPM controller (with and without history channels),
PID, LQR, bang-bang and the one-step oracle run closed loop on the TEST split (held-out plant seed 2, episode
seed 2) with ``ClosedLoopConfig(switch_at=K, switch=kind)``. The oracle is told the new plant at step K; PID
and LQR stay as tuned (once, on training plants) and bound to the original plant; bang-bang keeps the original
gains' signs; the DDPM sees only its channels. Scores (``eval.metrics``) on the cells the switch changed:
median recovery time (steps after K until back in band for 3 steps; never-recovered cells rank above all
others, so the median is "never" when more than half never recover) and the median over episodes of the band
reward over the 20 steps after K, each also as a ratio to the oracle on the same episodes, with 95% bootstrap
intervals over plants x training seeds (``eval.protocol.bootstrap_interval``, paired with the oracle).

    python -m eval.plant_switch --out data/results/plant_switch.json            # the committed table
    python -m eval.plant_switch --quick --out /tmp/ps.json                      # toy size, ~1 min
    python -m eval.plant_switch --families gain --out a.json & python -m eval.plant_switch \
        --families first-order --out b.json; python -m eval.plant_switch --merge a.json b.json --out all.json

``render_plant_switch(data) -> str`` renders the README block ``plant_switch`` from the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

__all__ = ["PlantSwitchConfig", "run_plant_switch", "merge_results", "write_results", "render_plant_switch", "main"]

_DATA = dict(runs=512, plants=16, steps=50, policy="setpoint", scenario="varying", noise=0.3)
_TRAIN = dict(mode="fixed-target", preset="tiny", steps=300, lr=1e-3, batch_size=64, target="s_next")
_CTL = dict(sampler="ddim", steps=10, samples=1, governor=False)


@dataclass(frozen=True)
class PlantSwitchConfig:
    """What the plant-switch study runs (defaults: the committed table's affordable setting)."""

    families: tuple[str, ...] = ("gain", "first-order")
    """Cell families; one set of DDPM models is trained per family."""
    topologies: tuple[str, ...] = ("independent", "diffusion")
    """Grids the controllers are evaluated on."""
    switches: tuple[str, ...] = ("redraw", "gain-flip", "scale")
    """Switch kinds (``datagen.switching.SWITCHES``)."""
    N: int = 8
    """Grid side."""
    plants: int = 8
    """Held-out test plants per grid (``heldout_plants(..., seed=plant_seed)``)."""
    episodes: int = 8
    """Episodes per plant."""
    T: int = 50
    """Steps per episode."""
    switch_at: int = 25
    """Step K of the switch."""
    switch_share: float = 0.5
    """Share of the cells whose actuator flips or scales."""
    switch_scale: float = 0.5
    """Actuator factor of ``scale``."""
    scenario: str = "constant"
    """Setpoint scenario: ``constant`` holds the setpoint, so only the plant changes at K."""
    plant_seed: int = 2
    """Held-out plant seed: 2 is the TEST split (issue 11)."""
    episode_seed: int = 2
    """Episode seed of ``ClosedLoopConfig``: 2 is the TEST split."""
    train_seeds: tuple[int, ...] = (0,)
    """Training seeds (data and model) per DDPM variant."""
    history: tuple[int, ...] = (0, 2)
    """DDPM variants: history steps (``--history``), 0 = the five channels only."""
    train_topology: str = "independent"
    """Topology of the training data (one model per family serves every evaluated grid)."""
    data: dict = field(default_factory=lambda: dict(_DATA))
    """``GenerateConfig`` fields of the training data (topology, grid, family and seed are set per model)."""
    train: dict = field(default_factory=lambda: dict(_TRAIN))
    """``TrainConfig`` fields of the DDPM runs."""
    ctl: dict = field(default_factory=lambda: dict(_CTL))
    """``DiffusionController.from_pretrained`` arguments."""
    work: str = "runs/plant_switch"
    """Folder for the training data and models (cached by recipe)."""

    def __post_init__(self):
        from datagen.errors import InputError
        from datagen.switching import SWITCHES

        bad = [s for s in self.switches if s not in SWITCHES]
        if bad:
            raise InputError(f"unknown plant switch {bad[0]!r}; choose from {', '.join(SWITCHES)}")
        if min(self.plants, self.episodes) < 1 or not self.train_seeds:
            raise InputError("plants, episodes and train_seeds must be non-empty")


def _hash(d: dict) -> str:
    import hashlib

    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]


def _model(cfg: PlantSwitchConfig, family: str, history: int, seed: int, log) -> tuple[Path, dict]:
    """Generate the training data and train one DDPM (cached under ``cfg.work`` by recipe)."""
    from datagen.generate import GenerateConfig, generate
    from diffusion.train import TrainConfig, train

    work = Path(cfg.work)
    dkey = dict(cfg.data, topology=cfg.train_topology, grid=cfg.N, family=family, seed=seed)
    data = work / "data" / f"{_hash(dkey)}.h5"
    if not data.exists():
        data.parent.mkdir(parents=True, exist_ok=True)
        generate(GenerateConfig(out=str(data), overwrite=True, **dkey))
    train_kw = dict(cfg.train, history=history, seed=seed)
    tkey = dict(train_kw, data=data.name)
    out = work / "models" / _hash(tkey)
    info = {"family": family, "history": history, "seed": seed, "data": dkey, "train": tkey, "run": str(out)}
    if not (out / "run.json").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        res = train(TrainConfig(data=str(data), out=str(out), val_every=max(1, cfg.train["steps"] // 3),
                                checkpoint_every=10**9, progress=False, device="cpu", **train_kw))
        log(f"trained {family} h{history} seed {seed}: {res.step} steps, {time.perf_counter() - t0:.0f} s, "
            f"loss {res.train_loss:.4f}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    last = rows[-1] if rows else {}
    info.update({"final_train_loss": last.get("train_loss"),
                 "train_seconds": last.get("seconds"),
                 "val_loss": next((r["val_loss"] for r in reversed(rows) if r.get("val_loss") is not None), None)})
    return out, info


def _finite(v):
    return None if v is None or not np.isfinite(v) else float(v)


def _mean_or_never(vals):
    """Mean over seeds; ``inf`` (never recovered) when any seed's median is."""
    vals = [np.inf if v is None else v for v in vals]
    return float(np.mean(vals))


def run_plant_switch(cfg: PlantSwitchConfig, progress: Callable[[str], None] | None = None,
                     partial: Callable[[dict], None] | None = None) -> dict:
    """Run the study; returns the JSON-ready results (see ``write_results``).

    ``partial``, when given, is called with the results so far (``"complete": false``) after every table row,
    so an interrupted run keeps the rows it finished.
    """
    from diffusion import DiffusionController

    from .closedloop import ClosedLoopConfig, compare, heldout_plants
    from .protocol import Protocol
    from .tables import baseline_controllers

    proto = Protocol(split="test" if (cfg.plant_seed, cfg.episode_seed) == (2, 2) else "validation",
                     n_plants=cfg.plants, episodes=cfg.episodes, training_seeds=cfg.train_seeds, T=cfg.T,
                     scenarios=(cfg.scenario,))
    from datagen.provenance import git_commit

    commit = git_commit()  # of the code this run imported, read before anything can move HEAD
    log = progress or (lambda s: None)
    t_start = time.perf_counter()
    cpu_start = time.process_time()
    models, cells, tunings = {}, [], {}
    for family in cfg.families:
        runs = {}
        for h in cfg.history:
            for seed in cfg.train_seeds:
                path, info = _model(cfg, family, h, seed, log)
                runs[(h, seed)] = path
                models.setdefault(family, []).append(info)
        for topo in cfg.topologies:
            base, tun = baseline_controllers(family, topo, cfg.N, seed=0)
            tunings[f"{family}/{topo}"] = tun
            baselines = {k: base[k] for k in ("pid", "lqr", "bang-bang", "oracle")}
            plants = heldout_plants(topo, cfg.N, family, n=cfg.plants, seed=cfg.plant_seed)
            for kind in cfg.switches:
                cl = ClosedLoopConfig(scenarios=(cfg.scenario,), episodes=cfg.episodes, T=cfg.T,
                                      seed=cfg.episode_seed, switch_at=cfg.switch_at, switch=kind,
                                      switch_share=cfg.switch_share, switch_scale=cfg.switch_scale)
                per_seed, results = {}, {}
                for i, seed in enumerate(cfg.train_seeds):
                    ctls = {f"ddpm-h{h}": DiffusionController.from_pretrained(str(runs[(h, seed)]), seed=seed,
                                                                              **cfg.ctl) for h in cfg.history}
                    if i == 0:
                        ctls.update(baselines)
                    cmp = compare(ctls, plants, cl, progress=lambda s: log(f"{family} {topo} {kind} seed {seed} {s}"))
                    per_seed[seed] = cmp.to_dict()[cfg.scenario]
                    for name, res in cmp.results[cfg.scenario].items():
                        results.setdefault(name, []).append(res)
                summary = _summarise(per_seed, cfg)
                _add_intervals(summary, results, proto, np.random.default_rng(proto.bootstrap_seed))
                cells.append({"family": family, "topology": topo, "switch": kind, "controllers": summary})
                log(f"{family} {topo} {kind}: " + ", ".join(
                    f"{c} rec {v['median_recovery']} band-after {v['band_after_ratio_to_oracle']:.2f}"
                    for c, v in cells[-1]["controllers"].items()))
                if partial:
                    partial(_assemble(cfg, proto, models, tunings, cells, t_start, cpu_start, commit, complete=False))
    return _assemble(cfg, proto, models, tunings, cells, t_start, cpu_start, commit, complete=True)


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
            "split": "TEST (held-out plant seed %d, episode seed %d)" % (cfg.plant_seed, cfg.episode_seed),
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
            "note": ("affordable setting for a 2-core CPU budget: DDIM-10, 1 sample, tiny preset trained "
                     f"{cfg.train['steps']} steps on {cfg.train_topology} {cfg.N}x{cfg.N} data"),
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
    """The issue's targets per DDPM variant: counts of table cells that meet each."""
    out = {}
    for h in cfg.history:
        name = f"ddpm-h{h}"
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


def merge_results(parts: list[dict]) -> dict:
    """One results dict from runs of the same config over disjoint families (``--families`` split).

    Raises ``InputError`` when the parts' configs differ in anything but ``families``.
    """
    from datagen.errors import InputError

    if not parts:
        raise InputError("nothing to merge")
    strip = [{k: v for k, v in p["config"].items() if k != "families"} for p in parts]
    if any(s != strip[0] for s in strip[1:]):
        raise InputError("results to merge differ in their config beyond families")
    fams = [f for p in parts for f in p["config"]["families"]]
    if len(set(fams)) != len(fams):
        raise InputError(f"results to merge overlap in families {fams}")
    out = json.loads(json.dumps(parts[0]))
    out["config"]["families"] = fams
    for p in parts[1:]:
        out["cells"] += p["cells"]
        out["models"].update(p["models"])
        out["tunings"].update(p["tunings"])
        out["wall_seconds"] = max(out["wall_seconds"], p["wall_seconds"])
        out["cpu_seconds"] += p["cpu_seconds"]
    out["complete"] = all(p.get("complete", True) for p in parts)
    out["provenance"]["git_commit_parts"] = [p["provenance"]["git_commit"] for p in parts]
    cfg = PlantSwitchConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in out["config"].items()})
    out["targets"] = _targets(out["cells"], cfg)
    return out


def write_results(data: dict, out: str | os.PathLike) -> Path:
    """Write ``data`` as JSON to ``out`` (temporary name, renamed when whole)."""
    from datagen.outputs import atomic_path

    out = Path(out)
    tmp = atomic_path(out)
    tmp.write_text(json.dumps(data, indent=1, sort_keys=False) + "\n")
    os.replace(tmp, out)
    return out


# --------------------------------------------------------------------------------------------------------
# README block

_ORDER = ("ddpm-h0", "ddpm-h2", "pid", "lqr", "bang-bang", "oracle")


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
        lines.append(f"- Incomplete run: {len(cells)} rows finished of the configured ones (the rest not run).")
    if p.get("not_met"):
        lines.append(f"- Protocol not met: {', '.join(p['not_met'])} ({p.get('note', '')}).")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------------
# command line

def build_parser() -> argparse.ArgumentParser:
    from datagen.errors import InputError

    class _Parser(argparse.ArgumentParser):
        def error(self, message):
            raise InputError(f"{self.prog}: {message} (see --help)")

    p = _Parser(prog="python -m eval.plant_switch", description=__doc__.split("\n")[0])
    p.add_argument("--out", default="data/results/plant_switch.json", help="results JSON")
    p.add_argument("--quick", action="store_true", help="toy size (1 family, 1 grid, 2 plants x 2 episodes, 50 steps)")
    p.add_argument("--plants", type=int, default=None)
    p.add_argument("--episodes", type=int, default=None)
    p.add_argument("--train-steps", type=int, default=None)
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="training seeds")
    p.add_argument("--families", nargs="+", default=None)
    p.add_argument("--topologies", nargs="+", default=None)
    p.add_argument("--switches", nargs="+", default=None)
    p.add_argument("--history", type=int, nargs="+", default=None, help="DDPM history variants, e.g. 0 2")
    p.add_argument("--work", default=None, help="folder for training data and models")
    p.add_argument("--render", action="store_true", help="print the README block of --out and exit")
    p.add_argument("--merge", nargs="+", default=None, metavar="PART",
                   help="merge results JSONs of disjoint --families into --out and exit")
    return p


def config_from_args(args) -> PlantSwitchConfig:
    kw = {}
    if args.quick:
        kw.update(families=("gain",), topologies=("independent",), plants=2, episodes=2,
                  data=dict(_DATA, runs=64, plants=4), train=dict(_TRAIN, steps=50))
    for name in ("plants", "episodes", "work"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    for name in ("families", "topologies", "switches", "history"):
        if getattr(args, name) is not None:
            kw[name] = tuple(getattr(args, name))
    if args.seeds is not None:
        kw["train_seeds"] = tuple(args.seeds)
    if args.train_steps is not None:
        kw["train"] = dict(kw.get("train", _TRAIN), steps=args.train_steps)
    return PlantSwitchConfig(**kw)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.render:
        print(render_plant_switch(json.loads(Path(args.out).read_text())))
        return 0
    if args.merge:
        data = merge_results([json.loads(Path(f).read_text()) for f in args.merge])
        print(render_plant_switch(data))
        print(f"wrote {write_results(data, args.out)}")
        return 0
    cfg = config_from_args(args)
    data = run_plant_switch(cfg, progress=lambda s: print(s, flush=True),
                            partial=lambda d: write_results(d, args.out))
    path = write_results(data, args.out)
    print(render_plant_switch(data))
    print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    from datagen.cli_errors import run_cli

    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
