"""Issue 12 experiments: train small / control large, the regression baseline, noisy-target, failure diagnosis.

Each experiment is a closed-loop comparison of trained controllers and baselines on held-out plants of one
split (``--split validation``: plant seed 1, episode seed 1, where choices are made; ``--split test``: plant
seed 2, episode seed 2, which only reports). The JSON lands in data/results/issue12_<name>_<split>.json with
the git commit, package versions, the full config, the models' run.json/regression.json training configs and
the seeds.

    export OMP_NUM_THREADS=1
    python scripts/issue12.py large --split test --models ddpm=runs/ddpm reg-unet=runs/reg_unet --N 32 \
        --plants 1 --episodes 4 --scenarios zero,constant

The models themselves are trained with the ordinary commands (see ``TRAINING`` below for the exact recipes
used in the committed JSON).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SPLITS = {"validation": 1, "test": 2}
"""Plant seed = episode seed of each split (issue 11's protocol)."""

TRAINING = {
    "data": dict(topology="independent", grid=8, runs=512, plants=16, steps=50, policy="setpoint",
                 scenario="varying", noise=0.3, seed=0),
    "ddpm": dict(mode="fixed-target", preset="tiny", steps=600, lr=1e-3, batch_size=64, target="s_next", seed=0),
    "regression": dict(steps=600, lr=1e-3, batch_size=64, target="s_next", seed=0),
}
"""The README's best recipe (600 steps at lr 1e-3, hindsight s_next, tiny) and the regression baselines' budget.

Variants behind the committed diagnosis JSON (each changes TRAINING as stated; all seed 0, 300 steps planned,
the run folders used were the step-200 checkpoints, step 100 for ``full``, as each JSON's ``models`` records):
``family="second-order"`` with ``history`` 0 and 2; ``family="first-order"``, ``history=2``;
``topology="diffusion"`` with ``scenario`` "varying" and "per-cell"; ``mode="noisy-target"`` with
``noisy_target_clean_share`` 0.0 and 0.5; ``mode="full"``."""


def _model_meta(path: Path) -> dict:
    for name in ("run.json", "regression.json"):
        if (path / name).is_file():
            m = json.loads((path / name).read_text())
            keep = ("mode", "kind", "arch", "grid", "history", "target", "config", "step", "train_loss", "val_loss",
                    "val_mse", "train_cpu_seconds", "git_commit", "weights_sha256", "noisy_target_clean_share")
            out = {k: m[k] for k in keep if k in m}
            out.get("arch", {}).pop("unet_config", None)
            return out
    return {}


def main(argv=None) -> int:
    from datagen.provenance import provenance
    from diffusion.regression import load_controller
    from eval.closedloop import ClosedLoopConfig, heldout_plants
    from eval.compare import compare
    from eval.tables import baseline_controllers

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name")
    p.add_argument("--split", choices=tuple(SPLITS), required=True)
    p.add_argument("--models", nargs="*", default=[], help="label=run_dir[:opt=val,...] (opts: samples, grid, tiling)")
    p.add_argument("--family", default="gain")
    p.add_argument("--topology", default="independent")
    p.add_argument("--N", type=int, default=8)
    p.add_argument("--plants", type=int, default=4)
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--scenarios", default="zero,constant,varying")
    p.add_argument("--baselines", default="zero,bang-bang,pid,lqr")
    p.add_argument("--tune-N", type=int, default=None, help="grid of the PID/LQR tuning plants (default --N)")
    args = p.parse_args(argv)
    seed = SPLITS[args.split]
    t0 = time.process_time()
    ctls, models = {}, {}
    for spec in args.models:
        label, rest = spec.split("=", 1)
        path, _, opts = rest.partition(":")
        kw = {}
        for o in filter(None, opts.split(",")):
            k, v = o.split("=")
            kw[k] = None if v == "None" else (v == "True" if v in ("True", "False") else int(v))
        if "grid" not in kw and args.N != json.loads(
                next(Path(path).glob("*.json")).read_text()).get("grid", args.N):
            kw["grid"] = None
        ctls[label] = load_controller(path, **kw)
        models[label] = {"path": path, "options": kw, "model": _model_meta(Path(path))}
    base, tunings = baseline_controllers(args.family, args.topology, args.N, seed=0, tune_N=args.tune_N)
    for b in filter(None, args.baselines.split(",")):
        ctls[b] = base[b]
    ctls["oracle"] = base["oracle"]
    plants = heldout_plants(args.topology, args.N, args.family, n=args.plants, seed=seed)
    cfg = ClosedLoopConfig(scenarios=tuple(args.scenarios.split(",")), episodes=args.episodes, T=args.T, seed=seed)
    cmp = compare(ctls, plants, cfg, progress=print)
    res = cmp.to_dict()
    for by in res.values():
        for c in by.values():
            c.pop("band_rewards", None)
    out = {
        "name": args.name, "split": args.split, "plant_seed": seed, "episode_seed": seed,
        "family": args.family, "topology": args.topology, "N": args.N, "plants": args.plants,
        "episodes_per_plant": args.episodes, "T": args.T, "models": models, "tunings": tunings,
        "results": res, "cpu_seconds": time.process_time() - t0,
        "protocol_note": (f"{args.split} split, {args.plants} plant(s) x {args.episodes} episodes, one training seed "
                          "(seed 0): below the published protocol (>= 8 test plants x 16 episodes, >= 3 training "
                          "seeds); a diagnosis within this session's CPU budget, not a published cell."),
        "provenance": provenance(seed, vars(args)),
    }
    path = ROOT / "data" / "results" / f"issue12_{args.name}_{args.split}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(path)
    for s, by in res.items():
        print(s, " ".join(f"{c}={v['median_band_reward']:.3f}({v['ratio_to_oracle']:.2f})" for c, v in by.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
