"""Setpoint version of any Gymnasium environment (the draft's SPRL approach, §5).

``SetpointWrapper(env, state_index, mode)`` picks one scalar of the wrapped environment's observation as the
tracked state ``s`` and turns the environment into a setpoint-tracking task:

- observation (draft eq. 7, the one-variable case of eq. 4): ``[a_{t-1}, s_{t-1}, s_t, sp_{t+1}]``
  (the action part has as many entries as the flattened action; one for ``Discrete``), float32;
- reward (draft eq. 8): 1 when ``|s_{t+1} - sp_{t+1}| <= tol``, 0.1 when not but ``|s_{t+1}| < bound``, and
  0 outside ``(-bound, bound)`` (a step the draft leaves undefined: it is the terminal step for CartPole);
- setpoint ``sp_t`` (see ``SetpointSchedule``): ``zero``, ``constant`` (one random value per episode) or
  ``varying`` (a random smooth function of time, drawn per episode).

``observation="original"`` keeps the wrapped observation (the draft's classical S, eq. 5) and
``reward="original"`` keeps the wrapped reward (eq. 6), so all six training models of the draft's Table 2
are one wrapper with different arguments. For CartPole (``state_index=2``, the pole angle) the default bound
is the pole-angle termination threshold 0.2095 rad, and ``free_cart=True`` removes the cart-position
termination as the draft describes (§5.1.2), leaving the pole angle as the only constraint.

Example::

    import gymnasium as gym
    from datagen.setpoint_wrapper import SetpointWrapper
    env = SetpointWrapper(gym.make("CartPole-v1"), state_index=2, mode="varying")
    obs, info = env.reset(seed=0)        # obs = [a_{-1}=0, theta_0, theta_0, theta_sp_1]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .errors import InputError
from .metrics import band_score, band_tolerance

__all__ = ["SETPOINT_MODES", "SetpointSchedule", "random_schedule", "SetpointWrapper",
           "make_setpoint_cartpole"]

SETPOINT_MODES: tuple[str, ...] = ("zero", "constant", "varying")
"""The draft's three setpoints: null, random constant per episode X, random time-varying function f(X)."""

@dataclass(frozen=True)
class SetpointSchedule:
    """A setpoint as a function of the step index: ``sp(t) = offset + sum_i amp_i sin(2 pi t / period_i + phase_i)``.

    ``zero`` has offset 0 and no sines, ``constant`` an offset only. Evaluated lazily, so it has no horizon.
    """

    mode: str
    """One of ``SETPOINT_MODES``."""
    offset: float = 0.0
    """Constant part of the setpoint."""
    amps: tuple[float, ...] = ()
    """Amplitudes of the sine components."""
    periods: tuple[float, ...] = ()
    """Periods of the sine components, in steps."""
    phases: tuple[float, ...] = ()
    """Phases of the sine components, in radians."""

    def __call__(self, t) -> np.ndarray:
        """Setpoint at step(s) ``t`` (int or array of ints), float64 of the shape of ``t``."""
        t = np.asarray(t, dtype=np.float64)
        sp = np.full(t.shape, self.offset)
        for a, p, ph in zip(self.amps, self.periods, self.phases):
            sp = sp + a * np.sin(2.0 * np.pi * t / p + ph)
        return sp


def random_schedule(mode: str, amplitude: float, rng: np.random.Generator, *, n_sines: int = 3,
                    period_range: tuple[float, float] = (50.0, 300.0)) -> SetpointSchedule:
    """Draw one episode's setpoint, bounded by ``|sp(t)| <= amplitude`` at every t.

    ``constant``: X ~ U(-amplitude, amplitude). ``varying`` (the draft's f(X)): an offset and ``n_sines`` sines
    with periods ~ U(period_range) steps and random phases, with weights drawn from a Dirichlet so that
    ``|offset| + sum |amp_i| <= amplitude``.
    """
    if mode not in SETPOINT_MODES:
        raise InputError(f"unknown setpoint mode {mode!r}; choose one of {', '.join(SETPOINT_MODES)}")
    if mode == "zero":
        return SetpointSchedule("zero")
    if mode == "constant":
        return SetpointSchedule("constant", offset=float(rng.uniform(-amplitude, amplitude)))
    lo, hi = period_range
    if not 0 < lo <= hi:
        raise InputError(f"period_range must satisfy 0 < low <= high, got {period_range}")
    w = rng.dirichlet(np.ones(n_sines + 1)) * amplitude * rng.uniform(0.5, 1.0)
    signs = rng.choice([-1.0, 1.0], size=n_sines + 1)
    return SetpointSchedule(
        "varying",
        offset=float(signs[0] * w[0]),
        amps=tuple(float(a) for a in signs[1:] * w[1:]),
        periods=tuple(float(p) for p in rng.uniform(lo, hi, size=n_sines)),
        phases=tuple(float(p) for p in rng.uniform(0.0, 2.0 * np.pi, size=n_sines)),
    )


