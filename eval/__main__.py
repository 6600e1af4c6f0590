"""Command line of stage 3.

    python -m eval report --model runs/x --data data/y.h5 --out reports/x   # report.html + metrics.json
    python -m eval demo [--out reports/demo]       # generate -> train tiny -> evaluate -> report (README's main command)
    python -m eval study --split {validation,test} [--seeds 0 1 2] [--plants 8] --out data/results/x.json
    python -m eval render [--check]                 # README tables from committed JSON
    python -m eval reference --N 16 --out data/eval_reference_N16.json
    python -m eval bench [--quick] [--only build,datagen,train,control,closedloop] [--out bench.json]
    python -m eval serve --controller {ddpm,rls,pid,bang-bang,zero} [--model RUN] [--gain G]   # JSON lines
        [--estimator {none,arx22,exact}]
"""

from __future__ import annotations

import argparse
import sys

from datagen.cli_errors import run_cli
from datagen.errors import InputError

__all__ = ["main"]


def _bench(args) -> int:
    from .bench import DEFAULT_STAGES, run_all

    stages = args.only.split(",") if args.only else list(DEFAULT_STAGES)
    run_all(stages, quick=args.quick, out=args.out, merge=args.merge)
    return 0


def _report(args) -> int:
    from .evaluate import ReportConfig, build_report

    cfg = ReportConfig.from_args(args)
    page = build_report(cfg)
    print(page)
    return 0


def _study(args) -> int:
    from .protocol import Protocol
    from .study import StudyConfig, run_study

    split = lambda v: tuple(x for x in v.split(",") if x) if v else ()  # noqa: E731
    proto = Protocol(split=args.split, n_plants=args.plants, episodes=args.episodes, training_seeds=tuple(args.seeds),
                     T=args.T, scenarios=split(args.scenarios), n_boot=args.n_boot)
    cfg = StudyConfig(out=args.out, work=args.work, name=args.name, topology=args.topology, N=args.N,
                      family=args.family, data_runs=args.data_runs, data_plants=args.data_plants,
                      data_steps=args.data_steps, policy=args.policy, data_scenario=args.data_scenario,
                      noise=args.noise, noise_low=args.noise_low, mode=args.mode, preset=args.preset, train_steps=args.train_steps, lr=args.lr,
                      lr_schedule=args.lr_schedule,
                      batch_size=args.batch_size, target=args.target, history=args.history, opening=args.opening,
                      first_weight=args.first_weight, prediction=args.prediction,
                      sampler=args.sampler, sampler_steps=args.sampler_steps, samples=args.samples, init_noise=args.init_noise,
                      combine=args.combine,
                      governor=args.governor, setpoint_lead=args.setpoint_lead, still_approach=args.still_approach,
                      first_approach=args.first_approach,
                      tiling=args.tiling,
                      models=split(args.model), baselines=split(args.baselines), protocol=proto,
                      allow_train_data=args.allow_train_data, recipe_choice=args.recipe_choice,
                      workers=args.workers)
    run_study(cfg, log=lambda m: print(m, flush=True))
    return 0


