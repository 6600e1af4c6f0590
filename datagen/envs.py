"""Gymnasium setpoint environments over the datagen plants (the draft's SPRL environments, §4-§5).

- ``setpoint/LTI-v0`` (``LTIEnv``): one SISO LTI cell of a chosen family (a 1×1 ``Plant``, ``single_cell_plant``);
  observation ``[a_{t-1}, s_{t-1}, s_t, sp_{t+1}]`` (draft eq. 4), float32 (4,); action ``Box([-1], [1])``;
  reward draft eq. 8 on the reached ``s_{t+1}`` (``datagen.metrics.band_score``); ``truncated`` after ``horizon`` steps.
- ``setpoint/LTIDiscrete-v0``: the same with ``Discrete(n_actions)`` actions ``linspace(-1, 1, n_actions)``.
- ``setpoint/LTIGrid-v0`` (``LTIGridVectorEnv``): a native ``gymnasium.vector.VectorEnv`` over one ``Plant``
  of any topology, one sub-environment per run of the batch, all stepped together by ``Plant.step``;
  observation (num_envs, 4, N, N) with channels ``OBS_CHANNELS``; reward per env = mean over cells of eq. 8
  (per-cell rewards in ``info["cell_reward"]``). Make it with ``gymnasium.make_vec``.
- ``setpoint/CartPole-v1``: ``SetpointWrapper`` around ``CartPole-v1`` on the pole angle (draft §5.1).

Conventions (contract of the datagen package): the band of cell k is ``|s - sp| <= 0.05 * 2 * reach_k``
(``reachable_range``); setpoints come from ``make_setpoints`` (within 0.9 reach); an episode starts with
``x0 = plant.reset(...)`` and the probe action ``a_0 = 0``, so the first observation is
``[0, s_0, s_1, sp_2]`` and the agent acts from t = 1 on, like every controller of ``eval``.

Plant switching (issue 16): ``switch_at=K`` (constructor, or ``reset(options={"switch_at": K, "switch":
"redraw"|"gain-flip"|"scale", "switch_share": ..., "switch_scale": ...})``) replaces the plant at time K of
every episode, exactly as ``eval.closedloop.ClosedLoopConfig(switch_at=K)`` does: the step from ``s_K`` to
``s_{K+1}`` (the agent's K-th action) is the first one the switched plant makes, from the carried-over state
(``datagen.switching``); post-switch setpoints it cannot reach are clipped, and rewards after the switch use
its band. The switched plant is drawn from the env's generator at each ``reset()`` call (``LTIEnv``: one per
episode, after any plant resample; ``LTIGrid-v0``: one for all sub-environments, kept by their autoresets and
by a ``reset_mask`` reset that names no switch option).
Reset options hold for that call and the autoresets after it; the constructor's values are the defaults.
Observations are still normalised by the original reach; ``info["switched"]`` says whether the step just
taken ran on the switched plant.

The runs both environments step are ``datagen.setpoint_runs.SetpointRuns``.

Example::

    import gymnasium as gym
    from datagen.envs import register_envs
    register_envs()
    env = gym.make("setpoint/LTI-v0", family="gain", mode="varying")
    envs = gym.make_vec("setpoint/LTIGrid-v0", num_envs=16, topology="diffusion", N=8,
                        vectorization_mode="vector_entry_point")
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .errors import InputError
from .metrics import in_band
from .plant import Plant, make_plant
from .setpoint_runs import SetpointRuns, check_mode, single_cell_plant, switch_options, switch_settings
from .setpoint_wrapper import SetpointWrapper, make_setpoint_cartpole
from .setpoints import reachable_range

__all__ = ["OBS_CHANNELS", "single_cell_plant", "LTIEnv", "LTIGridVectorEnv", "make_setpoint_cartpole",
           "register_envs", "SetpointWrapper", "REWARDS", "INITIAL_STATES", "DRAFT_ENV_KWARGS"]

OBS_CHANNELS: tuple[str, ...] = ("a_prev", "s_prev", "s", "sp_next")
"""Observation entries/channels in order: ``a_{t-1}, s_{t-1}, s_t, sp_{t+1}`` (draft eq. 4)."""


REWARDS: tuple[str, ...] = ("band", "three-tier")
"""``LTIEnv`` rewards: eq. 8 (1 in the band, else 0.1) or the draft environment's 1 / 0.5 / 0 tiers."""

