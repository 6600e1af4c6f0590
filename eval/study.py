"""A study under the results protocol: generate -> train (one run per training seed) -> closed loop -> JSON.

    python -m eval study --split validation --out data/results/study_gain8_validation.json   # choose recipes here
    python -m eval study --split test --out data/results/study_gain8.json                    # then report

For every training seed S the study generates the training file (``datagen.generate`` with ``seed=S``) and
trains a model on it (``diffusion.train`` with ``seed=S``); both are cached under ``work`` by a hash of their
recipe, so a second study with another controller recipe or split reuses them (``--model`` takes trained run
folders instead, one per seed). Then it runs every DDPM model, the baselines (PID and LQR tuned on training
plants) and the one-step oracle closed loop on the split's held-out plants and episodes (``eval.protocol``),
and summarises each (scenario, controller) cell with ``eval.protocol.summarise_cell``: mean over training
seeds of the median band reward, ratio to the oracle, 95% bootstrap interval over plants x seeds, NRMSE and
its ratio.

The JSON records the declared ``protocol`` (split, seeds, sizes, shortfalls), the full ``config``,
``provenance`` (git commit, package versions, seeds), the models (their training plants' hashes) and the held-out
plants' hashes. Evaluation refuses held-out plants that a model trained on (exit 2) unless
``allow_train_data``, which the JSON then records. A validation study must be written to a file whose name
says ``validation``, so it is never read as a test result.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from datagen.errors import InputError
from datagen.provenance import package_versions, source_state

from .info_limit import BASELINE as LIMIT
from .info_limit import FiveChannelLimit
from .protocol import Protocol, paired_ratio, stack_results, summarise_cell
from .study_report import study_markdown

__all__ = ["StudyConfig", "BASELINES", "run_study", "check_heldout"]

BASELINES: tuple[str, ...] = ("zero", "random", "bang-bang", "pid", "lqr", LIMIT)
"""Baselines a study can include (``eval.tables.baseline_controllers``; ``LIMIT``, ``eval.info_limit``, for ``mimo``
grids of ``gain`` cells only); the oracle is always run."""


@dataclass(frozen=True)
class StudyConfig:
    """A study: the recipe of data, training and controller, the baselines and the declared protocol."""

    out: str = "data/results/study.json"
    """Results JSON (written whole, after every model, with ``complete`` false until the end)."""
    work: str = "runs/study"
    """Cache of generated training files and trained runs (by recipe hash)."""
    name: str = "ddpm"
    """Name of the DDPM controller in the tables."""
    topology: str = "independent"
    """Topology of the training data and of the held-out plants."""
    N: int = 8
    """Grid side."""
    family: str = "gain"
    """Cell family of the training data and of the held-out plants."""
    data_runs: int = 512
    """Training file: runs."""
    data_plants: int = 16
    """Training file: plants (drawn from the training seed)."""
    data_steps: int = 50
    """Training file: steps per run."""
    policy: str = "setpoint"
    """Training file: excitation policy."""
    data_scenario: str = "varying"
    """Training file: setpoint scenario of the setpoint policy."""
    noise: float = 0.3
    """Training file: exploration noise of the setpoint policy."""
    noise_low: float | None = None
    """Training file: each run's exploration noise uniform in [noise_low, noise] (``GenerateConfig.noise_low``)."""
    mode: str = "fixed-target"
    """Training mode."""
    preset: str = "tiny"
    """UNet preset."""
    train_steps: int = 600
    """Optimiser steps per model."""
    lr: float = 1e-3
    """Learning rate."""
    lr_schedule: str = "constant"
    """After warm-up: ``constant`` or ``cosine`` (``TrainConfig.lr_schedule``)."""
    batch_size: int = 64
    """Training batch."""
    target: str = "s_next"
    """What channel s_next holds in training (``s_next``: hindsight, ``setpoint``, ``mix``, ``auto``)."""
    history: int = 0
    """Extra history steps."""
    opening: bool = False
    """With history: also train on each run's first ``history`` windows (``diffusion.data.load_data``)."""
    first_weight: int = 1
    """Each training run's first window this many times per epoch (``TrainConfig.first_weight``)."""
    prediction: str = "epsilon"
    """What the UNet predicts (``TrainConfig.prediction``): epsilon, sample (x0) or v_prediction."""
    sampler: str = "ddim"
    """Controller sampler."""
    sampler_steps: int = 10
    """Controller denoising steps."""
    samples: int = 1
    """Controller samples per action (per cell, combined by ``combine``)."""
    combine: str = "median"
    """How ``samples`` > 1 make one action (``DiffusionController(combine=...)``): median or cautious."""
    init_noise: float = 1.0
    """Scale of the sampler's starting noise (``SamplerConfig.init_noise``; 0: deterministic DDIM from the mean)."""
    governor: bool = False
    """Reference governor (DESIGN §8)."""
    setpoint_lead: float = 0.0
    """Setpoint extrapolation of the learned controller (``eval.baselines.SetpointLead``): it is asked for
    ``sp_{t+1} + lead (sp_{t+1} - sp_t)``; 0 = none. The baselines and the oracle are never wrapped."""
    still_approach: float = 1.0
    """Where a cell's setpoint is still (and at the first call) the learned controller is asked for
    ``s + still_approach (sp - s)`` (``eval.baselines.SetpointLead(approach=...)``); 1 = the setpoint itself."""
    first_approach: float | None = None
    """At an episode's first call the learned controller is asked for ``s + first_approach (sp - s)`` (in (0, 2];
    ``SetpointLead(first_approach=...)``); None: ``still_approach`` applies there too."""
    tiling: bool = False
    """Controller on a grid larger than its model's: tile the grid with the trained size (else the whole grid)."""
    models: tuple[str, ...] = ()
    """Trained run folders, one per training seed, used instead of generating and training."""
    baselines: tuple[str, ...] = ("zero", "bang-bang", "pid")
    """Baselines to run beside the DDPM controller and the oracle, each of ``BASELINES``."""
    tune_seed: int = 0
    """``training_plants`` seed PID and LQR are tuned on (disjoint from every held-out split)."""
    protocol: Protocol = field(default_factory=Protocol)
    """Split, sizes, training seeds, scenarios, bootstrap."""
    workers: int = 1
    """Worker processes: models train one per seed, then every (seed, scenario) evaluates as its own job."""
    allow_train_data: bool = False
    """Evaluate even when held-out plants overlap a model's training plants (recorded in the JSON)."""
    recipe_choice: str = ""
    """Where the recipe was chosen (free text stored in the JSON), e.g. the validation study it came from."""

    def __post_init__(self):
        from datagen.generate import check_noise_low
        from diffusion.controller import check_combine
        from diffusion.data import check_first_weight
        from diffusion.train_config import check_lr_schedule

        from .baselines import check_setpoint_factors

        check_setpoint_factors(self.setpoint_lead, self.still_approach, self.first_approach)
        check_combine(self.combine)
        check_lr_schedule(self.lr_schedule)
        check_first_weight(self.first_weight)
        check_noise_low(self.noise_low, self.noise)
        bad = [b for b in self.baselines if b not in BASELINES]
        if bad:
            raise InputError(f"unknown baseline {bad[0]!r}; choose from {','.join(BASELINES)}")
        if LIMIT in self.baselines and (self.topology, self.family) != ("mimo", "gain"):
            raise InputError(f"the {LIMIT} baseline is derived for mimo grids of gain cells, not "
                             f"{self.topology} grids of {self.family} cells")
        if self.models and len(self.models) != len(self.protocol.training_seeds):
            raise InputError(f"{len(self.models)} models for {len(self.protocol.training_seeds)} training seeds; "
                             f"give one model per seed")
        if self.protocol.split != "test" and "validation" not in Path(self.out).name:
            raise InputError(f"a validation study must be written to a file named *validation*, not "
                             f"{Path(self.out).name!r}, so it is never reported as a test result")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["protocol"] = self.protocol.to_dict()
        d["models"] = list(self.models)
        d["baselines"] = list(self.baselines)
        return d


