"""Closed-loop setpoint tracking on held-out plants: the runner and the controller comparison (DESIGN §6).

    from eval.closedloop import ClosedLoopConfig, heldout_plants, run_closed_loop, compare
    plants = heldout_plants("independent", 8, "gain", n=2, seed=0)
    res = run_closed_loop(PIDController(), plants, "constant", episodes=16, T=50, seed=0)
    cmp = compare({"zero": ZeroController(), "pid": PIDController()}, plants, ClosedLoopConfig())
    cmp.median("constant", "pid"), cmp.ratio("constant", "pid"), cmp.to_dict()

Episode convention (shared with the generator's ``setpoint`` policy): ``x_0 = plant.reset(E, rng)``; the first
action ``a_0 = 0`` is a probe step every controller shares; from t = 1 the controller acts on the real
``(s_{t-1}, a_{t-1}, s_t, sp_{t+1})``. An episode of T steps applies ``a_0 … a_{T-1}`` and visits
``s_0 … s_T``; it is scored on the T - 1 outputs the controller chose, ``s_2 … s_T`` against
``sp_2 … sp_T`` (band reward and normalised RMSE of ``eval.metrics``).

Episodes of one plant run as one batch. A controller that binds to no plant (no ``for_plant``) and observes
no state (a DDPM controller) acts on every plant's episodes at once, one call per step; others loop plants.
Initial states and setpoints depend only on ``(seed, plant index, scenario)``, never on the controller, so
every controller (the oracle included) meets
the same episodes and ratios to the oracle compare like with like.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import numpy as np

from datagen.schema import InputError
from datagen.setpoints import ALL_SCENARIOS, SCENARIOS  # one definition, in datagen

from .metrics import band_reward, median_band_reward, tracking_nrmse

__all__ = [
    "SCENARIOS",
    "ALL_SCENARIOS",
    "HELDOUT_SEED_TAG",
    "TRAINING_SEED_TAG",
    "ClosedLoopConfig",
    "ClosedLoopResult",
    "Comparison",
    "heldout_plants",
    "training_plants",
    "run_closed_loop",
    "compare",
]

# SCENARIOS: the draft's three setpoint tests (DESIGN §6), in table order, the default of ``ClosedLoopConfig``;
# ALL_SCENARIOS adds ``per-cell`` and ``fast`` (independent setpoints per cell), which every runner accepts.

HELDOUT_SEED_TAG = 0x5E7E7A1
"""First word of the seed of held-out plants, so they never coincide with the plants datasets draw."""

TRAINING_SEED_TAG = 0x7A1E0
"""First word of the seed of the plants baselines are tuned on (disjoint from the held-out ones)."""


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What a closed-loop comparison runs (the plants are passed separately)."""

    scenarios: tuple[str, ...] = SCENARIOS
    """Setpoint scenarios to run, each of ``ALL_SCENARIOS`` (default: the draft's three)."""
    episodes: int = 16
    """Episodes per plant, run as one batch."""
    T: int = 50
    """Steps per episode (actions a_0 … a_{T-1}); scored on the T - 1 steps the controller chose."""
    seed: int = 0
    """Seed of the initial states and setpoints (the same for every controller)."""
    state_block: int = 1
    """Block size of the random initial states (DESIGN §2, division)."""
    keep_traces: bool = False
    """Keep s, a, setpoint trajectories (float32) in the results, for plots."""

    def __post_init__(self):
        bad = [s for s in self.scenarios if s not in ALL_SCENARIOS]
        if bad:
            raise InputError(f"unknown scenario {bad[0]!r}; scenarios are {','.join(ALL_SCENARIOS)}")
        if self.episodes < 1:
            raise InputError(f"episodes must be >= 1, got {self.episodes}")
        if self.T < 2:
            raise InputError(f"T must be >= 2 (a_0 is the shared probe step), got {self.T}")


@dataclass(frozen=True)
class ClosedLoopResult:
    """Per-episode scores of one controller in one scenario over all plants (episodes plant-major)."""

    controller: str
    scenario: str
    band: np.ndarray
    """(E_total,) band reward per episode."""
    nrmse: np.ndarray
    """(E_total,) normalised tracking RMSE per episode."""
    plant_index: np.ndarray
    """(E_total,) int: which plant (position in the plant list) each episode ran on."""
    T: int
    seed: int
    seconds: float
    """Wall time of the run, controller and plant together."""
    clipped: float
    """Share of the controller's actions outside [-1, 1] (clipped before they were applied)."""
    traces: dict | None = field(default=None, repr=False)
    """With ``keep_traces``: ``s`` (E, T+1, N, N), ``a`` (E, T, N, N), ``sp`` (E, T+1, N, N) float32."""

    @property
    def median_band_reward(self) -> float:
        return median_band_reward(self.band)

    @property
    def median_nrmse(self) -> float:
        return float(np.median(self.nrmse))

    def to_dict(self) -> dict:
        return {
            "median_band_reward": self.median_band_reward,
            "mean_band_reward": float(np.mean(self.band)),
            "median_nrmse": self.median_nrmse,
            "episodes": int(self.band.size),
            "clipped": self.clipped,
            "seconds": self.seconds,
            "band_rewards": [float(v) for v in self.band],
        }


