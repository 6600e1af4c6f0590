"""Validation-split harness of issue 18's recipe choice: closed loop of DDPM variants against the oracle, RLS and zero.

    nice -n 10 python scripts/random_family_validation.py 4 8 name=RUN:UNIT:PROBE:SAMPLES:GOV[:INIT[:AMP]] ... \
        [--out runs/random_family_validation_sweep.json]

PLANTS EPISODES, then one spec per variant: RUN a trained model folder; UNIT ``none`` (raw windows,
``ProbeController``), ``true`` (``NormalisedController`` with the TRUE gains: an informed diagnostic), ``est``
(``NormalisedController`` with ``GainEstimator``: plant-blind) or ``est3`` (the same with
``exact_estimator(3)``, the ARX model of the family's order <= 3 with feedthrough); PROBE probe calls; SAMPLES
k of DDIM-10 (0: the run's own defaults, a distilled student's one pass); GOV 0, 1 (the model's governor,
training step_p95) or a step limit in normalised units; INIT the sampler's initial-noise scale (default 1; 0: deterministic DDIM from the
prior's mean, ``SamplerConfig.init_noise``); AMP the probe action (default 0.5). Validation split of issue 11:
held-out plants seed 1, episode seed 1, T = 50.
Prints per scenario the ratio of each variant's median band reward to the oracle's. With ``--out FILE`` it also
writes them, atomically, as JSON with the split, sizes, specs, the models' run.json configs, commit and versions
(a FILE that exists gets this sweep's rows added, a variant of the same name replaced). The committed
``data/results/random_family_validation.json`` was collected from this script's printed output before ``--out``
existed (its ``harness`` field says so); ``--out`` is how a rerun records it.
"""
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

torch.set_num_threads(1)
from diffusion import DiffusionController
from eval.adaptive import NormalisedController, FixedGain, RLSController, ProbeController, make_estimator
from eval.baselines import OracleController, ZeroController
from eval.closedloop import heldout_plants, ClosedLoopConfig
from eval.compare import compare
from datagen.setpoints import dc_gain
CO = {"max_order": 3, "gain_range": [0.07, 20.0], "sign": "mixed", "feedthrough": 1/6}
argv = sys.argv[1:]
OUT = None
if "--out" in argv:
    i = argv.index("--out")
    OUT, argv = Path(argv[i + 1]), argv[:i] + argv[i + 2:]
P, E = int(argv[0]), int(argv[1])
specs = argv[2:]   # name=run:unit:probe:samples:gov[:init[:amp]]


def _fields(spec: str) -> tuple[str, str, str, str, str, float, float]:
    """``name=run:unit:probe:samples:gov[:init[:amp]]`` -> (run, unit, probe, k, gov, init_noise, amplitude);
    gov 0, init 1 and amp 0.5 where left out."""
    parts = spec.split("=", 1)[1].split(":")
    run, unit, probe, k, gov, init, amp = (parts + ["0", "1", "0.5"][len(parts) - 4:])[:7]
    return run, unit, probe, k, gov, float(init), float(amp)


plants = heldout_plants("independent", 8, "random", n=P, seed=1, cell_options=CO)
G = np.concatenate([np.broadcast_to(np.diag(dc_gain(p)).reshape(8, 8), (E, 8, 8)) for p in plants])
cfg = ClosedLoopConfig(episodes=E, T=50, seed=1)
ctls = {"oracle": OracleController(), "rls": RLSController(), "zero": ZeroController()}
for sp in specs:
    name = sp.split("=")[0]
    run, unit, probe, k, gov, init, amp = _fields(sp)
    kw = ({} if int(k) == 0 else dict(sampler="ddim", steps=10, samples=int(k))) | (
        {} if init == 1.0 else {"init_noise": init})
    inner = DiffusionController.from_pretrained(run, seed=0, governor=float(gov) == 1.0, **kw)
    if unit == "none":
        ctls[name] = ProbeController(inner, amplitude=amp)
    else:
        est = FixedGain(G) if unit == "true" else make_estimator({"est": "arx22", "est3": "exact"}[unit])
        lim = float(gov) if float(gov) not in (0.0, 1.0) else None
        if lim: inner.governor = False
        ctls[name] = NormalisedController(inner, est, probe_steps=int(probe), step_limit=lim, amplitude=amp)
t = time.time(); c = time.process_time()
res = compare(ctls, plants, cfg)
out = {}
for sc in cfg.scenarios:
    o = np.median(res.results[sc]["oracle"].band)
    out[sc] = {n: round(float(np.median(res.results[sc][n].band) / o), 3) for n in ctls}
    print(sc, out[sc], flush=True)
cpu, wall = time.process_time() - c, time.time() - t
print("cpu", cpu, "wall", wall)


def _what(spec: str) -> str:
    run, unit, probe, k, gov, init, amp = _fields(spec)
    units = {"none": "raw windows, ProbeController", "true": "TRUE gains (informed diagnostic)",
             "est": "GainEstimator (plant-blind)",
             "est3": "exact_estimator(3): ARX(3, 4) after ARX(2, 2) (plant-blind, exact for order <= 3)"}[unit]
    return (f"{run}: {units}, {probe} probe step(s)" + ("" if amp == 0.5 else f" of {amp:g}") + ", "
            + (f"DDIM-10 k={k}" if int(k) else "the run's own sampler")
            + ("" if init == 1.0 else f" from initial noise {init:g}" + (" (deterministic)" if init == 0 else ""))
            + f", governor {gov}")


if OUT is not None:
    from datagen.outputs import write_json
    from datagen.provenance import package_versions, source_state

    doc = json.loads(OUT.read_text()) if OUT.exists() else {
        "section": "random_family_validation", "split": {"name": "validation", "plant_seed": 1, "episode_seed": 1},
        "not_test": "VALIDATION numbers for choosing the recipe (issue 11): never to be read as test results",
        "rows": []}
    models = {}
    for sp in specs:
        name, rest = sp.split("=")
        rj = Path(rest.split(":")[0]) / "run.json"
        models[name] = json.loads(rj.read_text()).get("config") if rj.exists() else None
    names = set(ctls) - {"oracle", "rls", "zero"}
    doc["rows"] = [r for r in doc["rows"] if r.get("variant") not in names] + [
        {"variant": n, "what": _what(next(sp for sp in specs if sp.split("=")[0] == n)), "spec": next(sp for sp in specs if sp.split("=")[0] == n), "model_config": models.get(n),
         "size": f"{P} plants x {E} episodes", "T": 50, "cell_options": CO,
         "ratio_to_oracle": {sc: out[sc][n] for sc in cfg.scenarios},
         "baselines_ratio_to_oracle": {sc: {b: out[sc][b] for b in ("rls", "zero")} for sc in cfg.scenarios},
         "cpu_seconds": round(cpu, 1), **source_state(), "versions": package_versions()}
        for n in sorted(names)]
    write_json(OUT, doc)
    print("wrote", OUT)