def _hash(d: dict) -> str:
    return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]


def _data_recipe(cfg: StudyConfig, seed: int) -> dict:
    recipe = dict(topology=cfg.topology, grid=cfg.N, family=cfg.family, runs=cfg.data_runs, plants=cfg.data_plants,
                  steps=cfg.data_steps, policy=cfg.policy, scenario=cfg.data_scenario, noise=cfg.noise, seed=seed)
    if cfg.noise_low is not None:  # only then: the training files of earlier studies keep their cache keys
        recipe["noise_low"] = cfg.noise_low
    return recipe


def _train_recipe(cfg: StudyConfig, seed: int) -> dict:
    recipe = dict(mode=cfg.mode, preset=cfg.preset, steps=cfg.train_steps, lr=cfg.lr, batch_size=cfg.batch_size,
                  target=cfg.target, history=cfg.history, seed=seed)
    if cfg.prediction != "epsilon":  # only then: the cache keys of epsilon models stay as they were
        recipe["prediction"] = cfg.prediction
    if cfg.opening:  # likewise: without it a model keeps the cache key it had before the option existed
        recipe["opening"] = True
    if cfg.lr_schedule != "constant":  # likewise
        recipe["lr_schedule"] = cfg.lr_schedule
    if cfg.first_weight != 1:  # likewise
        recipe["first_weight"] = cfg.first_weight
    return recipe


