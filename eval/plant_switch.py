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

Summaries, intervals, targets and the README block ``plant_switch`` (``render_plant_switch``) are in
``eval.plant_switch_results``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from .plant_switch_results import _add_intervals, _assemble, _summarise, _targets, render_plant_switch

__all__ = ["PlantSwitchConfig", "run_plant_switch", "merge_results", "write_results", "main"]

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
    sign_aware: bool = True
    """Also run each DDPM variant inside ``eval.sign.SignMirrorController`` (rows ``sign-ddpm-h<H>``):
    a plant-blind per-cell sign estimate (RLS with forgetting ``sign_lam``) mirrors its actions."""
    sign_history: tuple[int, ...] | None = None
    """History variants that also get a sign-aware row (None: every one of ``history``)."""
    sign_samples: int | None = None
    """Samples (median of k) of the sign-aware rows (None: ``ctl``'s)."""
    sign_flip_test: float | None = None
    """``SignEstimator(flip_test=...)``: the one-step flip test of the sign-aware rows (None: off)."""
    sign_lam: float = 0.6
    """Forgetting factor of the sign estimator (chosen on the VALIDATION split, 2 plants x 4 episodes: 0.6 and 0.8
    without the bias term, 0.8 and 0.95 with it)."""
    rls_lam: float | None = 0.8
    """Forgetting factor of the model-free ``eval.adaptive.RLSController`` row ``rls`` (None: no such row;
    chosen on the VALIDATION split from 0.8, 0.9, 0.98)."""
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

    @property
    def sign_variants(self) -> tuple[int, ...]:
        """History variants with a sign-aware row."""
        return self.history if self.sign_history is None else self.sign_history

    @property
    def sign_ctl(self) -> dict:
        """``from_pretrained`` arguments of the sign-aware rows (``ctl`` with ``sign_samples``)."""
        return dict(self.ctl, samples=self.sign_samples or self.ctl.get("samples", 1))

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
    from diffusion.run import cached_run_options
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
    todo = cached_run_options(out)
    if todo is not None:
        # missing, or left by an interrupted training (run.json "complete": false): train, resuming its checkpoint
        out.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        res = train(TrainConfig(data=str(data), out=str(out), val_every=max(1, cfg.train["steps"] // 3),
                                checkpoint_every=10**9, progress=False, device="cpu", **todo, **train_kw))
        log(f"trained {family} h{history} seed {seed}: {res.step} steps, {time.perf_counter() - t0:.0f} s, "
            f"loss {res.train_loss:.4f}")
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines() if line.strip()]
    last = rows[-1] if rows else {}
    info.update({"final_train_loss": last.get("train_loss"),
                 "train_seconds": last.get("seconds"),
                 "val_loss": next((r["val_loss"] for r in reversed(rows) if r.get("val_loss") is not None), None)})
    return out, info


def run_plant_switch(cfg: PlantSwitchConfig, progress: Callable[[str], None] | None = None,
                     partial: Callable[[dict], None] | None = None) -> dict:
    """Run the study; returns the JSON-ready results (see ``write_results``).

    ``partial``, when given, is called with the results so far (``"complete": false``) after every table row,
    so an interrupted run keeps the rows it finished.
    """
    from diffusion import DiffusionController

    from .adaptive import RLSController
    from .sign import SignEstimator, SignMirrorController
    from .closedloop import ClosedLoopConfig, heldout_plants
    from .compare import compare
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
                    if cfg.sign_aware:
                        ctls.update({f"sign-ddpm-h{h}": SignMirrorController(
                            DiffusionController.from_pretrained(str(runs[(h, seed)]), seed=seed, **cfg.sign_ctl),
                            SignEstimator(lam=cfg.sign_lam, flip_test=cfg.sign_flip_test)) for h in cfg.sign_variants})
                    if i == 0:
                        ctls.update(baselines)
                        if cfg.rls_lam is not None:
                            ctls["rls"] = RLSController(lam=cfg.rls_lam)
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