INITIAL_STATES: tuple[str, ...] = ("rest", "random")
"""``LTIEnv`` initial states: at rest under a random constant action, or that plus a random state offset."""

DRAFT_ENV_KWARGS: dict[str, Any] = {"family": "random", "resample_plant": True, "dt": 10 / 249,
                                    "cell_options": {"max_order": 3, "gain_range": (0.07, 20.0), "sign": "mixed",
                                                     "feedthrough": 1 / 6},
                                    "initial_state": "random", "reward": "three-tier", "terminate_outside": 2.0}
"""``LTIEnv`` keyword arguments of the draft's setpoint LTI environment (issue 18): a fresh random cell each
reset (order <= 3, |gain| 0.07-20 of either sign, feedthrough in 1 of 6), dt = 10/249 s, a random initial
state, the three-tier reward and termination once |s| leaves twice the reachable range."""


class LTIEnv(gym.Env):
    """One SISO LTI cell tracking a setpoint (``setpoint/LTI-v0``, ``setpoint/LTIDiscrete-v0``).

    Parameters
    ----------
    family : str
        Cell family of ``datagen.cells`` (``first-order``, ``gain``, ``second-order``).
    mode : {"zero", "constant", "varying"}
        Setpoint scenario of ``make_setpoints``.
    horizon : int
        Agent steps per episode; the step that reaches it returns ``truncated=True``.
    dt : float
        Sampling time of the discretised cell.
    plant_seed : int
        Seed of the cell when ``resample_plant`` is False.
    resample_plant : bool
        Draw a new cell of the family at every reset (from the env's seeded generator).
    n_actions : int, optional
        ``None``: ``Box([-1], [1])`` actions; an int >= 2: ``Discrete(n_actions)`` mapped to
        ``linspace(-1, 1, n_actions)``. ``a_{t-1}`` in the observation is always the applied value.
    normalize : bool
        Divide ``s_{t-1}, s_t, sp_{t+1}`` of the observation by the cell's reach (the reward is unaffected).
    cell_options : dict, optional
        Options of the ``random`` family (``datagen.random_cells.RandomCellOptions``: max_order, gain_range,
        sign, feedthrough).
    initial_state : {"rest", "random"}
        ``rest``: at rest under a random constant action (``Plant.reset``); ``random``: that plus a random state
        offset moving ``s_0`` by up to half the reachable range.
    reward : {"band", "three-tier"}
        ``band``: eq. 8 (1 within the band ``0.05 * 2 * reach`` of the setpoint, else 0.1); ``three-tier``: the
        draft environment's 1 inside the band D, 0.5 inside 2D, else 0.
    terminate_outside : float, optional
        Terminate (``terminated=True``) once ``|s| > terminate_outside * reach`` (out of the envelope); None: never.
    switch_at, switch, switch_share, switch_scale
        Plant switch at time K of every episode (module docstring; None: no switch), kind, share, scale.

    ``DRAFT_ENV_KWARGS`` sets all of these as the draft's environment has them (no switch).

    ``info`` holds ``setpoint`` (the ``sp_{t+1}`` the reward was computed against, at reset the next one),
    ``in_band``, ``reach`` and ``tol`` (of the plant that made the step), ``switched``. ``reset(options=...)``
    may fix ``"x0"`` (n_x,) and ``"setpoint"`` (a scalar or the schedule ``sp_0 ... sp_{horizon+2}``) and
    the switch settings (``"switch_at"``, ``"switch"``, ``"switch_share"``, ``"switch_scale"``).
    """

    metadata = {"render_modes": []}

    def __init__(self, family: str = "first-order", mode: str = "constant", horizon: int = 200, *,
                 dt: float = 0.1, plant_seed: int = 0, resample_plant: bool = False,
                 n_actions: int | None = None, normalize: bool = False, cell_options: dict | None = None,
                 initial_state: str = "rest", reward: str = "band", terminate_outside: float | None = None,
                 switch_at: int | None = None, switch: str = "gain-flip", switch_share: float = 0.5,
                 switch_scale: float = 0.5):
        check_mode(mode)
        if initial_state not in INITIAL_STATES:
            raise InputError(f"unknown initial state {initial_state!r}; choose one of {', '.join(INITIAL_STATES)}")
        if reward not in REWARDS:
            raise InputError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
        if terminate_outside is not None and not terminate_outside > 0:
            raise InputError(f"terminate_outside must be > 0 (a multiple of the reach), got {terminate_outside}")
        self.family, self.dt, self.resample_plant = family, float(dt), bool(resample_plant)
        self.cell_options = dict(cell_options) if cell_options else None
        self.initial_state, self.reward_kind, self.terminate_outside = initial_state, reward, terminate_outside
        self._runs = SetpointRuns(single_cell_plant(family, dt, plant_seed, self.cell_options), mode, horizon,
                                   normalize)
        self._runs.allocate(1)
        self._switch_defaults = switch_settings(switch_at, switch, switch_share, switch_scale, self._runs.horizon)
        if n_actions is None:
            self.levels = None
            self.action_space = spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        else:
            if int(n_actions) < 2:
                raise InputError(f"n_actions must be >= 2 for a discrete variant, got {n_actions}")
            self.levels = np.linspace(-1.0, 1.0, int(n_actions))
            self.action_space = spaces.Discrete(int(n_actions))
        self._set_observation_space()

    def _set_observation_space(self) -> None:
        low, high = self._runs.obs_bounds(fixed_plant=not self.resample_plant)
        self.observation_space = spaces.Box(low.ravel(), high.ravel(), dtype=np.float32)

    @property
    def plant(self) -> Plant:
        """The single-cell plant in force for the next step (the switched one from time ``switch_at`` on)."""
        runs = self._runs
        return runs.switched if runs.switched is not None and runs.after_switch()[0] else runs.plant

    @property
    def state(self) -> np.ndarray:
        """(n_x,) copy of the cell's state x_t, for controllers that need it (oracle, LQR)."""
        return self._runs.x[0].copy()

    def _info(self, sp: float, switched: bool = False) -> dict[str, Any]:
        plant = self._runs.switched if switched else self._runs.plant
        tol = self._runs.tol_switched if switched else self._runs.tol
        return {"setpoint": sp, "reach": float(np.asarray(reachable_range(plant))[0, 0]) if switched
                else float(self._runs.reach[0, 0]), "tol": float(tol[0, 0]), "switched": bool(switched)}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if self.resample_plant:
            runs = self._runs
            plant = single_cell_plant(self.family, self.dt, self.np_random, self.cell_options)
            self._runs = SetpointRuns(plant, runs.mode, runs.horizon, runs.normalize)
            self._runs.allocate(1)
        if self.initial_state == "random" and not (options and "x0" in options):
            plant = self._runs.plant
            x0 = plant.reset(1, self.np_random)[0]
            offset = self.np_random.standard_normal(plant.n_x)
            ds = abs(float((plant.Cbar @ offset)[0]))
            if ds > 0:
                x0 = x0 + offset * (0.5 * float(self._runs.reach[0, 0]) * self.np_random.uniform() / ds)
            options = {**(options or {}), "x0": x0}
        self._runs.set_switch(switch_options(self._switch_defaults, options, self._runs.horizon), self.np_random)
        self._runs.restart(np.array([0]), self.np_random, options)
        return self._runs.observe()[0].ravel(), self._info(float(self._runs.sp[0, 2, 0, 0]))

    def step(self, action):
        if self._runs.k[0] >= self._runs.horizon:
            raise InputError(f"the episode ended at its time limit (horizon={self._runs.horizon}); call reset()")
        if self.levels is not None:
            a = self.levels[int(action)]
        else:
            a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        sp_next = float(self._runs.sp[0, self._runs.k[0] + 2, 0, 0])
        switched = bool(self._runs.after_switch()[0])
        cell_reward, truncated = self._runs.advance(np.array([0]), np.full((1, 1, 1), a))
        reward = float(cell_reward[0, 0, 0])
        info = {**self._info(sp_next, switched), "in_band": reward == 1.0}
        s1 = float(self._runs.s[0, 0, 0])
        tol = float((self._runs.tol_switched if switched else self._runs.tol)[0, 0])
        reach = info["reach"]
        if self.reward_kind == "three-tier":
            reward = 1.0 if in_band(s1, sp_next, tol) else 0.5 if in_band(s1, sp_next, 2.0 * tol) else 0.0
        terminated = self.terminate_outside is not None and abs(s1) > self.terminate_outside * reach
        if terminated:
            self._runs.k[0] = self._runs.horizon  # the episode is over: step() now asks for reset()
        return self._runs.observe()[0].ravel(), reward, bool(terminated), bool(truncated[0]) and not terminated, info