def _action_vector(space: spaces.Space, action) -> np.ndarray:
    """The action as a flat float vector (a ``Discrete`` action is its index)."""
    if isinstance(space, spaces.Discrete):
        return np.array([float(action)])
    return np.asarray(action, dtype=np.float64).ravel()


class SetpointWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Setpoint-tracking version of ``env`` (draft §5, eq. 7 and 8) on observation entry ``state_index``.

    Parameters
    ----------
    env : gymnasium.Env
        The wrapped environment; its observation must be a 1-D ``Box``, its action ``Discrete`` or ``Box``.
    state_index : int
        Index of the tracked scalar in the wrapped observation (CartPole: 2, the pole angle).
    mode : {"zero", "constant", "varying"}
        Setpoint of each episode (``SETPOINT_MODES``).
    observation : {"setpoint", "original"}
        ``setpoint``: eq. 7, ``[a_{t-1}, s_{t-1}, s_t, sp_{t+1}]``; ``original``: the wrapped observation (eq. 5).
    reward : {"setpoint", "original"}
        ``setpoint``: eq. 8 (``band_reward``); ``original``: the wrapped reward (eq. 6).
    bound : float, optional
        Admissible range of the state, ``(-bound, bound)``. Default: CartPole's ``theta_threshold_radians``
        (0.2095 rad) when the state is CartPole's pole angle, else the wrapped observation space's bound.
    tol : float, optional
        Half-width of the reward band (the draft's ``theta_Omega / 2``). Default ``0.05 * 2 * bound``
        (5% of the setpoint range, as DESIGN §6).
    sp_fraction : float
        Setpoints stay within ``sp_fraction * bound``.
    period_range : (float, float)
        Periods of the varying setpoint's sines, in steps.
    free_cart : bool
        For CartPole, remove the cart-position termination (``x_threshold = inf``), as the draft does.

    Notes
    -----
    At reset ``a_{-1} = 0`` and ``s_{-1} = s_0``. ``info`` carries ``setpoint`` (the ``sp_{t+1}`` the reward was
    computed against; at reset the next one) and ``in_band``. The setpoint has its own generator, seeded from
    ``reset(seed=...)``, so the wrapped environment's random stream is untouched. ``reset(options=
    {"setpoint": value or SetpointSchedule})`` fixes the episode's setpoint; other options go to ``env``.
    """

    def __init__(self, env: gym.Env, state_index: int, mode: str = "zero", *, observation: str = "setpoint",
                 reward: str = "setpoint", bound: float | None = None, tol: float | None = None,
                 sp_fraction: float = 0.5, period_range: tuple[float, float] = (50.0, 300.0),
                 free_cart: bool = True):
        gym.utils.RecordConstructorArgs.__init__(
            self, state_index=state_index, mode=mode, observation=observation, reward=reward, bound=bound,
            tol=tol, sp_fraction=sp_fraction, period_range=period_range, free_cart=free_cart)
        gym.Wrapper.__init__(self, env)
        obs_space = env.observation_space
        if not (isinstance(obs_space, spaces.Box) and len(obs_space.shape) == 1):
            raise InputError(f"SetpointWrapper needs a 1-D Box observation, got {obs_space}")
        if not 0 <= state_index < obs_space.shape[0]:
            raise InputError(f"state_index {state_index} out of range for observation of shape {obs_space.shape}")
        if mode not in SETPOINT_MODES:
            raise InputError(f"unknown setpoint mode {mode!r}; choose one of {', '.join(SETPOINT_MODES)}")
        if observation not in ("setpoint", "original") or reward not in ("setpoint", "original"):
            raise InputError(f"observation and reward must be 'setpoint' or 'original', got {observation!r}, {reward!r}")
        if not 0 < sp_fraction <= 1:
            raise InputError(f"sp_fraction must be in (0, 1], got {sp_fraction}")
        self.state_index, self.mode = int(state_index), mode
        self.obs_kind, self.reward_kind = observation, reward
        base = env.unwrapped
        is_cartpole_angle = hasattr(base, "theta_threshold_radians") and state_index == 2
        if bound is None:
            bound = base.theta_threshold_radians if is_cartpole_angle else float(obs_space.high[state_index])
        if not np.isfinite(bound) or bound <= 0:
            raise InputError(f"bound must be finite and > 0 (pass bound=...), got {bound}")
        self.bound = float(bound)
        self.tol = float(band_tolerance(self.bound) if tol is None else tol)
        self.sp_amplitude = sp_fraction * self.bound
        self.period_range = period_range
        if free_cart and hasattr(base, "x_threshold"):
            base.x_threshold = np.inf  # draft §5.1.2: the pole angle is the only constraint left

        if isinstance(env.action_space, spaces.Discrete):
            a_low, a_high = np.array([0.0]), np.array([float(env.action_space.n - 1)])
        elif isinstance(env.action_space, spaces.Box):
            a_low, a_high = env.action_space.low.ravel(), env.action_space.high.ravel()
        else:
            raise InputError(f"SetpointWrapper needs a Discrete or Box action space, got {env.action_space}")
        self._n_act = a_low.size
        if observation == "setpoint":
            s_lo, s_hi = float(obs_space.low[state_index]), float(obs_space.high[state_index])
            low = np.concatenate([a_low, [s_lo, s_lo, -self.sp_amplitude]])
            high = np.concatenate([a_high, [s_hi, s_hi, self.sp_amplitude]])
            self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        else:
            low, high = obs_space.low.copy(), obs_space.high.copy()
            if free_cart and hasattr(base, "x_threshold"):
                low[0], high[0] = -np.inf, np.inf  # the cart may now leave the track's drawn width
            self.observation_space = spaces.Box(low, high, dtype=obs_space.dtype)
        self._sp_rng: np.random.Generator | None = None
        self.schedule = SetpointSchedule("zero")
        self._t = 0
        self._a_prev = np.zeros(self._n_act)
        self._s_prev = 0.0

    def _obs(self, inner_obs) -> np.ndarray:
        """Eq. 7 at step t: ``[a_{t-1}, s_{t-1}, s_t, sp_{t+1}]`` (or the wrapped observation)."""
        if self.obs_kind == "original":
            return np.asarray(inner_obs, dtype=self.observation_space.dtype)
        sp_next = float(self.schedule(self._t + 1))
        return np.concatenate([self._a_prev, [self._s_prev, self._s, sp_next]]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        options = dict(options or {})
        fixed = options.pop("setpoint", None)
        inner_obs, info = self.env.reset(seed=seed, options=options or None)
        if seed is not None:
            self._sp_rng = np.random.default_rng([int(seed), 0x5E7])
        elif self._sp_rng is None:
            self._sp_rng = np.random.default_rng()
        self.schedule = random_schedule(self.mode, self.sp_amplitude, self._sp_rng, period_range=self.period_range)
        if fixed is not None:
            if isinstance(fixed, SetpointSchedule):
                self.schedule = fixed
            elif abs(float(fixed)) <= self.sp_amplitude:
                self.schedule = SetpointSchedule("constant", offset=float(fixed))
            else:
                raise InputError(f"setpoint {fixed} outside +-{self.sp_amplitude:.4g} (sp_fraction * bound)")
        self._t = 0
        self._s = float(np.asarray(inner_obs)[self.state_index])
        self._a_prev, self._s_prev = np.zeros(self._n_act), self._s
        return self._obs(inner_obs), {**info, "setpoint": float(self.schedule(1))}

    def step(self, action):
        inner_obs, inner_reward, terminated, truncated, info = self.env.step(action)
        s_next = float(np.asarray(inner_obs)[self.state_index])
        sp_next = float(self.schedule(self._t + 1))
        r8 = float(band_score(s_next, sp_next, self.tol, self.bound))
        reward = r8 if self.reward_kind == "setpoint" else float(inner_reward)
        self._a_prev = _action_vector(self.env.action_space, action)
        self._s_prev, self._s = self._s, s_next
        self._t += 1
        info = {**info, "setpoint": sp_next, "in_band": r8 == 1.0}
        return self._obs(inner_obs), reward, terminated, truncated, info


def make_setpoint_cartpole(mode: str = "zero", observation: str = "setpoint", reward: str = "setpoint",
                           **kwargs) -> gym.Env:
    """``CartPole-v1`` tracking a pole-angle setpoint (draft §5.1): ``SetpointWrapper(..., state_index=2)``.

    ``setpoint/CartPole-v1``'s entry point; keyword arguments go to ``SetpointWrapper``.
    """
    return SetpointWrapper(gym.make("CartPole-v1"), 2, mode, observation=observation, reward=reward, **kwargs)
