"""The state both Gymnasium setpoint environments share (``datagen.envs``): B runs of one plant tracking
setpoints, with the probe step, eq. 8 rewards, the observation and a plant switch.

    from datagen.setpoint_runs import SetpointRuns, single_cell_plant
    runs = SetpointRuns(single_cell_plant("gain", 0.1, rng=0), "constant", horizon=50, normalize=False)

- ``single_cell_plant``: a 1×1 ``Plant`` of one SISO cell (``make_plant`` wants N >= 2).
- ``SetpointRuns``: restart, advance (reward per cell = ``datagen.metrics.band_score``), observe.
- ``switch_settings`` / ``switch_options``: the validated plant-switch settings of a constructor and of a
  ``reset(options=...)`` call (issue 16).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sparse

from .cells import cell_systems
from .errors import InputError
from .metrics import band_score, band_tolerance
from .plant import Plant
from .setpoint_wrapper import SETPOINT_MODES
from .setpoints import make_setpoints, reachable_range
from .switching import check_switch, switch_plant, switched_setpoints

__all__ = ["single_cell_plant", "check_mode", "SetpointRuns", "switch_settings", "switch_options"]


def single_cell_plant(family: str, dt: float, rng, cell_options=None) -> Plant:
    """A 1×1 ``Plant`` holding one SISO cell of ``family`` (``make_plant`` wants N >= 2), built the same way."""
    systems = cell_systems(family, 1, float(dt), np.random.default_rng(rng), cell_options)
    return Plant(N=1, topology="independent", family=family, dt=dt, block=1, systems=systems,
                 W=sparse.csr_matrix((1, 1)))


def check_mode(mode: str) -> None:
    if mode not in SETPOINT_MODES:
        raise InputError(f"unknown setpoint mode {mode!r}; choose one of {', '.join(SETPOINT_MODES)}")


class SetpointRuns:
    """B runs of one plant tracking setpoints: the state both environments share.

    Arrays: ``x`` (B, n_x) plant state at time t; ``s_prev``, ``s``, ``a_prev`` (B, N, N) float64 for
    ``s_{t-1}, s_t, a_{t-1}``; ``sp`` (B, horizon + 3, N, N) the schedule ``sp_0 ... sp_{horizon+2}``;
    ``k`` (B,) agent steps taken since the run started (time t = k + 1, after the probe step).
    """

    def __init__(self, plant: Plant, mode: str, horizon: int, normalize: bool):
        check_mode(mode)
        if int(horizon) < 1:
            raise InputError(f"horizon must be >= 1 step, got {horizon}")
        self.plant, self.mode, self.horizon, self.normalize = plant, mode, int(horizon), bool(normalize)
        self.reach = np.asarray(reachable_range(plant), dtype=np.float64)  # (N, N)
        self.tol = band_tolerance(self.reach)
        self.batch = 0
        self.switch_at: int | None = None
        self.switched: Plant | None = None
        self.changed: np.ndarray | None = None

    _SWITCH_KEYS = ("switch_at", "switch", "switch_share", "switch_scale")

    def set_switch(self, settings: dict[str, Any], rng: np.random.Generator) -> None:
        """Switch settings of the episodes to come (``switch_at`` None: none); draws the switched plant."""
        K = settings.get("switch_at")
        if K is None:
            self.switch_at, self.switched, self.changed = None, None, None
            return
        kind, share, scale = settings.get("switch", "gain-flip"), settings.get("switch_share", 0.5), \
            settings.get("switch_scale", 0.5)
        check_switch(kind, share, scale)
        if int(K) != K or not 1 <= int(K) <= self.horizon:
            raise InputError(f"switch_at must be an integer in [1, horizon] = [1, {self.horizon}], got {K}")
        self.switch_at = int(K)
        self.switched, self.changed = switch_plant(self.plant, kind, rng, share=share, scale=scale)
        self.tol_switched = band_tolerance(reachable_range(self.switched))

    def after_switch(self, rows=slice(None)) -> np.ndarray:
        """(len(rows),) bool: whose next step (from time t = k + 1) runs on the switched plant."""
        if self.switch_at is None:
            return np.zeros(np.arange(self.batch)[rows].size, dtype=bool)
        return self.k[rows] + 1 >= self.switch_at

    def allocate(self, batch: int) -> None:
        N = self.plant.N
        self.batch = batch
        self.x = np.zeros((batch, self.plant.n_x))
        self.s_prev, self.s, self.a_prev = (np.zeros((batch, N, N)) for _ in range(3))
        self.sp = np.zeros((batch, self.horizon + 3, N, N))
        self.k = np.zeros(batch, dtype=np.int64)

    def restart(self, rows: np.ndarray, rng: np.random.Generator, options: dict[str, Any] | None = None) -> None:
        """Start fresh episodes in ``rows`` (int indices): reset, draw setpoints, apply the probe a_0 = 0.

        ``options`` may fix ``"x0"`` (broadcastable to (len(rows), n_x)) and ``"setpoint"`` (broadcastable to
        (len(rows), horizon + 3, N, N): the schedule ``sp_0 ... sp_{horizon+2}``; a scalar is a constant).
        """
        n, N = rows.size, self.plant.N
        options = options or {}
        unknown = set(options) - {"x0", "setpoint", "reset_mask"} - set(self._SWITCH_KEYS)
        if unknown:
            raise InputError(f"unknown reset option {sorted(unknown)[0]!r}; options are x0, setpoint, reset_mask, "
                             + ", ".join(self._SWITCH_KEYS))
        if "x0" in options:
            x0 = np.broadcast_to(np.asarray(options["x0"], dtype=np.float64), (n, self.plant.n_x)).copy()
        else:
            x0 = np.asarray(self.plant.reset(n, rng), dtype=np.float64)
        if "setpoint" in options:
            sp = np.broadcast_to(np.asarray(options["setpoint"], dtype=np.float64), (n, self.horizon + 3, N, N))
            if np.any(np.abs(sp) > self.reach):
                raise InputError("setpoint beyond the reachable range of a cell (|sp| <= reachable_range)")
        else:
            sp = make_setpoints(self.mode, self.plant, n, self.horizon + 2, rng)
            if self.mode == "constant" and N == 1:
                # make_setpoints scales each field to peak 0.9 reach, which for one cell leaves only +-0.9
                # reach; a random amplitude makes the constant setpoint uniform in [-0.9, 0.9] reach
                sp = sp * rng.uniform(0.0, 1.0, (n, 1, 1, 1))
        if self.switched is not None:
            sp = switched_setpoints(sp, self.switch_at, self.switched)
        x1, s1 = self.plant.step(x0, np.zeros((n, self.plant.N, self.plant.N)))
        self.x[rows] = x1
        self.s_prev[rows] = self.plant.output(x0)
        self.s[rows] = s1
        self.a_prev[rows] = 0.0
        self.sp[rows] = sp
        self.k[rows] = 0

    def advance(self, rows: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Apply actions ``a`` (len(rows), N, N) to ``rows``; return per-cell eq. 8 rewards and truncations."""
        a = np.clip(np.asarray(a, dtype=np.float64), -1.0, 1.0)
        post = self.after_switch(rows)
        if post.any():  # rows past the switch step on the switched plant, with its band
            x1, s1 = np.empty_like(self.x[rows]), np.empty_like(self.s[rows])
            tol = np.broadcast_to(self.tol, s1.shape).copy()
            for plant, m in ((self.plant, ~post), (self.switched, post)):
                if m.any():
                    x1[m], s1[m] = plant.step(self.x[rows][m], a[m])
            tol[post] = self.tol_switched
        else:
            x1, s1 = self.plant.step(self.x[rows], a)
            tol = self.tol
        sp_next = self.sp[rows, self.k[rows] + 2]  # sp_{t+1}, t = k + 1
        cell_reward = band_score(s1, sp_next, tol)
        self.x[rows] = x1
        self.s_prev[rows], self.s[rows], self.a_prev[rows] = self.s[rows], s1, a
        self.k[rows] += 1
        return cell_reward, self.k[rows] >= self.horizon

    def observe(self, rows=slice(None)) -> np.ndarray:
        """(len(rows), 4, N, N) float32, channels ``OBS_CHANNELS``; states divided by reach if normalising."""
        scale = self.reach if self.normalize else 1.0
        sp_next = self.sp[np.arange(self.batch)[rows], self.k[rows] + 2]
        obs = np.stack([self.a_prev[rows], self.s_prev[rows] / scale, self.s[rows] / scale, sp_next / scale], 1)
        return obs.astype(np.float32)

    def obs_bounds(self, fixed_plant: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of one observation (4, N, N): actions in [-1, 1], states unbounded, setpoints within reach
        (within 1 when normalising; unbounded when the plant, hence its reach, changes between episodes)."""
        N = self.plant.N
        sp_max = np.ones((N, N)) if self.normalize else self.reach if fixed_plant else np.full((N, N), np.inf)
        high = np.stack([np.ones((N, N)), np.full((N, N), np.inf), np.full((N, N), np.inf), sp_max])
        low = -high
        return low.astype(np.float32), high.astype(np.float32)


def switch_settings(switch_at, switch, switch_share, switch_scale, horizon) -> dict[str, Any]:
    """Validated switch settings of an environment's constructor (``switch_at`` None: no switch)."""
    settings = {"switch_at": switch_at, "switch": switch, "switch_share": switch_share, "switch_scale": switch_scale}
    return switch_options(settings, None, horizon)


def switch_options(defaults: dict[str, Any], options: dict[str, Any] | None, horizon: int) -> dict[str, Any]:
    """The constructor's switch settings updated by those among the reset ``options``, validated."""
    out = dict(defaults)
    out.update({k: v for k, v in (options or {}).items() if k in SetpointRuns._SWITCH_KEYS})
    if out["switch_at"] is not None:
        check_switch(out["switch"], out["switch_share"], out["switch_scale"])
        K = out["switch_at"]
        if isinstance(K, bool) or int(K) != K or not 1 <= int(K) <= horizon:
            raise InputError(f"switch_at must be an integer in [1, horizon] = [1, {horizon}], got {K}")
    return out
