"""Does a setpoint lead help the one-step oracle, and how far is a model's action from the oracle's? (eval.coupling)

    python scripts/coupling_diagnosis.py --out data/results/coupling_gain32.json
    python -m eval render                       # README block ``coupling-gain32`` (eval.coupling:render_coupling)

On the validation split by default: a diagnosis, not a result.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main(argv=None) -> int:
    from datagen.errors import InputError
    from datagen.outputs import atomic_path, write_json
    from datagen.provenance import provenance
    from eval.protocol import SPLITS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", action="append", default=None,
                   help="TOPOLOGY[/LABEL]=RUN_FOLDER (repeat; default: the seed-0 cell models of the N = 32 gain rows "
                        "before issue 12's round 7, and the diffusion row's models of rounds 7 and 8)")
    p.add_argument("--family", default="gain")
    p.add_argument("--N", type=int, default=32)
    p.add_argument("--split", default="validation", choices=tuple(SPLITS))
    p.add_argument("--scenario", default="fast")
    p.add_argument("--plants", type=int, default=4)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--model-lead", type=float, default=0.625)
    p.add_argument("--init-noise", type=float, default=0.0)
    p.add_argument("--out", required=True)
    a = p.parse_args(argv)
    try:
        models = dict(m.split("=", 1) for m in (a.model or [
            "diffusion=runs/cell_work/models/3335a3d253", "diffusion/per-cell-files=runs/cell_work/models/252d16f5f5",
            "diffusion/cell-nbr-per-cell-files=runs/cell_work/models/ea3e79929a",
            "independent=runs/cell_work/models/83419e050b"]))
    except ValueError:
        print("error: --model takes TOPOLOGY[/LABEL]=RUN_FOLDER", file=sys.stderr)
        return 2
    from eval.coupling import diagnose

    cfg = dict(models=models, family=a.family, N=a.N, split=a.split, scenario=a.scenario, plants=a.plants,
               episodes=a.episodes, T=a.T, model_lead=a.model_lead, init_noise=a.init_noise)
    try:
        atomic_path(a.out)  # a missing or read-only folder fails now, not after minutes of work
        res = diagnose(**cfg)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    doc = {"kind": "coupling_diagnosis", "config": cfg, "results": res, "provenance": provenance(None, cfg)}
    write_json(a.out, doc)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