def _make_model(cfg: StudyConfig, seed: int, log: Callable[[str], None]) -> Path:
    """Generate the training file and train the model of ``seed`` (cached under ``work``)."""
    from datagen.generate import GenerateConfig, generate
    from diffusion.run import cached_run_options
    from diffusion.train import TrainConfig, train

    work = Path(cfg.work)
    data = _data_recipe(cfg, seed)
    path = work / "data" / f"{_hash(data)}.h5"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        generate(GenerateConfig(out=str(path), overwrite=True, **data))
        log(f"seed {seed}: generated {path} in {time.perf_counter() - t0:.0f} s")
    tr = _train_recipe(cfg, seed)
    out = work / "models" / _hash(dict(tr, data=path.name))
    todo = cached_run_options(out)  # None: trained; a killed training (run.json "complete": false) resumes
    if todo is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        res = train(TrainConfig(data=str(path), out=str(out), checkpoint_every=10**9,
                                val_every=max(1, tr["steps"] // 5),
                                progress=False, device="cpu", **todo, **tr))
        log(f"seed {seed}: trained {out} ({res.step} steps) in {time.perf_counter() - t0:.0f} s, "
            f"train loss {res.train_loss:.4g}")
    return out


def check_heldout(plants, run_json: dict, what: str) -> list[int]:
    """Raise ``InputError`` when a held-out plant is one of the plants ``run_json``'s model trained on.

    Returns the positions of the overlapping plants (empty when none); with no plant hashes in run.json
    (older runs) nothing can be checked and the result is empty.
    """
    from datagen.fingerprint import overlap_plants

    trained = (run_json.get("data") or {}).get("plant_hashes") or []
    return overlap_plants(plants, trained) if trained else []


def other_grid(run_dir, N: int, tiling: bool = False) -> dict:
    """``load_controller`` keywords for a model on an N x N grid: none where it was trained on that grid; else
    ``grid=None`` (a model trained on another grid controls this one fully convolutionally, whole grid) and
    ``tiling`` (or tiled, in tiles of its trained size)."""
    return {"grid": None, "tiling": tiling} if _read_model_json(Path(run_dir)).get("grid") != N else {}


def _read_model_json(run_dir: Path) -> dict:
    """run.json of a DDPM (or distilled) run, or regression.json of a regression baseline (``diffusion.regression``)."""
    from diffusion.run import read_run_json

    reg = Path(run_dir) / "regression.json"
    return json.loads(reg.read_text()) if reg.is_file() else read_run_json(Path(run_dir))


def _train_time(run_dir: Path, key: str) -> float | None:
    """Wall or CPU seconds the model's training took (its metrics.jsonl's last line; None when not recorded)."""
    path = run_dir / "metrics.jsonl"
    if not path.is_file():
        return None
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    try:
        value = json.loads(lines[-1]).get(key) if lines else None
    except ValueError:
        return None
    return float(value) if isinstance(value, (int, float)) else None


def _guard(plants, run_dir: Path, allow: bool, log) -> dict:
    rj = _read_model_json(Path(run_dir))
    hit = check_heldout(plants, rj, str(run_dir))
    has = bool((rj.get("data") or {}).get("plant_hashes"))
    if hit and not allow:
        raise InputError(f"held-out plants {hit} are training plants of {run_dir}; evaluate on other plants "
                         f"or pass --allow-train-data")
    if hit:
        log(f"WARNING: held-out plants {hit} are training plants of {run_dir} (--allow-train-data)")
    return {"run_dir": str(run_dir), "training_plants_recorded": has, "overlapping_plants": hit,
            "seed": rj.get("seed"), "grid": rj.get("grid"), "step": rj.get("step"),
            "train_seconds": _train_time(Path(run_dir), "seconds"),
            "train_cpu_seconds": _train_time(Path(run_dir), "cpu_seconds"),
            "data": {k: v for k, v in (rj.get("data") or {}).items() if k not in ("val_runs", "train_runs")}}


def _write(path: Path, obj: dict) -> None:
    from datagen.outputs import write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, obj)