def _plants_with_tag(tag, topology, N, family, n, seed, **plant_kwargs):
    from datagen import make_plant

    return [
        make_plant(topology, N, family, rng=np.random.default_rng([tag, int(seed), i]), **plant_kwargs)
        for i in range(int(n))
    ]


def heldout_plants(topology: str, N: int, family: str = "first-order", n: int = 2, seed: int = 0, **plant_kwargs):
    """``n`` plants for evaluation, drawn with seeds ``[HELDOUT_SEED_TAG, seed, i]`` (never training plants)."""
    return _plants_with_tag(HELDOUT_SEED_TAG, topology, N, family, n, seed, **plant_kwargs)


def training_plants(topology: str, N: int, family: str = "first-order", n: int = 3, seed: int = 0, **plant_kwargs):
    """``n`` plants for tuning baselines, seeds ``[TRAINING_SEED_TAG, seed, i]``, disjoint from held-out ones."""
    return _plants_with_tag(TRAINING_SEED_TAG, topology, N, family, n, seed, **plant_kwargs)


def _as_plant_list(plants) -> list:
    if hasattr(plants, "step") and hasattr(plants, "reset"):
        return [plants]
    out = list(plants)
    if not out:
        raise InputError("no plants to evaluate on")
    return out


def _bind(controller, plant):
    bind = getattr(controller, "for_plant", None)
    return bind(plant) if callable(bind) else controller


def _name(controller) -> str:
    return str(getattr(controller, "name", type(controller).__name__))


