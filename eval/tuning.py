"""Automatic tuning of the parametrised baselines (PID, LQR) per plant family, on training plants only.

    from eval.tuning import tune
    pid_tuning = tune("pid", "gain", topology="independent", N=8, seed=0)   # or tune("lqr", ...)
    pid = pid_tuning.controller()          # PIDController with the tuned gains
    pid_tuning.to_dict()                   # gains, score, plants, seed, every point tried (JSON-ready)

The objective is the mean, over scenarios, of the median closed-loop band reward (DESIGN §6) on a few
``training_plants`` (seeds disjoint from ``heldout_plants``). The search is a coordinate search over a log
grid of each parameter: start from the middle of the grid (or a given point), then sweep one parameter at a time with
the others fixed until no sweep improves (at most ``sweeps`` rounds). Written by hand because the objective
is a handful of cheap, noise-free (seeded) closed-loop runs on a discrete grid; scipy's optimisers want a
continuous, smooth objective.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from .baselines import LQRController, PIDController
from .closedloop import ClosedLoopConfig, run_closed_loop, training_plants

__all__ = [
    "PID_GRID",
    "LQR_GRID",
    "Tuning",
    "coordinate_search",
    "TUNED",
    "tune",
]

PID_GRID: dict[str, tuple[float, ...]] = {
    "kp": (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0),
    "ki": (0.0, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0),
    "kd": (0.0, 0.1, 0.3, 1.0, 3.0, 10.0),
}
"""Values tried per PID gain (normalised error units, per step)."""

LQR_GRID: dict[str, tuple[float, ...]] = {"rho": (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 0.1, 1.0)}
"""Values tried for the LQR action weight."""


@dataclass(frozen=True)
class Tuning:
    """Outcome of a tuning run: the chosen parameters and how they were found."""

    controller_name: str
    params: dict
    """The chosen parameters (keyword arguments of the controller)."""
    score: float
    """Objective at ``params``: mean over scenarios of the median band reward on the training plants."""
    family: str
    topology: str
    N: int
    n_plants: int
    plant_seed: int
    """Seed passed to ``training_plants``."""
    config: ClosedLoopConfig
    tried: tuple = field(default=(), repr=False)
    """Every ``(params, score)`` evaluated, in order."""
    plant_kwargs: dict = field(default_factory=dict)
    """Extra ``make_plant`` arguments of the training plants (dt, block, coupling, ...)."""

    def controller(self):
        return TUNED[self.controller_name]["cls"](**self.params)

    def to_dict(self) -> dict:
        return {
            "controller": self.controller_name,
            "params": dict(self.params),
            "score": self.score,
            "objective": "mean over scenarios of the median band reward on training plants",
            "family": self.family,
            "topology": self.topology,
            "N": self.N,
            "n_plants": self.n_plants,
            "plant_seed": self.plant_seed,
            "plants": "eval.closedloop.training_plants(topology, N, family, n_plants, plant_seed, **plant_kwargs)",
            "plant_kwargs": dict(self.plant_kwargs),
            "scenarios": list(self.config.scenarios),
            "episodes": self.config.episodes,
            "T": self.config.T,
            "episode_seed": self.config.seed,
            "tried": [{"params": dict(p), "score": s} for p, s in self.tried],
        }


def coordinate_search(
    objective: Callable[[dict], float],
    grid: Mapping[str, Sequence[float]],
    start: Mapping[str, float] | None = None,
    sweeps: int = 3,
) -> tuple[dict, float, list]:
    """Maximise ``objective(params)`` over the product grid by sweeping one parameter at a time.

    Parameters
    ----------
    objective : callable dict -> float
        Higher is better; evaluated at most once per distinct point (memoised).
    grid : mapping name -> values
    start : mapping name -> value, optional
        Starting point (default: the middle value of each parameter's grid).
    sweeps : int
        Maximum number of rounds over all parameters.

    Returns
    -------
    (best params, best score, [(params, score), …] in evaluation order)
    """
    names = list(grid)
    cur = {k: (start[k] if start and k in start else grid[k][len(grid[k]) // 2]) for k in names}
    memo: dict[tuple, float] = {}
    tried: list = []

    def f(p):
        key = tuple(p[k] for k in names)
        if key not in memo:
            memo[key] = float(objective(dict(p)))
            tried.append((dict(p), memo[key]))
        return memo[key]

    best = f(cur)
    for _ in range(max(1, sweeps)):
        improved = False
        for k in names:
            for v in grid[k]:
                cand = {**cur, k: v}
                sc = f(cand)
                if sc > best + 1e-12:
                    best, cur, improved = sc, cand, True
        if not improved:
            break
    return cur, best, tried


TUNED: dict[str, dict] = {
    "pid": {"cls": PIDController, "grid": PID_GRID, "start": {"kp": 2.0, "ki": 0.1, "kd": 0.0}, "sweeps": 3},
    "lqr": {"cls": LQRController, "grid": LQR_GRID, "start": None, "sweeps": 1},
}
"""Tunable baselines: controller class, default grid, starting point and sweeps of ``coordinate_search``."""


def tune(
    controller: str,
    family: str,
    topology: str = "independent",
    N: int = 8,
    *,
    n_plants: int = 3,
    seed: int = 0,
    config: ClosedLoopConfig | None = None,
    grid: Mapping[str, Sequence[float]] | None = None,
    sweeps: int | None = None,
    plant_kwargs: Mapping | None = None,
) -> Tuning:
    """Tune a baseline's parameters (``pid``: kp, ki, kd; ``lqr``: the action weight rho) for a plant family
    on ``n_plants`` training plants.

    Default objective: all three scenarios, 8 episodes of T = 50 per plant (episode seed = ``seed``; the
    plants are ``training_plants(topology, N, family, n_plants, seed)``). ``grid`` and ``sweeps`` default to
    the controller's in ``TUNED``. A few seconds at N = 8. Returns a ``Tuning``; ``.controller()`` is the
    tuned controller.
    """
    if controller not in TUNED:
        raise ValueError(f"unknown tunable controller {controller!r}; choose one of {', '.join(TUNED)}")
    spec = TUNED[controller]
    cfg = config or ClosedLoopConfig(episodes=8, T=50, seed=seed)
    plants = training_plants(topology, N, family, n=n_plants, seed=seed, **(plant_kwargs or {}))

    def objective(params):
        ctl = spec["cls"](**params)
        return np.mean([
            run_closed_loop(ctl, plants, sc, cfg.episodes, cfg.T, cfg.seed, state_block=cfg.state_block).median_band_reward
            for sc in cfg.scenarios
        ])

    params, score, tried = coordinate_search(objective, spec["grid"] if grid is None else grid, spec["start"],
                                             spec["sweeps"] if sweeps is None else sweeps)
    return Tuning(controller, params, score, family, topology, int(N), int(n_plants), int(seed), cfg, tuple(tried),
                  dict(plant_kwargs or {}))
