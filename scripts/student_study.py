"""Headline study under the protocol with the one-pass distilled student (issues 11 and 13).

    nice -n 5 python scripts/student_study.py --seed S        # one training seed: data -> teacher -> student
    python scripts/student_study.py --seed S --prediction v_prediction --train-steps 600 --work runs/student_v
    python -m eval study --split test --model <student0>,<student1>,<student2> ...   # then the test split

Recipe, declared before this run (the `distill` study's recipe, never tuned on a split): the study's data recipe
(independent `gain` N = 8, setpoint policy, varying setpoints, noise 0.3, 512 runs x 50 steps on 16 plants, data
seed per training seed as `eval study` makes it), teacher `tiny` fixed-target with hindsight `s_next`, 1000
steps at lr 1e-3; student `diffusion distill` of the teacher's median of 5 DDIM-10 samples, 2048 labelled
windows, 1000 steps at lr 1e-3; beside them the regression baseline of issue 12 (``diffusion.regression``, a per-cell
MLP of ``a`` from the other channels, same file, 1000 steps at lr 1e-3, ``--target s_next``). Prints the student's
run folder; the teacher is under ``models/``, the regression baseline under ``regression/seed<S>``.

``--requests R`` labels a share R of the pool at per-cell requests in the governor's range
(``DistillConfig.requests``); its students go to ``students_req<R>/``.
``--prediction v_prediction --train-steps 600`` makes the teacher the v-prediction recipe of issue 12 (the README's
headline, chosen on the validation split); the student is distilled from it in the same way. The reference
governor is a control-time option (``governor=True``), so the same student runs with and without it.
``--preset cell --prediction v_prediction --train-steps 2000 --work runs/cell_work`` distils the per-cell denoiser
teacher of the README's cell tables (its student is a per-cell denoiser too).
"""

from __future__ import annotations

import argparse
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seed", type=int, required=True)
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "student_study")
    p.add_argument("--data-scenario", default="varying",
                   help="setpoint scenario of the training data (a variant of the recipe; the headline: varying)")
    p.add_argument("--prediction", default="epsilon", choices=("epsilon", "sample", "v_prediction"),
                   help="what the teacher's UNet predicts")
    p.add_argument("--train-steps", type=int, default=1000, help="teacher training steps")
    p.add_argument("--preset", default="tiny", help="the teacher's network preset (the student keeps it): tiny, small, cell")
    p.add_argument("--requests", type=float, default=0.0,
                   help="distill --requests: share of labelled windows at governor-range per-cell requests")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from diffusion.distill import DistillConfig, distill
    from diffusion.run import cached_run_options, clear_run
    from eval.study import StudyConfig, _data_recipe, _hash, _make_model

    cfg = StudyConfig(work=str(args.work), train_steps=args.train_steps,
                      out=str(args.work / "unused.json"), data_scenario=args.data_scenario, prediction=args.prediction,
                      preset=args.preset)
    teacher = _make_model(cfg, args.seed, print)
    data = args.work / "data" / f"{_hash(_data_recipe(cfg, args.seed))}.h5"
    student = args.work / ("students" if not args.requests else f"students_req{args.requests:g}") / f"seed{args.seed}"
    todo = cached_run_options(student)  # None: distilled; a killed distillation resumes from its checkpoint
    if todo is not None:
        if todo.pop("overwrite", False):
            clear_run(student)
        student.parent.mkdir(parents=True, exist_ok=True)
        distill(DistillConfig(**todo, model=str(teacher), data=str(data), out=str(student), steps=1000, lr=1e-3, pool=2048,
                              teacher_steps=10, teacher_samples=5, seed=args.seed, checkpoint_every=500,
                              requests=args.requests,
                              val_every=250, progress=False, device="cpu"))
    reg = args.work / "regression" / f"seed{args.seed}"
    if not (reg / "regression.json").exists():
        from diffusion.regression import RegressionConfig, train_regression

        reg.parent.mkdir(parents=True, exist_ok=True)
        train_regression(RegressionConfig(data=str(data), out=str(reg), network="mlp", steps=1000, lr=1e-3,
                                          batch_size=64, target="s_next", seed=args.seed))
    print(student)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
