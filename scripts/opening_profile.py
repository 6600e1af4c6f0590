"""Where the tracking error lies in time, per controller, on one grid and scenario (``eval.opening``; issue 12).

    python scripts/opening_profile.py --topology diffusion --family first-order --N 8 \\
        --model runs/cell_work/models/9fa24a0963 --out data/results/opening_diffusion_fo8.json
    python -m eval render                       # README block ``opening-<key>`` (eval.opening:render_opening)

Runs the one-step oracle, PID (tuned on training plants, ``eval.tables.baseline_controllers``), the zero action,
with ``--plant-blind`` the model-free RLS one-step inverse (``eval.adaptive.RLSController``, defaults), with
``--handover`` each plant-blind controller's first action followed by the oracle (``eval.opening.Handover``; with
``--gain-blind`` also the first action of a controller that lacks only the cells' gains, ``eval.opening.GainBlind``), and the given DDPM model (DDIM-10; one sample, the protocol's default, or the median of ``--samples``) closed loop on the split's held-out plants
(default the validation split: a diagnosis, not a result) with traces, and writes each one's per-step RMS error,
the split of its squared error between the opening steps and the rest, and its first action's size.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from eval.protocol import SPLITS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--topology", default="diffusion")
    p.add_argument("--family", default="first-order")
    p.add_argument("--N", type=int, default=8)
    p.add_argument("--model", required=True, help="a trained DDPM run folder (trained on another grid than --N: "
                                                 "it controls the whole grid fully convolutionally)")
    p.add_argument("--name", default="ddpm")
    p.add_argument("--split", default="validation", choices=tuple(SPLITS))
    p.add_argument("--scenario", default="zero")
    p.add_argument("--plants", type=int, default=8)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--seed", type=int, default=0, help="the DDPM sampler's seed")
    p.add_argument("--samples", type=int, nargs="+", default=[1],
                   help="one DDPM row per count: the median of this many DDIM samples per action (1: one sample)")
    p.add_argument("--init-noise", type=float, nargs="+", default=[1.0],
                   help="one DDPM row per value and --samples count: the scale of the sampler's starting noise "
                        "(0: deterministic DDIM from x_T = 0, row suffix -init0)")
    p.add_argument("--regression", default=None,
                   help="a regression run folder (python -m diffusion.regression) to profile beside the DDPM, as "
                        "`regression`: a deterministic learned controller on the same windows")
    p.add_argument("--plant-blind", action="store_true",
                   help="add `rls` (eval.adaptive.RLSController): a model-free adaptive one-step inverse that, like "
                        "the DDPM, reads nothing of the plant; where it too misses the oracle's NRMSE, the opening "
                        "is what a controller without plant knowledge pays")
    p.add_argument("--handover", action="store_true",
                   help="add, for pid, zero and each DDPM row, `<name>-then-oracle` (eval.opening.Handover): its "
                        "first action, then the oracle's; the NRMSE that plant-blind opening leaves even with "
                        "the plant known from the next call on")
    p.add_argument("--first-gains", type=float, nargs="*", default=[],
                   help="with --handover: also `p<k>-then-oracle` for each k, a first action k (sp - s) "
                        "(eval.opening.Proportional) then the oracle's: a scan for the best plant-blind "
                        "proportional opening")
    p.add_argument("--gain-blind", action="store_true",
                   help="with --handover: also `gain-blind-then-oracle`, the first action of a controller that knows "
                        "all but each cell's gain (eval.opening.GainBlind: the expected-error minimiser over the "
                        "family's gain prior) then the oracle's; one-state cells only")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    import torch

    from datagen.outputs import write_json
    from datagen.provenance import package_versions, source_state
    from diffusion.regression import load_controller
    from eval.closedloop import run_closed_loop
    from eval.opening import OPENING, error_profile, render_opening
    from eval.protocol import Protocol
    from eval.study import other_grid
    from eval.tables import baseline_controllers

    torch.set_num_threads(1)
    t0, c0 = time.perf_counter(), time.process_time()
    proto = Protocol(split=args.split, n_plants=args.plants, episodes=args.episodes, T=args.T)
    plants = proto.plants(args.topology, args.N, args.family)
    every, tunings = baseline_controllers(args.family, args.topology, args.N, seed=0)
    ctls = {"oracle": every["oracle"], "pid": every["pid"], "zero": every["zero"]}
    if args.plant_blind:
        from eval.adaptive import RLSController

        ctls["rls"] = RLSController()
    rows_of = {_row(args.name, k, z): (k, z) for z in args.init_noise for k in args.samples}
    grid = other_grid(args.model, args.N)  # a model trained on another grid: whole grid, as in eval study
    for name, (k, z) in rows_of.items():
        ctls[name] = load_controller(args.model, sampler="ddim", steps=10, samples=k, seed=args.seed, init_noise=z,
                                     **grid)
    if args.regression:
        ctls["regression"] = load_controller(args.regression, **other_grid(args.regression, args.N))
    if args.handover:
        from eval.opening import HANDED, Handover, Proportional

        firsts = {k: c for k, c in ctls.items() if k not in ("oracle", "rls")}
        firsts.update((q.name, q) for q in map(Proportional, args.first_gains))
        if args.gain_blind:
            from eval.opening import GainBlind

            firsts[GainBlind.name] = GainBlind()
        for name, first in firsts.items():
            ctls[name + HANDED] = Handover(first, every["oracle"], name=name + HANDED)
    rows = {}
    for name, ctl in ctls.items():
        r = run_closed_loop(ctl, plants, args.scenario, args.episodes, args.T, proto.seeds.episode_seed,
                            keep_traces=True, name=name)
        rows[name] = error_profile(r, plants)
        print(f"{name:10s} median NRMSE {rows[name]['median_nrmse']:.4f}", flush=True)
    doc = {"section": "opening", "config": vars(args), "split": args.split, "plant_seed": proto.seeds.plant_seed,
           "episode_seed": proto.seeds.episode_seed, "opening_steps": OPENING, "rows": rows,
           "models": {**{name: f"{args.model}, median of {k} DDIM-10 sample(s)"
                         + (f", starting noise x {z:g}" if z != 1.0 else "") for name, (k, z) in rows_of.items()},
                      **({"regression": f"{args.regression}, regression (deterministic)"} if args.regression else {})},
           "pid": tunings.get("pid", {}).get("params"),
           "seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0,
           "versions": package_versions(), **source_state()}
    write_json(args.out, doc)
    print(render_opening(doc))
    return 0


def _row(name: str, samples: int, init_noise: float) -> str:
    """A DDPM row's name: ``-k<samples>`` beyond one sample, ``-init0`` or ``-init<z>`` for a starting noise != 1
    (so the rows of earlier profiles keep their names)."""
    return (name + ("" if samples == 1 else f"-k{samples}")
            + ("" if init_noise == 1.0 else "-init0" if init_noise == 0 else f"-init{init_noise:g}"))


if __name__ == "__main__":
    sys.exit(main())
