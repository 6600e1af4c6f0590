"""Command line of stage 3.

    python -m eval report --model runs/x --data data/y.h5 --out reports/x   # report.html + metrics.json
    python -m eval demo [--out reports/demo]       # generate -> train tiny -> evaluate -> report (README's main command)
    python -m eval bench [--quick] [--only build,datagen,train,control,closedloop] [--out bench.json]
"""

from __future__ import annotations

import argparse
import sys

from datagen.cli_errors import run_cli
from datagen.schema import InputError

__all__ = ["main"]


def _bench(args) -> int:
    from .bench import STAGES, run_all

    stages = args.only.split(",") if args.only else list(STAGES)
    run_all(stages, quick=args.quick, out=args.out)
    return 0


def _report(args) -> int:
    from .evaluate import ReportConfig, build_report

    cfg = ReportConfig.from_args(args)
    page = build_report(cfg)
    print(page)
    return 0


def _demo(args) -> int:
    from .demo import DemoConfig, run_demo

    page = run_demo(DemoConfig(out=args.out, seed=args.seed, train_steps=args.train_steps))
    print(page)
    return 0


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as ``InputError``: one line on stderr and exit code 2, not argparse's usage block."""

    def error(self, message: str):
        raise InputError(f"{self.prog}: {message} (see --help)")


def build_parser() -> argparse.ArgumentParser:
    p = _OneLineParser(prog="python -m eval", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=_OneLineParser)

    b = sub.add_parser("bench", help="benchmarks of DESIGN §7 (JSON + table)")
    b.add_argument("--quick", action="store_true", help="small sizes (README: the measured time)")
    b.add_argument("--only", default=None, help="comma-separated stages: build,datagen,train,control,closedloop")
    b.add_argument("--out", default=None, help="write the JSON here")
    b.set_defaults(func=_bench)

    r = sub.add_parser("report", help="evaluate models and write report.html + metrics.json")
    try:
        from .evaluate import add_report_arguments

        add_report_arguments(r)
    except ImportError:  # evaluation module not built yet
        pass
    r.set_defaults(func=_report)

    d = sub.add_parser("demo", help="the whole toolkit on the small embedded default")
    d.add_argument("--out", default="reports/demo", help="folder for data, model and report")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--train-steps", type=int, default=None, help="override the demo's training steps")
    d.set_defaults(func=_demo)
    return p


def _main(argv):
    args = build_parser().parse_args(argv)
    return args.func(args)


def main(argv: list[str] | None = None) -> int:
    return run_cli(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