def merge_results(parts: list[dict]) -> dict:
    """One results dict from runs of the same config over disjoint families, topologies or switches
    (``--families`` / ``--topologies`` / ``--switches`` split).

    Raises ``InputError`` when the parts' configs differ in anything but ``families``, ``topologies`` and
    ``switches``, or when two parts hold the same (family, topology, switch) row.
    """
    from datagen.errors import InputError

    if not parts:
        raise InputError("nothing to merge")
    split = ("families", "topologies", "switches")
    strip = [{k: v for k, v in p["config"].items() if k not in split} for p in parts]
    if any(s != strip[0] for s in strip[1:]):
        raise InputError("results to merge differ in their config beyond families, topologies and switches")
    pairs = [(c["family"], c["topology"], c["switch"]) for p in parts for c in p["cells"]]
    if len(set(pairs)) != len(pairs):
        raise InputError(f"results to merge overlap in families {[p['config']['families'] for p in parts]} "
                         f"x topologies {[p['config']['topologies'] for p in parts]} "
                         f"x switches {[p['config']['switches'] for p in parts]}")
    out = json.loads(json.dumps(parts[0]))
    for key in split:
        out["config"][key] = list(dict.fromkeys(v for p in parts for v in p["config"][key]))
    for p in parts[1:]:
        out["cells"] += p["cells"]
        for fam, infos in p["models"].items():
            seen = out["models"].setdefault(fam, [])
            seen += [i for i in infos if i not in seen]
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
    from datagen.outputs import write_json

    write_json(out, data)
    return Path(out)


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
    p.add_argument("--no-sign", action="store_true", help="without the sign-aware DDPM rows")
    p.add_argument("--no-rls", action="store_true", help="without the model-free RLS row")
    p.add_argument("--ctl-steps", type=int, default=None, help="DDIM steps of the DDPM controllers")
    p.add_argument("--samples", type=int, default=None, help="samples (median of k) of the plain DDPM rows")
    p.add_argument("--governor", action="store_true",
                   help="the DDPM rows' reference governor (DiffusionController governor=True; DESIGN §8)")
    p.add_argument("--prediction", choices=("epsilon", "sample", "v_prediction"), default=None,
                   help="what the DDPMs' UNet predicts (train --prediction; default epsilon)")
    p.add_argument("--preset", default=None, help="network preset of the DDPMs (train --preset; default tiny)")
    p.add_argument("--sign-samples", type=int, default=None, help="samples of the sign-aware DDPM rows")
    p.add_argument("--sign-history", type=int, nargs="+", default=None,
                   help="history variants with a sign-aware row (default: all of --history)")
    p.add_argument("--flip-test", type=float, default=None,
                   help="one-step flip test ratio of the sign estimator (eval.sign.SignEstimator)")
    p.add_argument("--split", choices=("test", "validation"), default="test",
                   help="held-out plants and episodes: test (seed 2, the table) or validation (seed 1, recipe choice)")
    p.add_argument("--work", default=None, help="folder for training data and models")
    p.add_argument("--render", action="store_true", help="print the README block of --out and exit")
    p.add_argument("--validation-summary", nargs="+", default=None, metavar="PART",
                   help="collect VALIDATION-split runs of different recipes into --out and exit")
    p.add_argument("--merge", nargs="+", default=None, metavar="PART",
                   help="merge results JSONs of disjoint --families or --topologies into --out and exit")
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
    if args.no_sign:
        kw["sign_aware"] = False
    if args.no_rls:
        kw["rls_lam"] = None
    ctl = {k: v for k, v in (("steps", args.ctl_steps), ("samples", args.samples)) if v is not None}
    if args.governor:
        ctl["governor"] = True
    if ctl:
        kw["ctl"] = dict(_CTL, **ctl)
    if args.sign_samples is not None:
        kw["sign_samples"] = args.sign_samples
    if args.sign_history is not None:
        kw["sign_history"] = tuple(args.sign_history)
    if args.flip_test is not None:
        kw["sign_flip_test"] = args.flip_test
    if args.split == "validation":
        kw["plant_seed"] = kw["episode_seed"] = 1
    if args.seeds is not None:
        kw["train_seeds"] = tuple(args.seeds)
    if args.train_steps is not None:
        kw["train"] = dict(kw.get("train", _TRAIN), steps=args.train_steps)
    if args.prediction not in (None, "epsilon"):  # only then in the recipe: epsilon models keep their cache keys
        kw["train"] = dict(kw.get("train", _TRAIN), prediction=args.prediction)
    if args.preset is not None:
        kw["train"] = dict(kw.get("train", _TRAIN), preset=args.preset)
    return PlantSwitchConfig(**kw)


def _main(argv) -> int:
    args = build_parser().parse_args(argv)
    if args.render:
        print(render_plant_switch(json.loads(Path(args.out).read_text())))
        return 0
    if args.validation_summary:
        from .plant_switch_results import render_plant_switch_validation, validation_summary

        data = validation_summary([json.loads(Path(f).read_text()) for f in args.validation_summary])
        print(render_plant_switch_validation(data))
        print(f"wrote {write_results(data, args.out)}")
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
