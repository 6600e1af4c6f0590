"""Recipe study for the DDPM controller: generate -> train -> closed loop on held-out plants (DESIGN §8, issue 5).

Each experiment is a named variant: a data recipe (datagen.generate.GenerateConfig fields), a training recipe
(diffusion.train.TrainConfig fields) and a controller recipe (DiffusionController.from_pretrained arguments).
Data files and trained runs are cached under --work by a hash of their recipe, so controller-only variants
(governor, samples, DDIM steps) reuse the same model. Every variant is scored closed loop on held-out plants
of its training family and topology (eval.closedloop.heldout_plants, never a training plant) against the
one-step oracle on the same episodes; the result lands in data/results/<name>.json and a markdown row is printed.

    export OMP_NUM_THREADS=1
    python scripts/study.py --list
    python scripts/study.py base gov_on k5 --seeds 0 1
    python scripts/study.py --table recipe          # final run: all topologies x modes x baselines

With ``--diagnose`` the DDPM controller also records, at every step, the oracle's action for the same state
and setpoint, and reports corr(a_ddpm, a_oracle) at the episode's first controlled step (t = 1) against later
steps, and for in-distribution vs out-of-distribution setpoint requests (|sp - s| above the data's step_p95).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

# --------------------------------------------------------------------------------------------------------
# Recipes. BASE is the best-so-far; each variant changes one thing from the one it names.

BASE = {
    "data": dict(topology="independent", grid=8, family="gain", runs=512, plants=16, steps=50,
                 policy="setpoint", scenario="varying", noise=0.3),
    "train": dict(mode="fixed-target", preset="tiny", steps=1000, lr=1e-3, batch_size=64, target="auto",
                  history=0),
    "ctl": dict(sampler="ddim", steps=10, samples=1, governor=False),
}

VARIANTS = {
    "base": {},
    # data
    "random_data": {"data": dict(policy="random"), "train": dict(target="s_next")},
    "noise0.1": {"data": dict(noise=0.1)},
    "noise0.5": {"data": dict(noise=0.5)},
    "scen_constant": {"data": dict(scenario="constant")},
    # channel s_next
    "target_s_next": {"train": dict(target="s_next")},
    "target_mix": {"train": dict(target="mix")},
    # optimisation
    "lr1e-4": {"train": dict(lr=1e-4)},
    "steps300": {"train": dict(steps=300)},
    "steps2500": {"train": dict(steps=2500)},
    # controller
    "gov_on": {"ctl": dict(governor=True)},
    "k5": {"ctl": dict(samples=5)},
    "ddim50": {"ctl": dict(steps=50)},
    # first-order family
    "fo_h0": {"data": dict(family="first-order")},
    "fo_h2": {"data": dict(family="first-order"), "train": dict(history=2)},
    "fo_small": {"data": dict(family="first-order"), "train": dict(preset="small")},
}


def recipe(name: str, base: dict | None = None, extra: dict | None = None) -> dict:
    r = json.loads(json.dumps(base or BASE))
    for part, over in VARIANTS[name].items():
        r[part].update(over)
    for part, over in (extra or {}).items():
        r[part].update(over)
    return r


def _hash(d: dict) -> str:
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]


# --------------------------------------------------------------------------------------------------------

def make_data(work: Path, data: dict, seed: int) -> Path:
    from datagen.generate import GenerateConfig, generate

    key = dict(data, seed=seed)
    out = work / "data" / f"{_hash(key)}.h5"
    if not out.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        generate(GenerateConfig(out=str(out), overwrite=True, **key))
    return out


def make_model(work: Path, data_path: Path, train: dict, seed: int, log) -> Path:
    from diffusion.train import TrainConfig, train as train_fn

    key = dict(train, seed=seed, data=data_path.name)
    out = work / "models" / _hash(key)
    if not (out / "run.json").exists():
        out.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        res = train_fn(TrainConfig(data=str(data_path), out=str(out), seed=seed, val_every=max(1, train["steps"] // 5),
                                   checkpoint_every=10**9, progress=False, device="cpu", **train))
        log(f"  trained {out.name}: {res.step} steps in {time.perf_counter() - t0:.0f} s, loss {res.train_loss:.4g}, "
            f"val {'n/a' if res.val_loss is None else format(res.val_loss, '.4g')}")
    return out


def loss_curve(run_dir: Path) -> list:
    rows = [json.loads(l) for l in (run_dir / "metrics.jsonl").read_text().splitlines() if l.strip()]
    pts = [r for r in rows if r.get("val_loss") is not None]
    return [(r["step"], round(r["train_loss"], 4) if r.get("train_loss") is not None else None,
             round(r["val_loss"], 4)) for r in pts]


class Diagnosed:
    """Wraps a DDPM controller; records the oracle's action for the same state and setpoint at every step."""

    needs_state = True

    def __init__(self, ctl, plant=None, store=None):
        self.ctl, self.plant, self.store, self.t = ctl, plant, store if store is not None else [], 0

    def for_plant(self, plant):
        return Diagnosed(self.ctl, plant, self.store)

    def reset(self, batch):
        self.ctl.reset(batch)
        self.t = 0

    def observe(self, x):
        self.x = np.asarray(x)

    def act(self, s_prev, a_prev, s, sp):
        from datagen.policies import oracle_action

        self.t += 1
        a = self.ctl.act(s_prev, a_prev, s, sp)
        ao = oracle_action(self.plant, self.x, np.asarray(sp, np.float64))
        far = np.abs(sp - s) > float(self.ctl.step_p95 or np.inf)
        self.store.append((self.t, a.ravel(), ao.ravel(), far.ravel()))
        return a


