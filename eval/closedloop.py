"""Closed-loop setpoint tracking on held-out plants: the runner, its config and result (DESIGN §6). The
comparison of several controllers on the same episodes is ``eval.compare``.

    from eval.closedloop import ClosedLoopConfig, heldout_plants, run_closed_loop
    plants = heldout_plants("independent", 8, "gain", n=2, seed=0)
    res = run_closed_loop(PIDController(), plants, "constant", episodes=16, T=50, seed=0)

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

Plant switching (issue 16, the draft's Fig. 2): with ``ClosedLoopConfig(switch_at=K, switch=kind)`` every
episode's plant is replaced at step K by ``datagen.switching.switch_plant(plant, kind, ...)`` (drawn from
``(seed, plant index, 2)``, the same for every controller and every episode of a plant): ``x_{K+1}`` is the
new plant's step from the carried-over state ``x_K`` (what that keeps, per kind, is in
``datagen.switching``), and post-switch setpoints the new plant cannot reach are clipped
(``switched_setpoints``). Controllers are not told, except those with ``plant_changed(new_plant)`` (the
oracle), which the runner calls before the step-K action; PID, LQR and bang-bang stay as ``for_plant`` made
them on the original plant; a DDPM controller sees only its channels. Scores after the switch use the new
plant's reach; ``recovery_times`` and ``band_reward_after`` (``eval.metrics``) are kept per episode on the
cells the switch changed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from datagen.errors import InputError
from datagen.setpoints import ALL_SCENARIOS, SCENARIOS  # one definition, in datagen

from .metrics import (AFTER_SWITCH_WINDOW, RECOVERY_HOLD, band_reward, band_reward_after, median_band_reward,
                      median_recovery, recovery_times, tracking_nrmse)

__all__ = [
    "SCENARIOS",
    "ALL_SCENARIOS",
    "HELDOUT_SEED_TAG",
    "TRAINING_SEED_TAG",
    "ClosedLoopConfig",
    "ClosedLoopResult",
    "heldout_plants",
    "training_plants",
    "run_closed_loop",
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
    switch_at: int | None = None
    """Step K at which every episode's plant switches (``x_{K+1}`` is the new plant's), or None: no switch.
    1 <= K <= T - 3, so at least ``RECOVERY_HOLD`` outputs follow the switch."""
    switch: str = "gain-flip"
    """Kind of switch, one of ``datagen.switching.SWITCHES`` (``redraw``, ``gain-flip``, ``scale``)."""
    switch_share: float = 0.5
    """Share of the cells whose actuator flips or scales (``gain-flip``, ``scale``)."""
    switch_scale: float = 0.5
    """Factor on the switched cells' actuators (``scale``)."""

    def __post_init__(self):
        bad = [s for s in self.scenarios if s not in ALL_SCENARIOS]
        if bad:
            raise InputError(f"unknown scenario {bad[0]!r}; scenarios are {','.join(ALL_SCENARIOS)}")
        if self.episodes < 1:
            raise InputError(f"episodes must be >= 1, got {self.episodes}")
        if self.T < 2:
            raise InputError(f"T must be >= 2 (a_0 is the shared probe step), got {self.T}")
        if self.switch_at is not None:
            from datagen.switching import check_switch

            check_switch(self.switch, self.switch_share, self.switch_scale)
            if int(self.switch_at) != self.switch_at or not 1 <= self.switch_at <= self.T - RECOVERY_HOLD:
                raise InputError(f"switch_at must be an integer in [1, T - {RECOVERY_HOLD}] = "
                                 f"[1, {self.T - RECOVERY_HOLD}], got {self.switch_at}")

    def switch_kwargs(self) -> dict:
        """The switch fields as keyword arguments of ``run_closed_loop``."""
        return {"switch_at": self.switch_at, "switch": self.switch, "switch_share": self.switch_share,
                "switch_scale": self.switch_scale}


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
    recovery: np.ndarray | None = field(default=None, repr=False)
    """With a switch: (E_total, N, N) ``recovery_times`` of every cell (inf: never recovered)."""
    changed: np.ndarray | None = field(default=None, repr=False)
    """With a switch: (E_total, N, N) bool, the cells whose gain the switch changed."""
    band_after: np.ndarray | None = field(default=None, repr=False)
    """With a switch: (E_total,) ``band_reward_after`` on the changed cells."""
    switch_at: int | None = None
    """Step K of the switch, or None."""

    @property
    def median_band_reward(self) -> float:
        return median_band_reward(self.band)

    @property
    def median_nrmse(self) -> float:
        return float(np.median(self.nrmse))

    @property
    def median_recovery(self) -> float | None:
        """Median recovery time over the changed cells of every episode (inf: most never recover)."""
        return None if self.recovery is None else median_recovery(self.recovery, self.changed)

    @property
    def never_recovered(self) -> float | None:
        """Share of the changed cells that never recovered within the episode."""
        return None if self.recovery is None else float(np.mean(~np.isfinite(self.recovery[self.changed])))

    @property
    def median_band_after(self) -> float | None:
        """Median over episodes of the band reward on the changed cells in the steps after the switch."""
        return None if self.band_after is None else float(np.median(self.band_after))

    def to_dict(self) -> dict:
        out = {
            "median_band_reward": self.median_band_reward,
            "mean_band_reward": float(np.mean(self.band)),
            "median_nrmse": self.median_nrmse,
            "episodes": int(self.band.size),
            "clipped": self.clipped,
            "seconds": self.seconds,
            "band_rewards": [float(v) for v in self.band],
        }
        if self.recovery is not None:
            rec = self.median_recovery
            out.update({"switch_at": self.switch_at, "median_recovery": rec if np.isfinite(rec) else None,
                        "never_recovered": self.never_recovered, "median_band_after": self.median_band_after})
        return out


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
    switch_at: int | None = None,
    switch: str = "gain-flip",
    switch_share: float = 0.5,
    switch_scale: float = 0.5,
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
    episodes, T, seed, state_block, keep_traces, switch_at, switch, switch_share, switch_scale
        As in ``ClosedLoopConfig`` (the module docstring says what a switch does).
    name : str, optional
        Name recorded in the result (default: the controller's ``name`` attribute or class name).

    Returns
    -------
    ClosedLoopResult
    """
    from datagen.setpoints import make_setpoints, reachable_range
    from datagen.switching import switch_plant, switched_setpoints

    cfg = ClosedLoopConfig(scenarios=(scenario,), episodes=episodes, T=T, seed=seed, state_block=state_block,
                           keep_traces=keep_traces, switch_at=switch_at, switch=switch, switch_share=switch_share,
                           switch_scale=switch_scale)
    K = cfg.switch_at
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
    reach_t, new_plants, changed, reach_new = {}, {}, {}, {}
    for p, plant in enumerate(plant_list):
        rng_x = np.random.default_rng([int(seed), p, 0])
        rng_sp = np.random.default_rng([int(seed), p, 1, sc])
        x[p] = plant.reset(E, rng_x, state_block=state_block)
        sp[p] = np.asarray(make_setpoints(scenario, plant, E, T, rng_sp), dtype=np.float64)
        if sp[p].shape != (E, T + 1, N, N):
            raise ValueError(f"make_setpoints returned shape {sp[p].shape}, expected {(E, T + 1, N, N)}")
        reach = np.asarray(reachable_range(plant), dtype=np.float64)
        reach_t[p] = np.broadcast_to(reach, (1, T + 1, N, N))  # reach of the plant that made s_t
        if K is not None:
            new_plants[p], changed[p] = switch_plant(plant, cfg.switch, np.random.default_rng([int(seed), p, 2]),
                                                     share=cfg.switch_share, scale=cfg.switch_scale)
            sp[p] = switched_setpoints(sp[p], K, new_plants[p])
            reach_new[p] = np.asarray(reachable_range(new_plants[p]), dtype=np.float64)
            reach_t[p] = reach_t[p].copy()
            reach_t[p][:, K + 1:] = reach_new[p]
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
        current = {p: plant_list[p] for p in group}
        for t in range(1, T):
            if t == K:
                current = {p: new_plants[p] for p in group}
                tell = getattr(ctl, "plant_changed", None)
                if callable(tell) and len(group) == 1:  # only a controller bound to one plant can be told
                    tell(new_plants[group[0]])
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
                x[p], s_hist[p][:, t + 1] = current[p].step(x[p], a_hist[p][:, t])
    bands, errs, idx, recs, chgs, afters = [], [], [], [], [], []
    for p, plant in enumerate(plant_list):
        bands.append(band_reward(s_hist[p][:, 2:], sp[p][:, 2:], reach_t[p][:, 2:]))
        errs.append(tracking_nrmse(s_hist[p][:, 2:], sp[p][:, 2:], reach_t[p][:, 2:]))
        if K is not None:
            recs.append(recovery_times(s_hist[p][:, K + 1:], sp[p][:, K + 1:], reach_new[p]))
            chgs.append(np.broadcast_to(changed[p], (E, N, N)))
            afters.append(band_reward_after(s_hist[p][:, K + 1:], sp[p][:, K + 1:], reach_new[p], changed[p],
                                            window=AFTER_SWITCH_WINDOW))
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
        recovery=np.concatenate(recs) if K is not None else None,
        changed=np.concatenate(chgs) if K is not None else None,
        band_after=np.concatenate(afters) if K is not None else None,
        switch_at=K,
    )
