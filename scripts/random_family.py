"""Issue 18's measurement: a DDPM trained on ``random``-family independent grids, with no plant knowledge, against
the one-step oracle, PID / bang-bang given the gain's sign and the model-free RLS baseline, on held-out cells.

    export OMP_NUM_THREADS=1
    nice -n 10 python scripts/random_family.py --split validation --seeds 0 --plants 4 --episodes 8 \\
        --out runs/random_family/validation.json                                  # choose the recipe here
    nice -n 10 python scripts/random_family.py --split test --seeds 0 1 2         # then report it
    python -m eval render                    # README block ``random_family`` (eval.random_family)

Declared setting (affordable on 2 shared cores): N = 8, independent topology, ``random`` family (order <= 3,
|gain| log-uniform 0.07-20, mixed sign, feedthrough share 1/6, dt 0.1); data = the ``setpoint`` policy
(oracle + noise 0.3, varying setpoints; 512 runs x 50 steps on 16 training plants, seed 0); tiny preset,
``fixed-target``, hindsight ``s_next`` target, history 2, ``--steps`` training steps at lr 1e-3, one model per
training seed; controller DDIM-10, ``--samples`` samples (``--init-noise 0``: one deterministic pass from the
prior's mean).

``--norm`` (issue 18's per-cell normalisation, ``eval.adaptive``):

- ``estimator`` (default): the model is trained on windows normalised by the controller's estimator
  (``--estimator``) run along each training run (``normalised_windows``: states divided by the running estimate
  of the cell's signed DC gain, one short run per window), and controls through ``NormalisedController`` (the
  same estimator, from the cell's own ``(a_{t-1}, s_{t-1}, s_t)``; ``--probe-steps`` probe calls of +0.5 first).
  No plant knowledge.
- ``true``: trained on windows divided by the true DC gains; controlled with the *estimator* (so still
  plant-blind at test time; the train/test mismatch is what this variant measures).
- ``none``: raw windows, the episode-start probe (``ProbeController``): the earlier recipe.

``--estimator exact``: the controller's estimator is ``exact_estimator(3)`` (ARX(3, 4) once it has 7 equations,
ARX(2, 2) before: exact for cells of order <= 3 with feedthrough) in place of ``GainEstimator()`` (ARX(2, 2),
which misses the DC gain of some order-3 and feedthrough cells). Still plant-blind: the order bound is the
family's declared ``--max-order``, like its gain range.

``--opening``: the training windows start at step 1, not 1 + history (``normalised_windows(first=1)``): the
opening steps' windows, whose history before the run's start the controller fills with ``s_0`` and zero actions,
are in the training data too. Without it the model never sees the windows it is fed for its first calls.

``--mix-constant RUNS``: the training data also holds RUNS runs of the ``constant`` scenario (each a setpoint step
from the run's initial state, then held), on 16 other training plants (generate seed 1), normalised like the rest. The ``varying``
data moves its setpoints smoothly and holds none, so this is the data coverage of ``constant``'s opening step.

``--saturate`` (``--norm true``): the training data also holds relabelled copies of about half its windows
(``eval.adaptive.saturated_windows``) whose target ``s_{t+1}`` lies beyond what ``|a_t| <= 1`` reaches, labelled
with the saturated action, which is the clipped one-step inverse there. The data policy never asks for an
unreachable target, but a controller asked for a setpoint step does, and the model answered with moderate actions
where the one-step oracle saturates.

``--split validation`` (plant seed 1, episode seed 1) is where variants are compared; ``--split test``
(plant seed 2, episode seed 2) is what the README reports (issue 11's protocol). PID gains are tuned on
training plants (``eval.tuning.tune``, training-plant seed 1); PID and bang-bang read the sign (and PID the
reach) of each cell's gain off the plant; the DDPM and RLS read nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from eval.adaptive import ESTIMATORS

ROOT = Path(__file__).resolve().parent.parent
CELL_OPTIONS = {"max_order": 3, "gain_range": [0.07, 20.0], "sign": "mixed", "feedthrough": 1 / 6}
DATA = dict(topology="independent", grid=8, family="random", runs=512, plants=16, steps=50, policy="setpoint",
            scenario="varying", noise=0.3, dt=0.1, max_order=3, gain_range=(0.07, 20.0), sign="mixed",
            feedthrough=1 / 6)
TRAIN = dict(mode="fixed-target", preset="tiny", lr=1e-3, batch_size=64, target="s_next", history=2)
DISTILL = dict(pool=1024, teacher_steps=10, teacher_samples=5)
SPLITS = {"validation": 1, "test": 2}
NORMS = ("estimator", "true", "none")
DDPM = "ddpm (no plant knowledge)"


def bootstrap(per_seed: list[np.ndarray], oracle: list[np.ndarray], n: int = 1000, seed: int = 0) -> dict:
    """Mean over seeds of the median band reward (and of its ratio to the oracle's median), 95% intervals.

    Resamples episodes (the same indices for the controller and the oracle, per seed).
    """
    rng = np.random.default_rng(seed)
    vals, ratios = [], []
    for _ in range(n):
        m, r = [], []
        for b, o in zip(per_seed, oracle):
            i = rng.integers(0, b.size, b.size)
            m.append(np.median(b[i]))
            r.append(np.median(b[i]) / np.median(o[i]))
        vals.append(np.mean(m))
        ratios.append(np.mean(r))
    mean = float(np.mean([np.median(b) for b in per_seed]))
    ratio = float(np.mean([np.median(b) / np.median(o) for b, o in zip(per_seed, oracle)]))
    return {"mean": mean, "ci95": [float(v) for v in np.percentile(vals, [2.5, 97.5])],
            "ratio": ratio, "ratio_ci95": [float(v) for v in np.percentile(ratios, [2.5, 97.5])],
            "per_seed": [float(np.median(b)) for b in per_seed]}


def _per_run(f, per_cell) -> np.ndarray:
    """``per_cell(A, B, C) -> (K,)`` on every plant of an open dataset file (independent grids), as (R, N, N) per
    run."""
    g = [per_cell(*(f[f"plants/{p}/cell_{m}"][...] for m in "ABC")) for p in range(len(f["plants"]))]
    return np.stack(g)[f["run_plant"][...]].reshape(-1, *f["states"].shape[-2:])


def cell_gains(f) -> np.ndarray:
    """True DC gain of every cell of every run of an open dataset file (independent grids), (R, N, N)."""
    return _per_run(f, lambda A, B, C: (C @ np.linalg.solve(np.eye(A.shape[1]) - A, B)).reshape(-1))


def cell_responses(f) -> np.ndarray:
    """Every cell's one-step response ``C B`` (``C B_d + D`` with feedthrough; as ``datagen.policies``' oracle) for
    every run of an open dataset file (independent grids), (R, N, N)."""
    return _per_run(f, lambda A, B, C: (C @ B).reshape(-1))


def write_normalised(srcs: list[Path], dst: Path, norm: str, history: int, estimator: str = "arx22",
                     first: int | None = None, saturate: bool = False) -> dict:
    """A dataset of normalised windows (``eval.adaptive.normalised_windows``) for ``diffusion.train``: the runs of
    every file in ``srcs``, in order (all with the same steps per run). ``estimator`` names the controller's
    estimator (``make_estimator``): the units of ``norm="estimator"``, and the one checked against the true gains;
    ``first`` is ``normalised_windows``' first window step (None: 1 + history). ``saturate`` (``norm="true"``
    only) appends each source's ``saturated_windows`` copies after its windows (generator seed ``[0, source]``)."""
    import h5py

    from datagen.outputs import atomic_path
    from eval.adaptive import make_estimator, normalised_windows, saturated_windows

    if saturate and norm != "true":
        raise ValueError("saturated windows need the true gains' units (norm='true')")

    make = lambda: make_estimator(estimator, CELL_OPTIONS["max_order"])  # noqa: E731

    with h5py.File(srcs[0], "r") as f:
        attrs = dict(f.attrs)
    S_all, A_all, W_all, ratio = [], [], [], []
    for i, src in enumerate(srcs):
        with h5py.File(src, "r") as f:
            S, A = f["states"][...], f["actions"][...]
            gain = cell_gains(f)
            response = cell_responses(f) if saturate else None
        if norm == "true":
            s, a = normalised_windows(S, A, history, gain=gain, first=first)
        else:
            s, a = normalised_windows(S, A, history, estimator=make(), first=first)
        if saturate:  # windows are run-major: each run's cells' response, once per window of the run
            h = np.repeat(response / gain, s.shape[0] // S.shape[0], axis=0)
            s2, a2 = saturated_windows(s, a, h, np.random.default_rng([0, i]))
            s, a = np.concatenate([s, s2]), np.concatenate([a, a2])
        w = np.stack([s[:, :-2], a[:, :-1], s[:, 1:-1], a[:, 1:], s[:, 2:]], axis=2)
        S_all.append(s), A_all.append(a), W_all.append(w.reshape((-1,) + w.shape[2:]))
        # how far the estimator's units are from the true gains on the training runs (the train/test gap of "true")
        est, r = make(), []
        for t in range(1, A.shape[1]):
            est.update(S[:, t - 1], A[:, t - 1], S[:, t])
            r.append(est.gain() / gain)
        ratio.append(np.stack(r, axis=1))  # (R, T-1, N, N), estimate / truth after step t = 1 ...
    tmp = atomic_path(dst)
    with h5py.File(tmp, "w") as f:
        f.attrs.update(attrs)
        f.attrs["T"] = A_all[0].shape[1]
        source = srcs[0].name if len(srcs) == 1 else [s.name for s in srcs]
        f.attrs["normalised"] = json.dumps({"norm": norm, "history": history, "source": source}
                                           | ({"estimator": estimator} if norm == "estimator" else {})
                                           | ({"first": first} if first is not None else {})
                                           | ({"saturated": "eval.adaptive.saturated_windows(share=0.5, span=2)"}
                                              if saturate else {}))
        f.create_dataset("states", data=np.concatenate(S_all))
        f.create_dataset("actions", data=np.concatenate(A_all))
        f.create_dataset("windows", data=np.concatenate(W_all))
    os.replace(tmp, dst)
    ratio = np.concatenate(ratio)
    return {"estimate_over_true_gain_on_training_runs": {
        f"t={t}": {"sign_right": float(np.mean(ratio[:, t - 1] > 0)),
                   "within_1.5x": float(np.mean((ratio[:, t - 1] > 1 / 1.5) & (ratio[:, t - 1] < 1.5)))}
        for t in (2, 3, 5, 10, 20, 49) if t <= ratio.shape[1]}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=str(ROOT / "data/results/random_family.json"))
    p.add_argument("--work", default=str(ROOT / "runs/random_family"))
    p.add_argument("--split", choices=sorted(SPLITS), default="test")
    p.add_argument("--norm", choices=NORMS, default="estimator")
    p.add_argument("--probe-steps", type=int, default=1)
    p.add_argument("--probe-amplitude", type=float, default=0.5, help="the probe action of the first calls")
    p.add_argument("--samples", type=int, default=1)
    p.add_argument("--init-noise", type=float, default=1.0,
                   help="the sampler's initial-noise scale (0: deterministic DDIM from the prior's mean)")
    p.add_argument("--estimator", choices=ESTIMATORS, default="arx22",
                   help="the controller's gain estimator: GainEstimator() (ARX(2, 2)) or exact_estimator(3) "
                        "(ARX(3, 4), exact for the family's order <= 3 with feedthrough)")
    p.add_argument("--governor", action="store_true")
    p.add_argument("--distill", type=int, default=0, metavar="STEPS",
                   help="control with a one-pass student distilled for STEPS steps from each DDPM (0: the DDPM)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=600, help="training steps per model")
    p.add_argument("--prediction", choices=("epsilon", "sample", "v_prediction"), default="epsilon",
                   help="what the UNet predicts (train --prediction)")
    p.add_argument("--history", type=int, default=2, help="history steps of the model (train --history)")
    p.add_argument("--preset", default="tiny", help="network preset (train --preset; cell: the per-cell denoiser)")
    p.add_argument("--mix-constant", type=int, default=0, metavar="RUNS",
                   help="add RUNS runs of the constant scenario (setpoint steps held, on 16 other training plants, "
                        "generate seed 1) to the varying-scenario training data")
    p.add_argument("--opening", action="store_true",
                   help="train on the opening steps' windows too (from step 1, history before the start as the "
                        "controller fills it)")
    p.add_argument("--saturate", action="store_true",
                   help="add relabelled windows whose target is beyond one step's reach, labelled with the "
                        "saturated action (eval.adaptive.saturated_windows; needs --norm true)")
    p.add_argument("--plants", type=int, default=8)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--recipe-note", default="", help="how the recipe was chosen (recorded in the JSON)")
    args = p.parse_args(argv)
    if args.mix_constant and args.norm == "none":
        p.error("--mix-constant needs --norm true or estimator (the raw file is one dataset)")
    if args.opening and args.norm == "none":
        p.error("--opening needs --norm true or estimator (the raw file's windows are diffusion.data's)")
    if args.saturate and args.norm != "true":
        p.error("--saturate needs --norm true (the relabelled targets are in the true gains' units)")
    # the extra runs' generate options, also recorded in the result's setting
    mix_data = {"runs": args.mix_constant, "scenario": "constant", "plants": DATA["plants"], "seed": 1}

    import torch

    TRAIN["history"] = args.history  # noqa: F841 (module-level recipe of this run)
    from datagen.generate import GenerateConfig, generate
    from datagen.outputs import atomic_path
    from datagen.provenance import provenance
    from diffusion import DiffusionController
    from diffusion.run import cached_run_options, clear_run
    from diffusion.train import TrainConfig, train
    from eval.adaptive import NormalisedController, ProbeController, RLSController, make_estimator
    from eval.baselines import BangBangController, OracleController, ZeroController
    from eval.closedloop import ClosedLoopConfig, heldout_plants
    from eval.compare import compare
    from eval.tuning import tune

    torch.set_num_threads(1)
    t_start, c_start = time.perf_counter(), time.process_time()
    settings = {"cell_options": CELL_OPTIONS, "steps": args.steps, "seeds": args.seeds, "norm": args.norm,
                "probe_steps": args.probe_steps, "samples": args.samples, "governor": args.governor,
                "init_noise": args.init_noise, "probe_amplitude": args.probe_amplitude, "estimator": args.estimator,
                "split": args.split, "distill": args.distill, "prediction": args.prediction,
                "preset": args.preset} | ({"mix_constant": args.mix_constant} if args.mix_constant else {}) | (
                   {"opening": True} if args.opening else {}) | ({"saturate": True} if args.saturate else {})
    prov = provenance(0, settings)  # taken now, at the start: the commit whose code this run imported
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    log = lambda m: print(f"[{time.perf_counter() - t_start:6.0f} s] {m}", flush=True)  # noqa: E731

    data = work / "train.h5"
    if not data.exists():
        generate(GenerateConfig(out=str(data), seed=0, overwrite=True, single_file=True, **DATA))
    sources = [data]
    if args.mix_constant:
        sources.append(work / f"train_constant{args.mix_constant}.h5")
        if not sources[-1].exists():
            generate(GenerateConfig(out=str(sources[-1]), overwrite=True, single_file=True, **(DATA | mix_data)))
    # what the training file and the models are named after, beyond norm and history (empty: the earlier recipes)
    data_variant = f"_mixc{args.mix_constant}" if args.mix_constant else ""
    data_variant += "_exact" if args.norm == "estimator" and args.estimator == "exact" else ""
    data_variant += "_open" if args.opening else ""
    data_variant += "_sat" if args.saturate else ""
    estimator_check = None
    if args.norm != "none":
        train_data = work / f"train_{args.norm}_h{TRAIN['history']}{data_variant}.h5"
        estimator_check = write_normalised(sources, train_data, args.norm, TRAIN["history"], args.estimator,
                                           first=1 if args.opening else None, saturate=args.saturate) \
            if not train_data.exists() else None
    else:
        train_data = data
    log(f"data {train_data}")
    runs = []
    for s in args.seeds:
        pred = "" if args.prediction == "epsilon" else f"_{args.prediction}"  # epsilon runs keep their names
        pred += "" if args.preset == "tiny" else f"_{args.preset}"
        pred += "" if args.history == 2 else f"_h{args.history}"
        pred += data_variant
        out = work / f"ddpm_{args.norm}_steps{args.steps}{pred}_seed{s}"
        todo = cached_run_options(out)  # None: trained; a killed training (run.json "complete": false) resumes
        if todo is not None:
            train(TrainConfig(data=str(train_data), out=str(out), seed=s, steps=args.steps, val_every=10**6,
                              checkpoint_every=10**9, progress=False, device="cpu", prediction=args.prediction,
                              **todo, **dict(TRAIN, preset=args.preset)))
        if args.distill:
            from diffusion.distill import DistillConfig, distill

            student = out.parent / f"{out.name}_student{args.distill}"
            todo = cached_run_options(student)
            if todo is not None:
                if todo.pop("overwrite", False):
                    clear_run(student)
                distill(DistillConfig(**todo, model=str(out), data=str(train_data), out=str(student), steps=args.distill,
                                      lr=1e-3, pool=DISTILL["pool"], teacher_steps=DISTILL["teacher_steps"],
                                      teacher_samples=DISTILL["teacher_samples"], seed=s,
                                      checkpoint_every=10**9, val_every=10**9, progress=False, device="cpu"))
            out = student
        runs.append(out)
        log(f"trained {out}")
    pid = tune("pid", "random", "independent", 8, seed=1, plant_kwargs={"cell_options": CELL_OPTIONS})
    log(f"pid tuned {pid.params} (training plants, score {pid.score:.3f})")

    seed = SPLITS[args.split]
    plants = heldout_plants("independent", 8, "random", n=args.plants, seed=seed, cell_options=CELL_OPTIONS)
    cfg = ClosedLoopConfig(episodes=args.episodes, T=50, seed=seed)
    baselines = {"zero": ZeroController(), "bang-bang (sign given)": BangBangController(),
                 "pid (sign, reach given)": pid.controller(), "rls (model-free)": RLSController(),
                 "oracle": OracleController()}
    base = compare(baselines, plants, cfg, progress=log)
    ddpm = []
    for s, run in zip(args.seeds, runs):
        sampling = ({} if args.distill else {"sampler": "ddim", "steps": 10, "samples": args.samples}) | (
            {} if args.init_noise == 1.0 else {"init_noise": args.init_noise})
        inner = DiffusionController.from_pretrained(run, seed=s, governor=args.governor, **sampling)
        if args.norm == "none":
            ctl = ProbeController(inner, amplitude=args.probe_amplitude, steps=args.probe_steps, name="ddpm")
        else:
            est = make_estimator(args.estimator, CELL_OPTIONS["max_order"])
            ctl = NormalisedController(inner, est, probe_steps=args.probe_steps,
                                       amplitude=args.probe_amplitude, name="ddpm")
        ddpm.append(compare({"ddpm": ctl, "oracle": OracleController()}, plants, cfg, progress=log))

    scen = {}
    for sc in cfg.scenarios:
        orc = base.results[sc]["oracle"].band
        rows = {DDPM: bootstrap([c.results[sc]["ddpm"].band for c in ddpm],
                                [c.results[sc]["oracle"].band for c in ddpm])}
        for name in baselines:
            rows[name] = bootstrap([base.results[sc][name].band], [orc])
        scen[sc] = rows
    # DDPM against each reference on the same episodes: the ratio of medians with a paired bootstrap (the same
    # resampled episodes for both), so a shortfall can be told from the episodes' spread
    paired = {sc: {name: {k: v for k, v in bootstrap([c.results[sc]["ddpm"].band for c in ddpm],
                                                      [base.results[sc][name].band] * len(ddpm)).items()
                          if k in ("ratio", "ratio_ci95")}
                   for name in baselines if name.startswith(("pid", "rls"))} for sc in cfg.scenarios}
    short = []
    if args.plants < 8 or args.episodes < 16:
        short.append(f"{args.plants} plants x {args.episodes} episodes (protocol: >= 8 x 16), for the CPU budget")
    if len(args.seeds) < 3:
        short.append(f"only {len(args.seeds)} training seed(s) (protocol: >= 3), for the CPU budget")
    result = {
        "section": "random_family",
        "setting": {"data": {k: (list(v) if isinstance(v, tuple) else v) for k, v in DATA.items()}
                    | ({"mix_constant": mix_data} if args.mix_constant else {}),
                    "train": dict(TRAIN, steps=args.steps, prediction=args.prediction, preset=args.preset), "seeds": args.seeds,
                    "normalisation": {"norm": args.norm,
                                      "estimator": ("eval.adaptive.exact_estimator(3)" if args.estimator == "exact"
                                                    else "eval.adaptive.GainEstimator()"),
                                      "controller": ("eval.adaptive.NormalisedController" if args.norm != "none"
                                                     else "eval.adaptive.ProbeController"),
                                      "training_windows": ("eval.adaptive.normalised_windows"
                                                           + ("(first=1)" if args.opening else "")
                                                           + (" + saturated_windows" if args.saturate else "")
                                                           if args.norm != "none" else "raw")},
                    "controller": ({"sampler": "ddim", "steps": 10, "samples": args.samples,
                                    "init_noise": args.init_noise} if not args.distill else
                                   {"student": "one pass (diffusion.distill)", "distill_steps": args.distill, "lr": 1e-3,
                                    **DISTILL})
                                  | {"probe": args.probe_amplitude, "probe_steps": args.probe_steps,
                                     "governor": args.governor},
                    "pid": pid.to_dict()},
        "estimator_check": estimator_check,
        "protocol": {
            "split": args.split, "plant_seed": seed, "episode_seed": seed, "plants": args.plants,
            "episodes": args.episodes, "T": 50, "training_seeds": len(args.seeds),
            "statistic": "mean over training seeds of the median band reward (eq. 8, 0.1 outside the band); "
                         "ratio to the one-step oracle's median on the same episodes; 95% bootstrap over episodes",
            "recipe_choice": args.recipe_note or "not stated",
            "met": [f"{args.split} split (plant seed {seed}, episode seed {seed})"]
                   + ([f"{args.plants} held-out plants x {args.episodes} episodes, T = 50"] if not short else [])
                   + ([f"{len(args.seeds)} training seeds of the DDPM (baselines are deterministic: one run)"]
                      if len(args.seeds) >= 3 else []),
            "not_met": short + [f"{args.preset} preset, short training: an affordable setting, not a tuned one"],
        },
        "scenarios": scen,
        "paired": paired,
        "paired_statistic": "mean over training seeds of the DDPM's median band reward over the reference's on "
                            "the same episodes; 95% bootstrap over episodes, resampled jointly",
        "seconds": time.perf_counter() - t_start,
        "cpu_seconds": time.process_time() - c_start,
        **prov,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = atomic_path(out)
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    os.replace(tmp, out)
    from eval.random_family import render_random_family

    print(render_random_family(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
