"""Use this toolkit's controllers from other environments: an eq. 4 observation in, an action out (issue 18).

    import gymnasium as gym
    from eval.adapters import as_gym_policy
    from eval.adaptive import RLSController
    env = gym.make("setpoint/LTI-v0", family="random", initial_state="random")   # or any env of eq. 4
    policy = as_gym_policy(RLSController())
    obs, _ = env.reset(seed=0); policy.reset(); done = False
    while not done:
        obs, reward, terminated, truncated, _ = env.step(policy(obs)); done = terminated or truncated

An observation is draft eq. 4, ``[a_{t-1}, s_{t-1}, s_t, sp_{t+1}]``: shape (4,) for one environment or (B, 4)
for B of them; the action is (1,) or (B, 1) float32 in [-1, 1]. Controllers act on (B, N, N) grids: a controller
with a grid size (``grid`` attribute, as ``DiffusionController``) gets the scalar tiled over its N x N grid and the
mean of its N x N actions is returned, legitimate for a model trained on independent cells (every cell is one
sample of the same one-cell problem; the mean is an average over N² draws); others get (B, 1, 1).

The policy keeps the controller's per-episode state: call ``reset()`` when the environment resets (a change of
batch size resets it too). ``python -m eval serve`` offers the same over JSON lines (``eval.serve``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["GymPolicy", "as_gym_policy"]


class GymPolicy:
    """Callable ``policy(obs) -> action`` around a controller with ``act(s_prev, a_prev, s, setpoint)``.

    Parameters
    ----------
    controller
        A controller of ``eval`` or ``diffusion`` (bound to its plant already, if it needs one: e.g.
        ``PIDController(...).for_plant(control_system)``).
    grid : int, optional
        Grid side to tile observations over; default the controller's ``grid`` attribute, else 1.
    """

    def __init__(self, controller, grid: int | None = None):
        self.controller = controller
        if grid is None:
            grid = getattr(controller, "grid", None)  # a wrapper forwards its inner model's (None: any size)
        self.grid = int(grid if grid is not None else 1)
        if self.grid < 1:
            raise ValueError(f"grid must be >= 1, got {self.grid}")
        self._batch = None

    def reset(self, batch: int | None = None) -> None:
        """Start new episodes (clears the controller's history)."""
        self._batch = batch
        if callable(getattr(self.controller, "reset", None)):
            self.controller.reset(batch)

    def __call__(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float32)
        single = obs.ndim == 1
        batch = obs.reshape(1, -1) if single else obs
        if batch.ndim != 2 or batch.shape[1] != 4:
            raise ValueError(f"an eq. 4 observation has shape (4,) or (B, 4), got {obs.shape}")
        B, N = batch.shape[0], self.grid
        if self._batch != B:
            self.reset(B)
        tile = np.broadcast_to(batch[:, :, None, None], (B, 4, N, N))
        a_prev, s_prev, s, sp = (np.ascontiguousarray(tile[:, i]) for i in range(4))
        a = np.asarray(self.controller.act(s_prev, a_prev, s, sp), dtype=np.float64).reshape(B, -1).mean(axis=1)
        a = np.clip(a, -1.0, 1.0).astype(np.float32).reshape(B, 1)
        return a[0] if single else a


def as_gym_policy(controller, grid: int | None = None) -> GymPolicy:
    """A ``GymPolicy`` around ``controller``: (4,) or (B, 4) eq. 4 observations -> (1,) or (B, 1) actions."""
    return GymPolicy(controller, grid)