class LTIGridVectorEnv(VectorEnv):
    """``num_envs`` runs of one N×N ``Plant`` tracking setpoints, stepped together (``setpoint/LTIGrid-v0``).

    Parameters
    ----------
    num_envs : int
        Sub-environments = runs of the batch.
    topology, N, family, block, dt : see ``make_plant``; ignored when ``plant`` is given.
    mode : {"zero", "constant", "varying"}
        Setpoint scenario of ``make_setpoints``.
    horizon : int
        Agent steps per episode (every sub-environment truncates after ``horizon`` steps; no termination).
    plant : Plant, optional
        Use this plant instead of building one.
    plant_seed : int
        Seed of ``make_plant`` when ``plant`` is None.
    normalize : bool
        Divide the state and setpoint channels of the observation by ``reachable_range`` (cell by cell).
    autoreset_mode : AutoresetMode or str
        ``NEXT_STEP`` (Gymnasium's default: the step after an episode's end resets that sub-environment,
        ignores its action and returns reward 0) or ``SAME_STEP`` (the ending step returns the reset
        observation, the final one in ``info["final_obs"]``, masked by ``info["_final_obs"]``).
        Declared in ``metadata["autoreset_mode"]``.
    plant_kwargs : dict, optional
        Extra keyword arguments of ``make_plant`` (e.g. ``coupling``).
    switch_at, switch, switch_share, switch_scale
        Plant switch at time K of every episode (module docstring; None: no switch), kind, share, scale.
        ``switched_plant`` and ``changed`` (N, N) bool hold the plant switched to and the cells it changed.

    Observations (num_envs, 4, N, N) float32, channels ``OBS_CHANNELS``; actions (num_envs, N, N) in
    [-1, 1] (clipped); reward (num_envs,) the mean over cells of eq. 8; ``info["cell_reward"]``
    (num_envs, N, N) the per-cell rewards. ``reset(options={"reset_mask": mask})`` resets only ``mask``;
    ``"x0"`` and ``"setpoint"`` options fix the initial states and schedules of the runs reset (as ``LTIEnv``).
    """

    def __init__(self, num_envs: int = 8, *, topology: str = "independent", N: int = 4,
                 family: str = "first-order", mode: str = "constant", horizon: int = 100,
                 plant: Plant | None = None, plant_seed: int = 0, block: int = 1, dt: float = 0.1,
                 normalize: bool = False, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 plant_kwargs: dict[str, Any] | None = None, switch_at: int | None = None,
                 switch: str = "gain-flip", switch_share: float = 0.5, switch_scale: float = 0.5):
        if int(num_envs) < 1:
            raise InputError(f"num_envs must be >= 1, got {num_envs}")
        autoreset_mode = AutoresetMode(autoreset_mode)
        if autoreset_mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise InputError(f"autoreset_mode must be NEXT_STEP or SAME_STEP, got {autoreset_mode}")
        if plant is None:
            plant = make_plant(topology, N, family, block=block, dt=dt, rng=plant_seed, **(plant_kwargs or {}))
        self.num_envs = int(num_envs)
        self.autoreset_mode = autoreset_mode
        self.metadata = {"autoreset_mode": autoreset_mode, "render_modes": []}
        self._runs = SetpointRuns(plant, mode, horizon, normalize)
        self._runs.allocate(self.num_envs)
        self._switch_defaults = switch_settings(switch_at, switch, switch_share, switch_scale, self._runs.horizon)
        low, high = self._runs.obs_bounds()
        self.single_observation_space = spaces.Box(low, high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(plant.N, plant.N), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)

    @property
    def plant(self) -> Plant:
        """The plant every sub-environment runs."""
        return self._runs.plant

    @property
    def reach(self) -> np.ndarray:
        """(N, N) reachable range per cell; the band half-width is ``0.05 * 2 * reach``."""
        return self._runs.reach

    @property
    def state(self) -> np.ndarray:
        """(num_envs, n_x) copy of the plant states x_t, for controllers that need them (oracle, LQR)."""
        return self._runs.x.copy()

    @property
    def switched_plant(self) -> Plant | None:
        """The plant episodes switch to at time ``switch_at`` (None without a switch)."""
        return self._runs.switched

    @property
    def changed(self) -> np.ndarray | None:
        """(N, N) bool: the cells whose gain the switch changes (None without a switch)."""
        return self._runs.changed

    @property
    def after_switch(self) -> np.ndarray:
        """(num_envs,) bool: the sub-environments whose next step runs on the switched plant."""
        return self._runs.after_switch()

    def reset(self, *, seed: int | list[int] | None = None, options: dict[str, Any] | None = None):
        if isinstance(seed, (list, tuple)):
            self.np_random = np.random.default_rng([int(s) for s in seed])
        else:
            super().reset(seed=seed)
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (self.num_envs,) or mask.dtype != np.bool_:
                raise InputError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},)")
        # a partial reset keeps the switched plant of the runs still going, unless it names switch options
        if mask.all() or any(k in (options or {}) for k in SetpointRuns._SWITCH_KEYS):
            self._runs.set_switch(switch_options(self._switch_defaults, options, self._runs.horizon),
                                  self.np_random)
        self._runs.restart(np.flatnonzero(mask), self.np_random, options)
        self._needs_reset[mask] = False
        return self._runs.observe(), {}

    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64).reshape(self.action_space.shape)
        n, N = self.num_envs, self.plant.N
        cell_reward = np.zeros((n, N, N))
        truncated = np.zeros(n, dtype=bool)
        info: dict[str, Any] = {}
        pending = self._needs_reset.copy()
        active = np.flatnonzero(~pending)
        switched = self._runs.after_switch() & ~pending
        if active.size:
            cell_reward[active], truncated[active] = self._runs.advance(active, a[active])
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            if pending.any():  # these sub-environments ended last step: reset, ignore their actions
                self._runs.restart(np.flatnonzero(pending), self.np_random)
            self._needs_reset = truncated.copy()
            obs = self._runs.observe()
        else:  # SAME_STEP
            obs = self._runs.observe()
            if truncated.any():
                final = np.full(n, None, dtype=object)
                for i in np.flatnonzero(truncated):
                    final[i] = obs[i].copy()
                info["final_obs"], info["_final_obs"] = final, truncated.copy()
                self._runs.restart(np.flatnonzero(truncated), self.np_random)
                obs = self._runs.observe()
        info["cell_reward"] = cell_reward
        info["switched"] = switched
        reward = cell_reward.mean(axis=(1, 2))
        return obs, reward, np.zeros(n, dtype=bool), truncated, info


def register_envs() -> None:
    """Register the ``setpoint/*`` environment ids with Gymnasium (idempotent)."""
    specs = {
        "setpoint/LTI-v0": dict(entry_point="datagen.envs:LTIEnv"),
        "setpoint/LTIDiscrete-v0": dict(entry_point="datagen.envs:LTIEnv", kwargs={"n_actions": 11}),
        "setpoint/LTIGrid-v0": dict(vector_entry_point="datagen.envs:LTIGridVectorEnv"),
        "setpoint/CartPole-v1": dict(entry_point="datagen.setpoint_wrapper:make_setpoint_cartpole"),
    }
    for env_id, spec in specs.items():
        if env_id not in gym.registry:
            gym.register(env_id, **spec)