def _corr(a, b):
    return float(np.corrcoef(a, b)[0, 1]) if a.size > 2 and a.std() > 0 and b.std() > 0 else float("nan")


def diagnose(store) -> dict:
    first = [(a, o) for t, a, o, f in store if t == 1]
    later = [(a, o, f) for t, a, o, f in store if t > 1]
    A1, O1 = (np.concatenate(x) for x in zip(*first))
    A, O, F = (np.concatenate(x) for x in zip(*later))
    return {"corr_first_step": _corr(A1, O1), "corr_later": _corr(A, O),
            "corr_later_in_dist": _corr(A[~F], O[~F]), "corr_later_out_dist": _corr(A[F], O[F]),
            "share_out_dist": float(F.mean()),
            "prec5_later": float(np.mean(np.abs(A - O) <= 0.1)), "sign_later": float(np.mean(np.sign(A) == np.sign(O)))}


def evaluate(r: dict, run_dirs: list[Path], args, log, baselines: dict | None = None) -> dict:
    from diffusion import DiffusionController
    from eval.baselines import BangBangController, OracleController
    from eval.closedloop import ClosedLoopConfig, compare, heldout_plants

    d = r["data"]
    plants = heldout_plants(d["topology"], d["grid"], d["family"], n=args.plants, seed=0)
    cfg = ClosedLoopConfig(episodes=args.episodes, T=args.T, seed=0)
    per_seed, diags = [], []
    for i, rd in enumerate(run_dirs):
        ctl = DiffusionController.from_pretrained(str(rd), seed=i, **r["ctl"])
        store = []
        ctls = {"ddpm": Diagnosed(ctl, store=store) if args.diagnose else ctl}
        if i == 0:
            ctls.update(baselines or {"bang-bang": BangBangController()})
        ctls["oracle"] = OracleController()
        cmp = compare(ctls, plants, cfg)
        per_seed.append(cmp.to_dict())
        if args.diagnose:
            diags.append(diagnose(store))
    return {"per_seed": per_seed, "diagnosis": diags}


def summarise(res: dict) -> dict:
    out = {}
    for sc in res["per_seed"][0]:
        vals = [ps[sc]["ddpm"]["median_band_reward"] for ps in res["per_seed"]]
        rats = [ps[sc]["ddpm"]["ratio_to_oracle"] for ps in res["per_seed"]]
        out[sc] = {"ddpm": vals, "ratio": rats, "oracle": res["per_seed"][0][sc]["oracle"]["median_band_reward"]}
        for b, v in res["per_seed"][0][sc].items():
            if b not in ("ddpm", "oracle"):
                out[sc][b] = v["median_band_reward"]
    return out


def _fmt_seeds(v):
    return " / ".join(f"{x:.3f}" for x in v)