def _add_study_arguments(s) -> None:
    from datagen.setpoints import ALL_SCENARIOS

    from .protocol import SPLITS
    from .study import StudyConfig

    D = StudyConfig.__dataclass_fields__
    d = lambda k: D[k].default  # noqa: E731
    s.add_argument("--split", required=True, choices=tuple(SPLITS),
                   help="validation (plant and episode seed 1), validation2 (seed 3), validation3 (seed 4) or "
                        "validation4 (seed 5; fresh ones for later rounds): choose "
                        "recipes (out file must say 'validation'); test (seed 2): report")
    s.add_argument("--out", required=True, help="results JSON")
    s.add_argument("--work", default=d("work"), help="cache of training files and runs")
    s.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (protocol: >= 3)")
    s.add_argument("--plants", type=int, default=8, help="held-out plants (protocol: >= 8)")
    s.add_argument("--episodes", type=int, default=16, help="episodes per plant (protocol: 16)")
    s.add_argument("--T", type=int, default=50, help="steps per episode (protocol: 50)")
    s.add_argument("--scenarios", default=",".join(ALL_SCENARIOS), help="comma-separated setpoint scenarios")
    s.add_argument("--n-boot", type=int, default=2000, help="bootstrap replicates")
    s.add_argument("--model", default=None, help="trained run folders, comma-separated, one per seed (no training)")
    s.add_argument("--baselines", default=",".join(d("baselines")), help="comma-separated: zero,random,bang-bang,pid,lqr,five-channel-limit (the last: mimo grids of gain cells, eval.info_limit)")
    s.add_argument("--name", default=d("name"), help="name of the DDPM column")
    s.add_argument("--topology", default=d("topology"))
    s.add_argument("--N", type=int, default=d("N"), help="grid side")
    s.add_argument("--family", default=d("family"))
    s.add_argument("--data-runs", type=int, default=d("data_runs"))
    s.add_argument("--data-plants", type=int, default=d("data_plants"))
    s.add_argument("--data-steps", type=int, default=d("data_steps"))
    s.add_argument("--policy", default=d("policy"))
    s.add_argument("--data-scenario", default=d("data_scenario"))
    s.add_argument("--noise", type=float, default=d("noise"))
    s.add_argument("--noise-low", type=float, default=d("noise_low"),
                   help="training file: each run's exploration noise drawn uniform in [noise-low, noise] (default: all at noise)")
    s.add_argument("--mode", default=d("mode"))
    s.add_argument("--preset", default=d("preset"))
    s.add_argument("--train-steps", type=int, default=d("train_steps"))
    s.add_argument("--lr", type=float, default=d("lr"))
    s.add_argument("--lr-schedule", choices=("constant", "cosine"), default=d("lr_schedule"),
                   help="after warm-up: constant lr, or half a cosine down to 0 at --train-steps (default constant)")
    s.add_argument("--batch-size", type=int, default=d("batch_size"))
    s.add_argument("--target", default=d("target"))
    s.add_argument("--history", type=int, default=d("history"))
    s.add_argument("--opening", action="store_true",
                   help="with --history: train also on each run's first H windows, the steps before its start "
                        "filled as the controller fills them")
    s.add_argument("--first-weight", type=int, default=d("first_weight"),
                   help="train on each run's first window (the controller's first call when H = 0 or with --opening) "
                        "this many times per epoch (default 1)")
    s.add_argument("--prediction", choices=("epsilon", "sample", "v_prediction"), default=d("prediction"),
                   help="what the UNet predicts (default epsilon)")
    s.add_argument("--sampler", default=d("sampler"))
    s.add_argument("--sampler-steps", type=int, default=d("sampler_steps"))
    s.add_argument("--samples", type=int, default=d("samples"))
    s.add_argument("--combine", choices=("median", "cautious"), default=d("combine"),
                   help="how --samples > 1 make one action: their median (default), or cautious: their mean "
                        "weighted by 1 / a_i^2, bolder samples counting less")
    s.add_argument("--init-noise", type=float, default=d("init_noise"),
                   help="scale of the sampler's starting noise (0: deterministic DDIM from the prior's mean)")
    s.add_argument("--governor", action="store_true")
    s.add_argument("--setpoint-lead", type=float, default=d("setpoint_lead"),
                   help="ask the learned controller for sp + lead (sp - previous sp), lead in [0, 2] (default 0: none)")
    s.add_argument("--still-approach", type=float, default=d("still_approach"),
                   help="where a cell's setpoint is still (and at the first call) ask the learned controller for "
                        "s + k (sp - s), k in (0, 1] (default 1: the setpoint)")
    s.add_argument("--first-approach", type=float, default=d("first_approach"),
                   help="at an episode's first call ask the learned controller for s + k (sp - s), k in (0, 2] "
                        "(default: --still-approach applies there too)")
    s.add_argument("--tiling", action="store_true",
                   help="a --model trained on a smaller grid controls --N tiled with its trained size (else whole grid)")
    s.add_argument("--workers", type=int, default=1, help="worker processes (train per seed, then one job per seed and scenario)")
    s.add_argument("--allow-train-data", action="store_true",
                   help="evaluate even on plants a model trained on (recorded in the JSON)")
    s.add_argument("--recipe-choice", default="", help="where the recipe was chosen (stored in the JSON)")


def _reference(args) -> int:
    from datagen.outputs import write_json

    from .tables import reference

    fams = tuple(f for f in args.families.split(",") if f)
    r = reference(fams, args.topology, args.N, n_plants=args.plants, episodes=args.episodes, T=args.T, seed=args.seed,
                  progress=lambda m: print(m, flush=True))
    write_json(args.out, r)
    print(r["markdown"])
    print(f"wrote {args.out}")
    return 0


def _render(args) -> int:
    from .render import render_file

    return render_file(args.readme, check=args.check)