def run_study(cfg: StudyConfig, log: Callable[[str], None] = print) -> dict:
    """Run the study of ``cfg``, write ``cfg.out`` and return its content (see the module docstring)."""
    from datagen.fingerprint import plant_hash

    from .baselines import BangBangController, OracleController, RandomController, ZeroController
    from .closedloop import run_closed_loop
    from .tables import baseline_controllers

    proto = cfg.protocol
    t_start, cpu_start = time.perf_counter(), time.process_time()
    log(f"study {cfg.out}: split {proto.split} (plant seed {proto.seeds.plant_seed}, episode seed "
        f"{proto.seeds.episode_seed}), {proto.n_plants} plants x {proto.episodes} episodes, T = {proto.T}, "
        f"training seeds {list(proto.training_seeds)}, scenarios {','.join(proto.scenarios)}")
    if proto.shortfalls:
        log(f"NOTE: below the published protocol: {'; '.join(proto.shortfalls)}")
    plants = proto.plants(cfg.topology, cfg.N, cfg.family)
    run_dirs = [Path(m) for m in cfg.models] or [None] * len(proto.training_seeds)
    out = Path(cfg.out)
    doc = {
        "kind": "study",
        "protocol": proto.to_dict(),
        "config": cfg.to_dict(),
        **source_state(),
        "versions": package_versions(),
        "seeds": {"training": list(proto.training_seeds), "plant_seed": proto.seeds.plant_seed,
                  "episode_seed": proto.seeds.episode_seed, "bootstrap_seed": proto.bootstrap_seed,
                  "tune_seed": cfg.tune_seed},
        "allow_train_data": cfg.allow_train_data,
        "recipe_choice": cfg.recipe_choice,
        "heldout_plants": [plant_hash(p) for p in plants],
        "models": [],
        "seeds_done": [],
        "complete": False,
    }
    ccfg = proto.closed_loop_config()
    for rd in run_dirs:  # given models are checked before any work
        if rd is not None:
            _guard(plants, rd, cfg.allow_train_data, lambda m: None)
    res: dict[str, dict[str, list]] = {sc: {} for sc in proto.scenarios}

    def run_baselines():
        """Baselines and the oracle (independent of the training seed) into ``res``."""
        ctls, tunings = {}, {}
        if any(b in ("pid", "lqr") for b in cfg.baselines):
            t0 = time.perf_counter()
            every, tun = baseline_controllers(cfg.family, cfg.topology, cfg.N, seed=cfg.tune_seed)
            tunings = {k: v for k, v in tun.items() if k in cfg.baselines}
            log(f"tuned {','.join(tunings)} on training plants in {time.perf_counter() - t0:.0f} s")
        else:
            every = {"zero": ZeroController(), "random": RandomController(cfg.tune_seed),
                     "bang-bang": BangBangController(), "oracle": OracleController()}
        if LIMIT in cfg.baselines:
            every[LIMIT] = FiveChannelLimit.for_family(cfg.family, plants[0].dt)
        for b in cfg.baselines:
            ctls[b] = every[b]
        ctls["oracle"] = every["oracle"]
        doc["tunings"] = tunings
        for sc in proto.scenarios:
            for name, ctl in ctls.items():
                r = run_closed_loop(ctl, plants, sc, ccfg.episodes, ccfg.T, ccfg.seed, name=name)
                res[sc][name] = [r]
                log(f"{sc:9s} {name:10s} median band {r.median_band_reward:.3f} ({r.seconds:.1f} s)")

    child_cpu = 0.0
    results: dict[int, dict] = {}  # seed -> {scenario: ClosedLoopResult}

    def record(seed, by_sc, cpu):
        """Store one seed's results; the JSON is rewritten whenever a seed is complete."""
        nonlocal child_cpu
        child_cpu += cpu
        results.setdefault(seed, {}).update(by_sc)
        if len(results[seed]) == len(proto.scenarios):
            done = [s for s in proto.training_seeds if len(results.get(s, {})) == len(proto.scenarios)]
            for sc in proto.scenarios:
                res[sc][cfg.name] = [results[s][sc] for s in done]
            doc["cells"] = _cells(res, proto)
            doc["seeds_done"] = done
            doc["seconds"] = time.perf_counter() - t_start
            doc["cpu_seconds"] = time.process_time() - cpu_start + child_cpu
            _write(out, doc)

    models: dict[int, dict] = {}
    if cfg.workers > 1:
        # every (seed, scenario) is one job: models are trained first (one job per seed), then evaluated
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

        with ProcessPoolExecutor(cfg.workers, mp_context=mp.get_context("spawn")) as pool:
            pending = {pool.submit(_train_job, cfg, seed, None if rd is None else str(rd)): ("train", seed)
                       for seed, rd in zip(proto.training_seeds, run_dirs)}
            run_baselines()  # here, while the workers train
            while pending:
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    kind, seed = pending.pop(fut)
                    if kind == "train":
                        rd, cpu = fut.result()
                        child_cpu += cpu
                        models[seed] = _guard(plants, rd, cfg.allow_train_data, log)
                        for sc in proto.scenarios:
                            pending[pool.submit(_eval_job, cfg, seed, rd, sc)] = ("eval", seed)
                    else:
                        r, cpu = fut.result()
                        log(f"{r.scenario:9s} {cfg.name} seed {seed}: median band {r.median_band_reward:.3f} "
                            f"(oracle {res[r.scenario]['oracle'][0].median_band_reward:.3f}; {r.seconds:.0f} s)")
                        record(seed, {r.scenario: r}, cpu)
    else:
        run_baselines()
        for seed, rd in zip(proto.training_seeds, run_dirs):
            rd, cpu = _train_job(cfg, seed, None if rd is None else str(rd), log)
            child_cpu += cpu
            models[seed] = _guard(plants, rd, cfg.allow_train_data, log)
            for sc in proto.scenarios:
                r, _ = _eval_job(cfg, seed, rd, sc)
                log(f"{sc:9s} {cfg.name} seed {seed}: median band {r.median_band_reward:.3f} "
                    f"(oracle {res[sc]['oracle'][0].median_band_reward:.3f}; {r.seconds:.0f} s)")
                record(seed, {sc: r}, 0.0)
        child_cpu = 0.0  # all in this process
    doc["models"] = [models[s] for s in proto.training_seeds]
    doc["complete"] = True
    doc["cells"] = _cells(res, proto)
    doc["seconds"] = time.perf_counter() - t_start
    doc["cpu_seconds"] = time.process_time() - cpu_start + child_cpu
    doc["markdown"] = study_markdown(doc)
    _write(out, doc)
    log(doc["markdown"])
    log(f"wrote {out} ({doc['seconds']:.0f} s wall, {doc['cpu_seconds']:.0f} s CPU)")
    return doc