def run_variant(name: str, args, log, base=None) -> dict:
    r = recipe(name, base)
    t0 = time.perf_counter()
    runs = []
    for s in args.seeds:
        data = make_data(args.work, r["data"], s)
        runs.append(make_model(args.work, data, r["train"], s, log))
    res = evaluate(r, runs, args, log)
    summ = summarise(res)
    out = {"name": name, "recipe": r, "seeds": list(args.seeds), "summary": summ, "loss_curves":
           {str(s): loss_curve(rd) for s, rd in zip(args.seeds, runs)}, "diagnosis": res["diagnosis"],
           "eval": {"plants": args.plants, "episodes": args.episodes, "T": args.T, "episode_seed": 0},
           "per_seed": res["per_seed"], "seconds": time.perf_counter() - t0}
    path = ROOT / "data" / "results" / f"study_{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    for ps in out["per_seed"]:
        for sc in ps.values():
            for c in sc.values():
                c.pop("band_rewards", None)
    path.write_text(json.dumps(out, indent=1))
    row = " | ".join(f"{np.median(summ[sc]['ddpm']):.3f} ({np.median(summ[sc]['ratio']):.2f}) [{_fmt_seeds(summ[sc]['ddpm'])}]"
                     for sc in ("zero", "constant", "varying"))
    log(f"| {name} | {row} | {out['seconds']:.0f} s |")
    if res["diagnosis"]:
        log("  diagnosis: " + json.dumps(res["diagnosis"]))
    return out


# --------------------------------------------------------------------------------------------------------

def final_table(args, log):
    """Every topology x mode with the best recipe, against every baseline (README results)."""
    from diffusion import DiffusionController
    from eval.closedloop import ClosedLoopConfig, compare, heldout_plants
    from eval.tables import baseline_controllers, tracking_table

    r0 = recipe(args.best) if args.best in VARIANTS else recipe("base")
    tables = {}
    for topo in args.topologies:
        r = json.loads(json.dumps(r0))
        r["data"]["topology"] = topo
        data = make_data(args.work, r["data"], args.seeds[0])
        ctls = {}
        for mode in args.modes:
            tr = dict(r["train"], mode=mode)
            rd = make_model(args.work, data, tr, args.seeds[0], log)
            ctls[f"ddpm-{mode}"] = DiffusionController.from_pretrained(str(rd), seed=0, **r["ctl"])
        base, tunings = baseline_controllers(r["data"]["family"], topo, r["data"]["grid"], seed=0)
        ctls.update(base)
        plants = heldout_plants(topo, r["data"]["grid"], r["data"]["family"], n=args.plants, seed=0)
        cmp = compare(ctls, plants, ClosedLoopConfig(episodes=args.episodes, T=args.T, seed=0),
                      progress=lambda s: log(f"  {topo} {s}"))
        t = tracking_table(cmp, title=f"{topo} `{r['data']['family']}`, N = {r['data']['grid']}: median band reward "
                           f"(ratio to oracle), {args.plants} held-out plants x {args.episodes} episodes, T = {args.T}")
        log(t.markdown())
        tables[topo] = {"table": t.to_dict(), "markdown": t.markdown(), "tunings": tunings}
        path = ROOT / "data" / "results" / f"final_tables_{'_'.join(args.topologies)}.json"
        path.write_text(json.dumps({"recipe": r0, "seed": args.seeds[0], "tables": tables}, indent=1, default=str))
    return tables


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("variants", nargs="*", help="variant names (see --list)")
    p.add_argument("--list", action="store_true")
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--plants", type=int, default=2)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "study")
    p.add_argument("--diagnose", action="store_true")
    p.add_argument("--table", action="store_true", help="final table: topologies x modes x baselines")
    p.add_argument("--best", default="base", help="variant used for --table")
    p.add_argument("--topologies", nargs="+", default=["mimo", "independent", "diffusion", "random"])
    p.add_argument("--modes", nargs="+", default=["full", "fixed-target", "noisy-target"])
    p.add_argument("--set", action="append", default=[], metavar="PART.KEY=JSON",
                   help="override the base recipe, e.g. train.steps=1500 or ctl.governor=true")
    args = p.parse_args(argv)
    for s in args.set:
        k, v = s.split("=", 1)
        part, key = k.split(".")
        BASE[part][key] = json.loads(v)
    if args.list:
        for k, v in VARIANTS.items():
            print(f"{k:14s} {json.dumps(v)}")
        return 0
    log = lambda s: print(s, flush=True)
    if args.table:
        final_table(args, log)
        return 0
    log("| variant | zero | constant | varying | wall |\n|---|---|---|---|---|")
    for v in args.variants:
        if v not in VARIANTS:
            p.error(f"unknown variant {v!r}")
        run_variant(v, args, log)
    return 0


if __name__ == "__main__":
    sys.exit(main())
