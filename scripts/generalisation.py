"""Claim (i) of the draft as a table: one trained model, closed loop on held-out plants of every topology.

    python scripts/generalisation.py --model runs/study/report_models/fixed-target --family gain --N 8 \
        --trained-on independent --samples 5 --out data/results/generalisation.json

Every row uses fresh plants (``eval.closedloop.heldout_plants``) of the model's cell family; the oracle runs on
the same episodes, and the cells are median band reward (ratio to the oracle). Prints markdown.
"""

from __future__ import annotations

import argparse
import json

from datagen.schema import provenance
from diffusion import DiffusionController
from eval.closedloop import ClosedLoopConfig
from eval.tables import generalisation_table, run_generalisation, write_json


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True)
    p.add_argument("--family", default="gain")
    p.add_argument("--N", type=int, default=8)
    p.add_argument("--trained-on", default="independent")
    p.add_argument("--samples", type=int, default=5)
    p.add_argument("--plants", type=int, default=2)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--T", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None)
    a = p.parse_args()
    ctl = DiffusionController.from_pretrained(a.model, sampler="ddim", steps=10, samples=a.samples, seed=a.seed)
    cmps = run_generalisation({"ddpm": ctl}, a.family, a.N, trained_on=a.trained_on, n_plants=a.plants, seed=a.seed,
                              config=ClosedLoopConfig(episodes=a.episodes, T=a.T, seed=a.seed), progress=print)
    table = generalisation_table(cmps, "ddpm", title=f"DDPM ({a.model}, trained on {a.trained_on} `{a.family}`), "
                                                     f"N = {a.N}: median band reward (ratio to oracle)")
    print(table.markdown())
    if a.out:
        write_json(a.out, {"table": table.to_dict(), "comparisons": {k: c.to_dict() for k, c in cmps.items()},
                           "provenance": provenance(a.seed, vars(a))})


if __name__ == "__main__":
    main()
