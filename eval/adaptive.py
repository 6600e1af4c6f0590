"""Controllers that need no plant knowledge: they identify each cell's sign and scale from its own first steps.

No ``for_plant``: nothing about the plant is read, neither its gain nor its reach nor its state; everything comes
from the eq. 4 variables ``(a_{t-1}, s_{t-1}, s_t, sp_{t+1})`` the controller is called with (issue 18).

- ``ProbeController(inner, amplitude)``: the episode-start probe. At an episode's start (``a_{t-1} = 0``,
  ``s_{t-1} = s_t``: DESIGN §8) nothing identifies a cell, not even its gain's sign. This wrapper applies the
  probe action ``+amplitude`` on the first call after ``reset``, then hands over to ``inner``, which sees the
  cell's response to the probe in its ``a_{t-1}, s_{t-1}, s_t`` (and history) channels. Used around the DDPM
  controller, whose history channels carry the identification.
- ``RLSController``: a model-free adaptive one-step inverse (the classical self-tuning regulator). Per cell, a
  recursive-least-squares ARX model ``s_{t+1} = th . [s_t, s_{t-1}, a_t, a_{t-1}, 1]`` (forgetting factor
  ``lam``) is updated from each new observation; the action solves that model for ``sp_{t+1}``, clipped to
  [-1, 1]. The probe step (same convention) makes the first regression informative.

Example::

    from eval.adaptive import ProbeController, RLSController
    ctl = ProbeController(DiffusionController.from_pretrained("runs/x"), amplitude=0.5)
    res = run_closed_loop(RLSController(), heldout_plants("independent", 8, "random"), "constant")
"""

from __future__ import annotations

import numpy as np

__all__ = ["ProbeController", "RLSController"]


class ProbeController:
    """Apply ``+amplitude`` on the first call after ``reset``, then delegate every call to ``inner``.

    Parameters
    ----------
    inner : controller
        Anything with ``act(s_prev, a_prev, s, setpoint)``; its ``reset`` is called by this ``reset``. It must not
        need the plant (``for_plant`` is not forwarded: this wrapper is for plant-blind controllers).
    amplitude : float
        Probe action in [-1, 1].
    steps : int
        Number of probe calls (>= 1).
    """

    def __init__(self, inner, amplitude: float = 0.5, steps: int = 1, name: str | None = None):
        if not -1.0 <= amplitude <= 1.0 or amplitude == 0:
            raise ValueError(f"probe amplitude must be non-zero and in [-1, 1], got {amplitude}")
        if int(steps) < 1:
            raise ValueError(f"probe steps must be >= 1, got {steps}")
        self.inner, self.amplitude, self.steps = inner, float(amplitude), int(steps)
        self.name = name or f"probe+{getattr(inner, 'name', type(inner).__name__)}"
        self._calls = 0

    def reset(self, batch: int | None = None) -> None:
        self._calls = 0
        if callable(getattr(self.inner, "reset", None)):
            self.inner.reset(batch)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        self._calls += 1
        if self._calls <= self.steps:
            return np.full(np.shape(s), self.amplitude, dtype=np.float32)
        return self.inner.act(s_prev, a_prev, s, setpoint)


class RLSController:
    """Model-free adaptive one-step inverse: per-cell RLS on an ARX(2, 2) model, then solve it for the setpoint.

    Outputs are divided by a per-cell unit fixed at the episode's first call (the largest of ``|s_t|``,
    ``|s_{t-1}|``, ``|sp_{t+1}|`` then), so the actions do not depend on the gain's sign or size.
    Regressor of the prediction of ``s_{t+1}``: ``phi_t = [s_t, s_{t-1}, a_t, a_{t-1}, 1]``; the model is
    updated with ``(phi_{t-1}, s_t)`` at each call, then ``a_t = (sp_{t+1} - th . phi_t|_{a_t=0}) / th_a`` clipped.
    While ``|th_a|`` is below ``1e-6`` times the scale of the observed outputs (nothing identified yet) the
    controller repeats the probe.

    Parameters
    ----------
    lam : float
        Forgetting factor in (0, 1].
    probe : float
        Probe action of the first call after ``reset`` (the episode-start probe).
    p0 : float
        Initial covariance scale (large = trust the first data).
    """

    name = "rls"

    def __init__(self, lam: float = 0.98, probe: float = 0.5, p0: float = 1e4):
        if not 0 < lam <= 1:
            raise ValueError(f"forgetting factor must be in (0, 1], got {lam}")
        self.lam, self.probe, self.p0 = float(lam), float(probe), float(p0)
        self.reset()

    def reset(self, batch: int | None = None) -> None:
        self._theta = self._P = self._prev = None

    def _phi(self, s, s_prev, a, a_prev):
        return np.stack([s, s_prev, a, a_prev, np.ones_like(s)], axis=-1)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        shape = np.shape(s)
        s = np.asarray(s, np.float64).ravel()
        s_prev = np.asarray(s_prev, np.float64).ravel()
        a_prev = np.asarray(a_prev, np.float64).ravel()
        sp = np.asarray(setpoint, np.float64).ravel()
        M = s.size
        if self._theta is None or self._theta.shape[0] != M:
            self._theta = np.zeros((M, 5))
            self._P = np.broadcast_to(self.p0 * np.eye(5), (M, 5, 5)).copy()
            self._prev = None
            # unit of each cell's outputs, fixed at the episode's first call: makes the estimate (and so the
            # actions) exactly invariant to the gain's sign and size, which the prior theta = 0 would not be
            self._unit = np.maximum(np.abs(s), np.maximum(np.abs(s_prev), np.abs(sp)))
            self._unit = np.where(self._unit > 0, self._unit, 1.0)
            self._scale = np.ones(M)
            self._calls = 0
        s, s_prev, sp = s / self._unit, s_prev / self._unit, sp / self._unit
        self._calls += 1
        self._scale = np.maximum(self._scale, np.abs(s))
        if self._prev is not None:
            # the last call's regressor phi_{t-1} = [s_{t-1}, s_{t-2}, a_{t-1}, a_{t-2}, 1] predicts s_t
            phi = self._prev
            P = self._P
            Pphi = np.einsum("mij,mj->mi", P, phi)
            k = Pphi / (self.lam + np.einsum("mi,mi->m", phi, Pphi))[:, None]
            err = s - np.einsum("mi,mi->m", self._theta, phi)
            self._theta = self._theta + k * err[:, None]
            self._P = (P - np.einsum("mi,mj->mij", k, Pphi)) / self.lam
        th = self._theta
        rest = th[:, 0] * s + th[:, 1] * s_prev + th[:, 3] * a_prev + th[:, 4]
        ok = np.abs(th[:, 2]) > 1e-6 * self._scale
        a = np.where(ok, (sp - rest) / np.where(ok, th[:, 2], 1.0), self.probe)
        if self._calls == 1:
            a = np.full(M, self.probe)
        a = np.clip(a, -1.0, 1.0)
        self._prev = self._phi(s, s_prev, a, a_prev)
        return a.reshape(shape).astype(np.float32)