def _train_job(cfg: StudyConfig, seed: int, run_dir: str | None, log: Callable[[str], None] | None = None):
    """The model of one training seed: ``run_dir`` when given, else generated and trained (cached).

    Returns ``(run folder, CPU seconds)``; runs in a worker process when ``cfg.workers > 1``.
    """
    cpu0 = time.process_time()
    rd = Path(run_dir) if run_dir else _make_model(cfg, seed, log or (lambda m: print(m, flush=True)))
    return rd, time.process_time() - cpu0


def _eval_job(cfg: StudyConfig, seed: int, run_dir, scenario: str):
    """The DDPM controller of one seed on the split's plants in one scenario: ``(ClosedLoopResult, CPU s)``."""
    from diffusion.regression import load_controller

    from .closedloop import run_closed_loop

    cpu0 = time.process_time()
    proto = cfg.protocol
    plants = proto.plants(cfg.topology, cfg.N, cfg.family)
    ctl = load_controller(str(run_dir), sampler=cfg.sampler, steps=cfg.sampler_steps, samples=cfg.samples, seed=seed,
                          governor=cfg.governor, init_noise=cfg.init_noise, combine=cfg.combine,
                          **other_grid(run_dir, cfg.N, cfg.tiling))
    from .baselines import SetpointLead

    ctl = SetpointLead.around(ctl, cfg.setpoint_lead, cfg.still_approach, cfg.first_approach)
    ccfg = proto.closed_loop_config()
    r = run_closed_loop(ctl, plants, scenario, ccfg.episodes, ccfg.T, ccfg.seed, name=cfg.name)
    return r, time.process_time() - cpu0