def _demo(args) -> int:
    from .demo import QUICK, DemoConfig, run_demo

    sizes = dict(QUICK) if args.quick else {}
    if args.train_steps is not None:
        sizes["train_steps"] = args.train_steps
    page = run_demo(DemoConfig(out=args.out, seed=args.seed, **sizes))
    print(page)
    return 0


def _serve(args) -> int:
    from .serve import ServeConfig, serve

    cfg = ServeConfig(controller=args.controller, model=args.model, gain=args.gain, kp=args.kp, ki=args.ki,
                      kd=args.kd, samples=args.samples, steps=args.steps, probe=args.probe, seed=args.seed,
                      estimator=args.estimator)
    return serve(cfg)


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as ``InputError``: one line on stderr and exit code 2, not argparse's usage block."""

    def error(self, message: str):
        raise InputError(f"{self.prog}: {message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="python -m eval", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_OneLineParser)

    b = sub.add_parser("bench", help="benchmarks of generation, training, control and closed loop (JSON + table)")
    b.add_argument("--quick", action="store_true", help="small sizes (README: the measured time)")
    b.add_argument("--only", default=None, help="comma-separated stages: build,datagen,train,control,closedloop (the default), student, train-variants, ceiling")
    b.add_argument("--out", default=None, help="write the JSON here")
    b.add_argument("--merge", action="store_true",
                   help="keep the other stages of an existing --out JSON (each stage records its own commit)")
    b.set_defaults(func=_bench)

    r = sub.add_parser("report", help="evaluate models and write report.html + metrics.json")
    from .evaluate import add_report_arguments

    add_report_arguments(r)
    r.set_defaults(func=_report)

    st = sub.add_parser("study", help="a study under the results protocol (train per seed, closed loop, JSON)")
    _add_study_arguments(st)
    st.set_defaults(func=_study)

    rf = sub.add_parser("reference", help="the baselines' tracking tables (JSON for the README's reference tables)")
    rf.add_argument("--N", type=int, default=16, help="grid side")
    rf.add_argument("--families", default="gain,first-order")
    rf.add_argument("--topology", default="independent")
    rf.add_argument("--plants", type=int, default=4, help="held-out plants")
    rf.add_argument("--episodes", type=int, default=16)
    rf.add_argument("--T", type=int, default=50)
    rf.add_argument("--seed", type=int, default=0)
    rf.add_argument("--out", required=True, help="JSON file")
    rf.set_defaults(func=_reference)

    rn = sub.add_parser("render", help="rewrite README's rendered blocks from committed JSON (--check: compare)")
    rn.add_argument("--readme", default=None, help="README to render (default: the repository's README.md)")
    rn.add_argument("--check", action="store_true", help="change nothing; exit 1 when README differs from its render")
    rn.set_defaults(func=_render)

    d = sub.add_parser("demo", help="the whole toolkit on the small embedded default")
    d.add_argument("--out", default="reports/demo", help="folder for data, model and report")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--train-steps", type=int, default=None, help="override the demo's training steps")
    d.add_argument("--quick", action="store_true", help="toy sizes (tests/test_demo.py's): about a minute")
    d.set_defaults(func=_demo)

    from .serve import SERVE_CONTROLLERS, SERVE_ESTIMATORS, ServeConfig

    sd = ServeConfig()
    v = sub.add_parser("serve", help="a controller over JSON lines on stdin/stdout (eval.serve)")
    v.add_argument("--controller", default=sd.controller, metavar="{" + ",".join(SERVE_CONTROLLERS) + "}")
    v.add_argument("--model", default=None, help="run folder of a trained DDPM (--controller ddpm)")
    v.add_argument("--gain", type=float, default=None, help="plant DC gain (pid, bang-bang: its sign and size)")
    v.add_argument("--kp", type=float, default=sd.kp)
    v.add_argument("--ki", type=float, default=sd.ki)
    v.add_argument("--kd", type=float, default=sd.kd)
    v.add_argument("--samples", type=int, default=sd.samples, help="ddpm: samples per action")
    v.add_argument("--steps", type=int, default=sd.steps, help="ddpm: DDIM steps")
    v.add_argument("--probe", type=float, default=sd.probe, help="ddpm/rls: episode-start probe action")
    v.add_argument("--seed", type=int, default=sd.seed)
    v.add_argument("--estimator", default=sd.estimator, metavar="{" + ",".join(SERVE_ESTIMATORS) + "}",
                   help="ddpm: per-cell gain normalisation of a model trained on gain-normalised windows "
                        "(arx22, exact; default none: raw windows behind the probe)")
    v.set_defaults(func=_serve)
    return p


def _main(argv):
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
