"""Student vs teacher in closed loop (issue 13): generate -> train teacher -> distill -> compare on the TEST split.

    nice -n 10 python scripts/distill_study.py --out data/results/distill_closedloop.json [--plants 4]

Recipe (the README's best recipe, one training seed): independent ``gain`` N = 8, setpoint-policy data (512 runs x
50 steps, 16 plants, varying setpoints, noise 0.3, seed 0), teacher ``tiny`` fixed-target with hindsight
``s_next``, 1000 steps at lr 1e-3; student ``python -m diffusion distill`` (median of 5 DDIM-10 teacher samples,
2048 labelled windows, 1000 steps at lr 1e-3). Closed loop on the test split of issue 11 (held-out plant seed 2,
episode seed 2): teacher DDIM-10 k = 5 (the reference), teacher DDIM-10 k = 1, the student with its defaults
(1 pass), and the oracle; median band reward per scenario and its ratio to the teacher's, plus the seconds each
controller spent. Everything is cached under --work by step.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = dict(topology="independent", grid=8, family="gain", runs=512, plants=16, steps=50, policy="setpoint",
            scenario="varying", noise=0.3, seed=0)
TRAIN = dict(mode="fixed-target", preset="tiny", steps=1000, lr=1e-3, target="s_next", seed=0)
DISTILL = dict(steps=1000, lr=1e-3, pool=2048, teacher_steps=10, teacher_samples=5, seed=0)


def _write(out: Path, res: dict) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(res, indent=1) + "\n")
    tmp.replace(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "distill_study")
    p.add_argument("--out", type=Path, default=ROOT / "data" / "results" / "distill_closedloop.json")
    p.add_argument("--plants", type=int, default=2)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--scenarios", default="constant,varying,zero")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from datagen.generate import GenerateConfig, generate
    from datagen.provenance import git_commit, package_versions
    from diffusion import DiffusionController
    from diffusion.distill import DistillConfig, distill
    from diffusion.run import cached_run_options, clear_run
    from diffusion.train import TrainConfig, train
    from eval.closedloop import ClosedLoopConfig, heldout_plants
    from eval.compare import compare

    log = lambda m: print(time.strftime("%H:%M:%S"), m, flush=True)  # noqa: E731
    args.work.mkdir(parents=True, exist_ok=True)
    data, teacher, student = args.work / "data.h5", args.work / "teacher", args.work / "student"
    timings = {}
    if not data.exists():
        t0 = time.process_time()
        generate(GenerateConfig(out=str(data), overwrite=True, **DATA))
        timings["datagen_cpu_s"] = time.process_time() - t0
    todo = cached_run_options(teacher)  # None: trained; a killed training (run.json "complete": false) resumes
    if todo is not None:
        t0 = time.process_time()
        train(TrainConfig(data=str(data), out=str(teacher), val_every=200, checkpoint_every=10**9, progress=False,
                          device="cpu", **todo, **TRAIN))
        timings["teacher_train_cpu_s"] = time.process_time() - t0
        log(f"teacher trained ({timings['teacher_train_cpu_s']:.0f} CPU s)")
    todo = cached_run_options(student)
    if todo is not None:
        if todo.pop("overwrite", False):
            clear_run(student)
        t0 = time.process_time()
        r = distill(DistillConfig(**todo, model=str(teacher), data=str(data), out=str(student), checkpoint_every=500,
                                  val_every=250, progress=False, device="cpu", **DISTILL))
        timings["distill_cpu_s"] = time.process_time() - t0
        timings["label_s"] = r.label_seconds
        log(f"student distilled: val |a - a_teacher| {r.val_action_mae:.4f}, labels {r.label_seconds:.0f} s, "
            f"{timings['distill_cpu_s']:.0f} CPU s")
    split = dict(plant_seed=2, episode_seed=2, name="test")
    plants = heldout_plants("independent", 8, "gain", n=args.plants, seed=split["plant_seed"])
    cfg = ClosedLoopConfig(episodes=args.episodes, T=args.T, seed=split["episode_seed"])
    ctls = {
        "student-1pass": DiffusionController.from_pretrained(student),
        "teacher-ddim10-k5": DiffusionController.from_pretrained(teacher, sampler="ddim", steps=10, samples=5),
        "teacher-ddim10-k1": DiffusionController.from_pretrained(teacher, sampler="ddim", steps=10, samples=1),
    }
    student_meta = json.loads((student / "run.json").read_text())
    table, seconds = {}, {}
    for scenario in args.scenarios.split(","):  # one scenario at a time, the JSON rewritten after each
        cmp = compare(ctls, plants, replace(cfg, scenarios=(scenario,)), progress=log)
        part = cmp.to_dict()[scenario]
        ref = part["teacher-ddim10-k5"]["median_band_reward"]
        for c in part:
            part[c]["ratio_to_teacher"] = part[c]["median_band_reward"] / ref if ref > 0 else None
            seconds[c] = seconds.get(c, 0.0) + cmp.results[scenario][c].seconds
        table[scenario] = part
        res = {
            "what": "distilled one-pass student vs its teacher (DDIM-10, median of k = 5) in closed loop, test split",
            "split": split, "plants": args.plants, "episodes": args.episodes, "T": args.T, "training_seeds": [0],
            "published_protocol_met": False,
            "size_note": (f"{args.plants} test plants x {args.episodes} episodes, ONE training seed (0) of teacher and "
                          f"student: below issue 11's published protocol (>= 8 plants x 16 episodes, >= 3 seeds); "
                          f"no recipe was tuned for the student (one recipe, chosen before measuring)"),
            "recipe": {"data": DATA, "train": TRAIN, "distill": DISTILL},
            "results": table, "controller_seconds": seconds,
            "unet_passes_per_act": {"student-1pass": 1, "teacher-ddim10-k5": 50, "teacher-ddim10-k1": 10, "oracle": 0},
            "student_val_action_mae": student_meta["distill"]["val_action_mae"], "timings": timings,
            "versions": package_versions(), "git_commit": git_commit(),
        }
        _write(args.out, res)
    from diffusion.distill_report import render_distill_closedloop

    print(render_distill_closedloop(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
