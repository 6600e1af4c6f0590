"""Issue 18's measurement: a DDPM trained on ``random``-family independent grids, with no plant knowledge, against
the one-step oracle, PID / bang-bang given the gain's sign and the model-free RLS baseline, on held-out cells.

    export OMP_NUM_THREADS=1
    nice -n 10 python scripts/random_family.py --seeds 0 1 2 --steps 600      # ~14 CPU-min
    python -c "import json; from eval.random_family import render_random_family as r; \\
               print(r(json.load(open('data/results/random_family.json'))))"

Declared setting (affordable on 2 shared cores): N = 8, independent topology, ``random`` family (order <= 3,
|gain| log-uniform 0.07-20, mixed sign, feedthrough share 1/6, dt 0.1); data = the ``setpoint`` policy
(oracle + noise 0.3, varying setpoints; 512 runs x 50 steps on 16 training plants, seed 0); tiny preset,
``fixed-target``, hindsight ``s_next`` target, history 2, ``--steps`` training steps at lr 1e-3, one model per
training seed; controller DDIM-10, 1 sample, the episode-start probe (``eval.adaptive.ProbeController``).
Test split of issue 11: held-out plants seed 2, episode seed 2, T = 50. PID gains are tuned on training
plants (``eval.tuning.tune``, validation protocol: training-plant seed 1); PID and bang-bang read the sign
(and PID the reach) of each cell's gain off the plant; the DDPM and RLS read nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CELL_OPTIONS = {"max_order": 3, "gain_range": [0.07, 20.0], "sign": "mixed", "feedthrough": 1 / 6}
DATA = dict(topology="independent", grid=8, family="random", runs=512, plants=16, steps=50, policy="setpoint",
            scenario="varying", noise=0.3, dt=0.1, max_order=3, gain_range=(0.07, 20.0), sign="mixed",
            feedthrough=1 / 6)
TRAIN = dict(mode="fixed-target", preset="tiny", lr=1e-3, batch_size=64, target="s_next", history=2)
TEST_SEED = 2


def bootstrap(per_seed: list[np.ndarray], oracle: list[np.ndarray], n: int = 1000, seed: int = 0) -> dict:
    """Mean over seeds of the median band reward (and of its ratio to the oracle's median), 95% intervals.

    Resamples episodes (the same indices for the controller and the oracle, per seed).
    """
    rng = np.random.default_rng(seed)
    vals, ratios = [], []
    for _ in range(n):
        m, r = [], []
        for b, o in zip(per_seed, oracle):
            i = rng.integers(0, b.size, b.size)
            m.append(np.median(b[i]))
            r.append(np.median(b[i]) / np.median(o[i]))
        vals.append(np.mean(m))
        ratios.append(np.mean(r))
    mean = float(np.mean([np.median(b) for b in per_seed]))
    ratio = float(np.mean([np.median(b) / np.median(o) for b, o in zip(per_seed, oracle)]))
    return {"mean": mean, "ci95": [float(v) for v in np.percentile(vals, [2.5, 97.5])],
            "ratio": ratio, "ratio_ci95": [float(v) for v in np.percentile(ratios, [2.5, 97.5])],
            "per_seed": [float(np.median(b)) for b in per_seed]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "data/results/random_family.json"))
    p.add_argument("--work", default=str(ROOT / "runs/random_family"))
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=600, help="training steps per model")
    p.add_argument("--plants", type=int, default=8)
    p.add_argument("--episodes", type=int, default=16)
    args = p.parse_args(argv)

    import torch

    from datagen.generate import GenerateConfig, generate
    from datagen.outputs import atomic_path
    from datagen.provenance import provenance
    from diffusion import DiffusionController
    from diffusion.train import TrainConfig, train
    from eval.adaptive import ProbeController, RLSController
    from eval.baselines import BangBangController, OracleController, ZeroController
    from eval.closedloop import ClosedLoopConfig, heldout_plants
    from eval.compare import compare
    from eval.tuning import tune

    torch.set_num_threads(1)
    # provenance taken now, at the start: the commit whose code this run imported
    prov = provenance(0, {"cell_options": CELL_OPTIONS, "steps": args.steps, "seeds": args.seeds})
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    log = lambda m: print(f"[{time.perf_counter() - t_start:6.0f} s] {m}", flush=True)  # noqa: E731

    data = work / "train.h5"
    if not data.exists():
        generate(GenerateConfig(out=str(data), seed=0, overwrite=True, **DATA))
    log(f"data {data}")
    runs = []
    for s in args.seeds:
        out = work / f"ddpm_seed{s}"
        if not (out / "run.json").exists():
            train(TrainConfig(data=str(data), out=str(out), seed=s, steps=args.steps, val_every=max(1, args.steps // 4),
                              checkpoint_every=10**9, progress=False, device="cpu", **TRAIN))
        runs.append(out)
        log(f"trained {out}")
    pid = tune("pid", "random", "independent", 8, seed=1, plant_kwargs={"cell_options": CELL_OPTIONS})
    log(f"pid tuned {pid.params} (training plants, score {pid.score:.3f})")

    plants = heldout_plants("independent", 8, "random", n=args.plants, seed=TEST_SEED, cell_options=CELL_OPTIONS)
    cfg = ClosedLoopConfig(episodes=args.episodes, T=50, seed=TEST_SEED)
    baselines = {"zero": ZeroController(), "bang-bang (sign given)": BangBangController(),
                 "pid (sign, reach given)": pid.controller(), "rls (model-free)": RLSController(),
                 "oracle": OracleController()}
    base = compare(baselines, plants, cfg, progress=log)
    ddpm = []
    for s, run in zip(args.seeds, runs):
        ctl = ProbeController(DiffusionController.from_pretrained(run, sampler="ddim", steps=10, samples=1, seed=s),
                              amplitude=0.5, name="ddpm")
        ddpm.append(compare({"ddpm": ctl, "oracle": OracleController()}, plants, cfg, progress=log))

    scen = {}
    for sc in cfg.scenarios:
        orc = base.results[sc]["oracle"].band
        rows = {"ddpm (no plant knowledge)": bootstrap([c.results[sc]["ddpm"].band for c in ddpm],
                                                       [c.results[sc]["oracle"].band for c in ddpm])}
        for name in baselines:
            rows[name] = bootstrap([base.results[sc][name].band], [orc])
        scen[sc] = rows
    result = {
        "section": "random_family",
        "setting": {"data": {k: (list(v) if isinstance(v, tuple) else v) for k, v in DATA.items()},
                    "train": dict(TRAIN, steps=args.steps), "seeds": args.seeds,
                    "controller": {"sampler": "ddim", "steps": 10, "samples": 1, "probe": 0.5},
                    "pid": pid.to_dict()},
        "protocol": {
            "split": "test", "plant_seed": TEST_SEED, "episode_seed": TEST_SEED, "plants": args.plants,
            "episodes": args.episodes, "T": 50, "training_seeds": len(args.seeds),
            "statistic": "mean over training seeds of the median band reward (eq. 8, 0.1 outside the band); "
                         "ratio to the one-step oracle's median on the same episodes; 95% bootstrap over episodes",
            "met": [f"test split (plant seed {TEST_SEED}, episode seed {TEST_SEED})",
                    f"{args.plants} held-out plants x {args.episodes} episodes, T = 50",
                    f"{len(args.seeds)} training seeds of the DDPM (baselines are deterministic: one run)"],
            "not_met": ["recipe chosen without a validation sweep (one affordable recipe, declared in advance)",
                        "tiny preset, short training and 1 DDIM-10 sample: an affordable setting, not a tuned one"]
                       + ([f"only {len(args.seeds)} training seeds (protocol: >= 3), for the CPU budget"]
                          if len(args.seeds) < 3 else []),
        },
        "scenarios": scen,
        "seconds": time.perf_counter() - t_start,
        **prov,
    }
    out = Path(args.out)
    tmp = atomic_path(out)
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, out)
    from eval.random_family import render_random_family

    print(render_random_family(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
