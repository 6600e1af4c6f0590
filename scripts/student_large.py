"""Train small, control large (issue 12, item 2) with the headline recipe: the N = 8 students at N = 32 or 64.

    for s in 0 1 2; do python scripts/student_study.py --seed $s; done      # students, teachers, regression MLPs
    python scripts/student_large.py --split validation --N 32 --plants 2 --episodes 8 --seeds 0 \\
        --out data/results/study_gain32_student_validation.json             # whole grid vs tiled: choose here
    python scripts/student_large.py --split test --N 32 --tiling --out data/results/study_gain32_student.json

One ``eval study`` (``eval.study.run_study``) per controller set on the same held-out plants and episodes of the
split, merged into one study JSON: the students (``--model`` of the study: trained at N = 8, controlling the
N x N grid whole, fully convolutionally, or with ``--tiling`` as 8 x 8 tiles) with the baselines (zero,
bang-bang, PID, LQR; PID and LQR tuned on N x N training plants) and the oracle; then the per-cell regression
MLPs made beside them (``regression-mlp``, issue 12 item 4); optionally (``--teacher``) the teachers with
``--teacher-sampler-steps`` and ``--teacher-samples``. The oracle of every part is the same (same plants and
episodes; checked), so the ratios are comparable. On the validation split ``--variants`` evaluates both the
whole-grid and the tiled student, for the choice of the test split's setting.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _study(cfg, log):
    from eval.study import run_study

    return run_study(cfg, log=log)


def _merge(doc: dict, part: dict) -> None:
    """Add ``part``'s columns (its model and baselines) to ``doc``'s cells, after checking both ran the same oracle
    episodes; the oracle stays the last column."""
    for sc, by in part["cells"].items():
        a, b = doc["cells"][sc]["oracle"]["median_band_reward"], by["oracle"]["median_band_reward"]
        if abs(a - b) > 1e-12:
            raise RuntimeError(f"{sc}: the parts' oracles differ ({a} vs {b}); not the same episodes")
        for name, cell in by.items():
            if name != "oracle":
                doc["cells"][sc][name] = cell
        doc["cells"][sc]["oracle"] = doc["cells"][sc].pop("oracle")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--split", choices=("validation", "test"), required=True)
    p.add_argument("--N", type=int, default=32)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--plants", type=int, default=8)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--scenarios", default="zero,constant,varying,per-cell,fast")
    p.add_argument("--tiling", action="store_true", help="the students control the grid as 8 x 8 tiles")
    p.add_argument("--variants", action="store_true", help="validation: both whole-grid and tiled students")
    p.add_argument("--no-regression", action="store_true")
    p.add_argument("--recipe-choice", default="", help="how the size setting was chosen (stored in the JSON)")
    p.add_argument("--wait", action="store_true", help="run the baselines, then wait for the students to exist")
    p.add_argument("--teacher", action="store_true", help="also the teachers (DDIM, see --teacher-*)")
    p.add_argument("--teacher-sampler-steps", type=int, default=10)
    p.add_argument("--teacher-samples", type=int, default=5)
    p.add_argument("--work", type=Path, default=ROOT / "runs" / "student_study")
    p.add_argument("--data-scenario", default="varying", help="as scripts/student_study.py --data-scenario")
    p.add_argument("--name", default="ddpm-student", help="name of the students' column")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    from eval.protocol import Protocol
    from eval.study import StudyConfig, _data_recipe, _hash, _train_recipe
    from eval.study_report import study_markdown

    seeds = tuple(args.seeds)
    students = tuple(str(args.work / "students" / f"seed{s}") for s in seeds)
    recipe = StudyConfig(work=str(args.work), train_steps=1000, data_scenario=args.data_scenario)  # student_study.py's teacher recipe
    teachers = []
    for s in seeds:
        data = f"{_hash(_data_recipe(recipe, s))}.h5"
        teachers.append(str(args.work / "models" / _hash(dict(_train_recipe(recipe, s), data=data))))
    regs = tuple(str(args.work / "regression" / f"seed{s}") for s in seeds)
    proto = Protocol(split=args.split, n_plants=args.plants, episodes=args.episodes, training_seeds=seeds, T=50,
                     scenarios=tuple(args.scenarios.split(",")))
    choice = (f"declared before this run: scripts/student_study.py's students (teacher tiny fixed-target, hindsight "
              f"s_next, 1000 steps at lr 1e-3 on the N = 8 study data with {args.data_scenario} setpoints; student "
              "distilled from the teacher's median "
              "of 5 DDIM-10 samples, 2048 windows, 1000 steps), trained at N = 8 and run at N = "
              f"{args.N} {'as 8 x 8 tiles' if args.tiling else 'whole-grid'}"
              + (f"; {args.recipe_choice}" if args.recipe_choice else "")
              + "; regression-mlp: per-cell MLP on the same data, 1000 steps at lr 1e-3")
    tmp = args.work / "large_parts"
    tmp.mkdir(parents=True, exist_ok=True)
    base = StudyConfig(out=str(args.out), work=str(args.work), name=args.name, N=args.N, models=students,
                       baselines=("zero", "bang-bang", "pid", "lqr"), sampler="ddim", sampler_steps=1, samples=1,
                       tiling=args.tiling, protocol=proto, recipe_choice=choice)
    log = lambda m: print(m, flush=True)  # noqa: E731
    v = "_validation" if args.split == "validation" else ""
    tag = f"{args.out.stem.replace('_validation', '')}_{args.split}_N{args.N}"

    def part(key, cfg):
        """One study, cached in ``large_parts/`` by its config (a rerun with the same config reuses it)."""
        path = tmp / f"{tag}_{key}{v}.json"
        cfg = replace(cfg, out=str(path))
        if path.is_file():
            old = json.loads(path.read_text())
            if old.get("complete") and old["config"] == json.loads(json.dumps(cfg.to_dict())):
                log(f"reusing {path}")
                return old
        return _study(cfg, log)

    # the students first, then the regression baseline with the baselines (tuned on N x N training plants)
    while args.wait and not all((Path(m) / "run.json").is_file() for m in students):
        time.sleep(10)  # the students are still being distilled (scripts/student_study.py)
    keep = (lambda b: b) if args.no_regression else (lambda b: ())
    if args.variants:
        docs = [part("whole", replace(base, name="student-whole", tiling=False, baselines=keep(base.baselines))),
                part("tiled", replace(base, name="student-tiled", tiling=True, baselines=()))]
    else:
        docs = [part("students", replace(base, baselines=keep(base.baselines)))]
    if args.teacher:
        docs.append(part("teacher", replace(base, name="teacher", models=tuple(teachers), baselines=(),
                                            sampler_steps=args.teacher_sampler_steps, samples=args.teacher_samples)))
    while args.wait and not args.no_regression and not all((Path(m) / "regression.json").is_file() for m in regs):
        time.sleep(10)
    first = None if args.no_regression else part("regression", replace(base, name="regression-mlp", models=regs))
    doc = json.loads(json.dumps(docs[0]))
    for other in docs[1:] + ([first] if first else []):
        _merge(doc, other)
    if first:
        doc["tunings"] = first.get("tunings", {})
        for sc in doc["cells"]:  # the baselines after the regression column, as in a single study
            doc["cells"][sc] = {k: doc["cells"][sc][k] for k in
                                [*(k for k in doc["cells"][sc] if k not in first["cells"][sc]), "regression-mlp",
                                 *(k for k in first["cells"][sc] if k != "regression-mlp")]}
    parts = {d["config"]["name"]: {"config": d["config"], "models": d["models"], "cpu_seconds": d["cpu_seconds"],
                                   "git_commit": d["git_commit"]} for d in docs[1:] + ([first] if first else [])}
    doc["cpu_seconds"] = sum(d["cpu_seconds"] for d in docs + ([first] if first else []))
    doc["seconds"] = sum(d["seconds"] for d in docs + ([first] if first else []))
    doc["parts"] = parts
    doc["script"] = "scripts/student_large.py " + " ".join(argv if argv is not None else __import__("sys").argv[1:])
    doc["markdown"] = study_markdown(doc)
    from eval.tables import write_json

    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, doc)
    print(doc["markdown"])
    print(f"wrote {args.out} ({doc['seconds']:.0f} s wall, {doc['cpu_seconds']:.0f} s CPU)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
