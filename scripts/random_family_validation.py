"""Validation-split harness of issue 18's recipe choice: closed loop of DDPM variants against the oracle, RLS and zero.

    OMP_NUM_THREADS=1 nice -n 10 python scripts/random_family_validation.py 4 8 \
        name=RUN:UNIT:PROBE:SAMPLES:GOV ...

PLANTS EPISODES, then one spec per variant: RUN a trained model folder; UNIT ``none`` (raw windows,
``ProbeController``), ``true`` (``NormalisedController`` with the TRUE gains: an informed diagnostic) or ``est``
(``NormalisedController`` with ``GainEstimator``: plant-blind); PROBE probe calls; SAMPLES k of DDIM-10 (0: the
run's own defaults, a distilled student's one pass); GOV 0, 1 (the model's governor, training step_p95) or a step
limit in normalised units. Validation split of issue 11: held-out plants seed 1, episode seed 1, T = 50.
Prints per scenario the ratio of each variant's median band reward to the oracle's (the numbers of
``data/results/random_family_validation.json``).
"""
import sys
import time

import numpy as np
import torch

torch.set_num_threads(1)
from diffusion import DiffusionController
from eval.adaptive import NormalisedController, GainEstimator, FixedGain, RLSController, ProbeController
from eval.baselines import OracleController, ZeroController
from eval.closedloop import heldout_plants, ClosedLoopConfig
from eval.compare import compare
from datagen.setpoints import dc_gain
CO = {"max_order": 3, "gain_range": [0.07, 20.0], "sign": "mixed", "feedthrough": 1/6}
P, E = int(sys.argv[1]), int(sys.argv[2])
specs = sys.argv[3:]   # name=run:unit:probe:samples
plants = heldout_plants("independent", 8, "random", n=P, seed=1, cell_options=CO)
G = np.concatenate([np.broadcast_to(np.diag(dc_gain(p)).reshape(8, 8), (E, 8, 8)) for p in plants])
cfg = ClosedLoopConfig(episodes=E, T=50, seed=1)
ctls = {"oracle": OracleController(), "rls": RLSController(), "zero": ZeroController()}
for sp in specs:
    name, rest = sp.split("=")
    run, unit, probe, k, gov = (rest.split(":") + ["0"])[:5]
    kw = {} if int(k) == 0 else dict(sampler="ddim", steps=10, samples=int(k))
    inner = DiffusionController.from_pretrained(run, seed=0, governor=float(gov) == 1.0, **kw)
    if unit == "none":
        ctls[name] = ProbeController(inner, amplitude=0.5)
    else:
        est = FixedGain(G) if unit == "true" else GainEstimator()
        lim = float(gov) if float(gov) not in (0.0, 1.0) else None
        if lim: inner.governor = False
        ctls[name] = NormalisedController(inner, est, probe_steps=int(probe), step_limit=lim)
t = time.time(); c = time.process_time()
res = compare(ctls, plants, cfg)
out = {}
for sc in cfg.scenarios:
    o = np.median(res.results[sc]["oracle"].band)
    out[sc] = {n: round(float(np.median(res.results[sc][n].band) / o), 3) for n in ctls}
    print(sc, out[sc], flush=True)
print("cpu", time.process_time() - c, "wall", time.time() - t)