def run_closed_loop(
    controller,
    plants,
    scenario: str = "constant",
    episodes: int = 16,
    T: int = 50,
    seed: int = 0,
    *,
    keep_traces: bool = False,
    state_block: int = 1,
    name: str | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` closed loop on every plant, ``episodes`` at once per plant.

    Parameters
    ----------
    controller
        Anything with ``act(s_prev, a_prev, s, setpoint) -> a`` ((B, N, N) float32 in and out); optional
        ``reset(batch)``, ``for_plant(plant)`` (called once per plant, returns the bound controller) and
        ``needs_state`` + ``observe(x)`` (x: (B, n_x), called before every ``act``).
    plants : Plant or sequence of Plant
        Held-out plants (``heldout_plants``), all of one grid size N.
    scenario : str
        One of ``ALL_SCENARIOS``; setpoints from ``datagen.setpoints.make_setpoints``.
    episodes, T, seed, state_block, keep_traces
        As in ``ClosedLoopConfig``.
    name : str, optional
        Name recorded in the result (default: the controller's ``name`` attribute or class name).

    Returns
    -------
    ClosedLoopResult
    """
    from datagen.setpoints import make_setpoints, reachable_range

    cfg = ClosedLoopConfig(scenarios=(scenario,), episodes=episodes, T=T, seed=seed, state_block=state_block,
                           keep_traces=keep_traces)
    plant_list = _as_plant_list(plants)
    sc = ALL_SCENARIOS.index(scenario)  # the draft's three keep their index, so their episodes are unchanged
    E = cfg.episodes
    N = plant_list[0].N
    if any(p.N != N for p in plant_list):
        raise InputError("every plant of one closed-loop run must have the same grid size N")
    # A controller that binds to no plant and needs no state acts once per step on every plant's episodes
    # (one batch of P * E); one that binds (``for_plant``) or observes states runs plant by plant.
    binds = callable(getattr(controller, "for_plant", None)) or bool(getattr(controller, "needs_state", False))
    groups = [[p] for p in range(len(plant_list))] if binds else [list(range(len(plant_list)))]
    x, sp, s_hist, a_hist = {}, {}, {}, {}
    for p, plant in enumerate(plant_list):
        rng_x = np.random.default_rng([int(seed), p, 0])
        rng_sp = np.random.default_rng([int(seed), p, 1, sc])
        x[p] = plant.reset(E, rng_x, state_block=state_block)
        sp[p] = np.asarray(make_setpoints(scenario, plant, E, T, rng_sp), dtype=np.float64)
        if sp[p].shape != (E, T + 1, N, N):
            raise ValueError(f"make_setpoints returned shape {sp[p].shape}, expected {(E, T + 1, N, N)}")
        s_hist[p] = np.empty((E, T + 1, N, N))
        a_hist[p] = np.zeros((E, T, N, N))
        s_hist[p][:, 0] = plant.output(x[p])
        x[p], s_hist[p][:, 1] = plant.step(x[p], a_hist[p][:, 0])  # a_0 = 0: the shared probe step
    n_clipped = n_actions = 0
    f32 = np.float32
    t0 = time.perf_counter()
    for group in groups:
        ctl = _bind(controller, plant_list[group[0]]) if binds else controller
        B = E * len(group)
        if callable(getattr(ctl, "reset", None)):
            ctl.reset(B)
        needs_state = bool(getattr(ctl, "needs_state", False))
        for t in range(1, T):
            if needs_state:
                ctl.observe(np.concatenate([x[p] for p in group]))
            cat = lambda h, k: np.concatenate([h[p][:, k] for p in group]).astype(f32)  # noqa: E731
            a = ctl.act(cat(s_hist, t - 1), cat(a_hist, t - 1), cat(s_hist, t), cat(sp, t + 1))
            a = np.asarray(a, dtype=np.float64)
            if a.shape != (B, N, N):
                raise ValueError(f"controller {_name(ctl)!r} returned actions of shape {a.shape}, expected {(B, N, N)}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"controller {_name(ctl)!r} returned non-finite actions at step {t}")
            n_clipped += int((np.abs(a) > 1.0 + 1e-6).sum())
            n_actions += a.size
            a = np.clip(a, -1.0, 1.0)
            for j, p in enumerate(group):
                a_hist[p][:, t] = a[j * E:(j + 1) * E]
                x[p], s_hist[p][:, t + 1] = plant_list[p].step(x[p], a_hist[p][:, t])
    bands, errs, idx = [], [], []
    for p, plant in enumerate(plant_list):
        reach = np.asarray(reachable_range(plant), dtype=np.float64)
        bands.append(band_reward(s_hist[p][:, 2:], sp[p][:, 2:], reach))
        errs.append(tracking_nrmse(s_hist[p][:, 2:], sp[p][:, 2:], reach))
        idx.append(np.full(E, p, dtype=np.int64))
    traces = None
    if keep_traces:
        traces = {k: np.concatenate([h[p] for p in range(len(plant_list))]).astype(np.float32)
                  for k, h in (("s", s_hist), ("a", a_hist), ("sp", sp))}
    return ClosedLoopResult(
        controller=name or _name(controller),
        scenario=scenario,
        band=np.concatenate(bands),
        nrmse=np.concatenate(errs),
        plant_index=np.concatenate(idx),
        T=int(T),
        seed=int(seed),
        seconds=time.perf_counter() - t0,
        clipped=n_clipped / max(n_actions, 1),
        traces=traces,
    )


@dataclass(frozen=True)
class Comparison:
    """Every controller in every scenario on the same episodes; ``results[scenario][controller]``."""

    results: Mapping[str, Mapping[str, ClosedLoopResult]]
    oracle: str
    """Key of the oracle among the controllers (the ratios' denominator)."""
    config: ClosedLoopConfig

    @property
    def scenarios(self) -> list[str]:
        return list(self.results)

    @property
    def controllers(self) -> list[str]:
        return list(next(iter(self.results.values())))

    def median(self, scenario: str, controller: str) -> float:
        return self.results[scenario][controller].median_band_reward

    def ratio(self, scenario: str, controller: str) -> float:
        """Median band reward of ``controller`` over the oracle's median on the same episodes."""
        ref = self.median(scenario, self.oracle)
        return self.median(scenario, controller) / ref if ref > 0 else float("nan")

    def rewards(self) -> dict:
        """``{scenario: {controller: [per-episode band reward]}}`` (for box plots)."""
        return {s: {c: [float(v) for v in r.band] for c, r in by.items()} for s, by in self.results.items()}

    def to_dict(self) -> dict:
        """``{scenario: {controller: {median_band_reward, ratio_to_oracle, median_nrmse, …}}}`` (JSON-ready)."""
        out = {}
        for s, by in self.results.items():
            out[s] = {}
            for c, r in by.items():
                d = r.to_dict()
                d["ratio_to_oracle"] = self.ratio(s, c)
                out[s][c] = d
        return out


def compare(
    controllers: Mapping[str, object],
    plants,
    config: ClosedLoopConfig | None = None,
    *,
    oracle: str = "oracle",
    progress: Callable[[str], None] | None = None,
) -> Comparison:
    """Run every controller in every scenario of ``config`` on the same plants and episodes.

    Parameters
    ----------
    controllers : mapping name -> controller
        Baselines, ``DiffusionController``s, anything with ``act``. When ``oracle`` is not among them the
        one-step oracle (``eval.baselines.OracleController``) is added under that name, last.
    plants : Plant or sequence of Plant
    config : ClosedLoopConfig
    oracle : str
        Name of the oracle entry, the denominator of every ratio.
    progress : callable, optional
        Called with a one-line message after each run (e.g. ``print``).

    Returns
    -------
    Comparison
    """
    from .baselines import OracleController

    cfg = config or ClosedLoopConfig()
    ctls = dict(controllers)
    if oracle not in ctls:
        ctls[oracle] = OracleController()
    plant_list = _as_plant_list(plants)
    results: dict[str, dict[str, ClosedLoopResult]] = {}
    for scenario in cfg.scenarios:
        results[scenario] = {}
        for cname, ctl in ctls.items():
            r = run_closed_loop(ctl, plant_list, scenario, cfg.episodes, cfg.T, cfg.seed,
                                keep_traces=cfg.keep_traces, state_block=cfg.state_block, name=cname)
            results[scenario][cname] = r
            if progress:
                progress(f"{scenario:9s} {cname:12s} median band {r.median_band_reward:.3f} "
                         f"nrmse {r.median_nrmse:.3f} ({r.seconds:.1f} s)")
    return Comparison(results=results, oracle=oracle, config=cfg)