def _cells(res: dict, proto: Protocol) -> dict:
    """``{scenario: {controller: summarise_cell(...)}}``, the oracle included (ratio 1).

    With a ``pid`` column, every other controller's entry also gets ``vs_pid``: its cell statistic over PID's
    and the paired bootstrap interval of that ratio (``eval.protocol.paired_ratio``; the same plant draws for
    both, on the same episodes), which is what "not below PID beyond the interval" reads.
    """
    out = {}
    for sc, by in res.items():
        ob, oe = stack_results(by["oracle"])
        pid = stack_results(by["pid"])[0] if "pid" in by else None
        out[sc] = {}
        for name, runs in by.items():
            b, e = stack_results(runs)
            rng = np.random.default_rng([proto.bootstrap_seed, len(out), len(out[sc])])
            out[sc][name] = summarise_cell(b, e, ob, oe, rng, n_boot=proto.n_boot, confidence=proto.confidence)
            if pid is not None and name not in ("pid", "oracle"):
                # its own stream, so that the entries above keep the bytes they had before ``vs_pid`` existed
                rng = np.random.default_rng([proto.bootstrap_seed, len(out), len(out[sc]), 1])
                out[sc][name]["vs_pid"] = paired_ratio(b, pid, rng, n_boot=proto.n_boot, confidence=proto.confidence)
    return out
