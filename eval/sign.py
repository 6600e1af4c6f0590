"""Plant-blind control of cells whose actuator sign is unknown or changes during an episode (issue 16).

- ``SignEstimator``: per-cell sign of the actuator from ``(s_{t-1}, a_{t-1}, s_t)`` alone (RLS with forgetting, a
  hysteresis, and an optional one-step flip test).
- ``SignMirrorController(inner, estimator)``: runs a positive-gain controller (the DDPM) on cells of either sign
  by mirroring its actions where the estimated sign is -1.

Example::

    from eval.sign import SignEstimator, SignMirrorController
    ctl = SignMirrorController(DiffusionController.from_pretrained("runs/x"), SignEstimator(flip_test=0.5))
"""

from __future__ import annotations

import numpy as np

from .adaptive import _cells, _first_unit, _rls_init, _rls_step

__all__ = ["SignEstimator", "SignMirrorController"]


class SignEstimator:
    """Per-cell sign of the actuator, plant-blind, that follows a sign change: RLS with forgetting on
    ``s_t = alpha s_{t-1} + beta a_{t-1}`` (``+ c`` with ``bias=True``) and a hysteresis on ``beta``.

    Call ``update(s_prev, a_prev, s)`` once per step, then ``sign()`` (+1 or -1 per cell). Every cell starts
    at ``+1`` (the training family's sign: the prior, not a reading of the plant) and switches to ``-1``
    once ``beta_hat < -threshold`` (and back once ``beta_hat > +threshold``), only after ``min_updates``
    equations (3 unknowns). Outputs are divided by a per-cell unit fixed at the first call
    (``max(|s_0|, |s_1|)``), so the sign does not depend on the cell's scale. With forgetting ``lam`` < 1
    old equations fade, so a flipped actuator's equations outweigh the old ones within a few steps.

    Parameters
    ----------
    lam : float in (0, 1]
        Forgetting factor.
    threshold : float >= 0
        Hysteresis on ``beta_hat`` (normalised output per unit action).
    min_updates : int
        Equations before the sign may leave ``+1``.
    p0 : float
        Initial covariance scale.
    bias : bool
        Add a constant term. Off by default: a saturated controller's constant action is collinear with it,
        which leaves ``beta`` unidentified for many steps (seen on the validation split).
    flip_test : float or None
        One-step flip test (None: off). Before each update, with the current estimate, the action's observed
        effect ``e = s_t - alpha_hat s_{t-1}`` is compared with its predicted effect ``p = beta_hat a_{t-1}``:
        where ``|a_{t-1}| >= min_action``, ``|beta_hat| > threshold`` and ``e`` has the opposite sign of ``p``
        with ``|e| >= flip_test |p|``, the actuator is taken to have flipped at once: ``beta_hat`` is
        mirrored, the cell's covariance restarts at ``p0`` (its old equations are forgotten) and its sign
        flips. The first output after a flip then decides it, instead of the several equations the
        forgetting factor needs to outweigh the old ones.
    min_action : float
        Smallest ``|a_{t-1}|`` the flip test reads (a near-zero action carries no sign information).
    flip_z : float
        The flip test also needs the surprise ``|e - p|`` above ``flip_z`` times the cell's running RMS
        one-step prediction error (exponential average, weight 0.1), so output noise alone does not flip.
    """

    def __init__(self, lam: float = 0.6, threshold: float = 0.02, min_updates: int = 3, p0: float = 1e4,
                 bias: bool = False, flip_test: float | None = None, min_action: float = 0.05,
                 flip_z: float = 3.0):
        if not 0 < lam <= 1:
            raise ValueError(f"forgetting factor must be in (0, 1], got {lam}")
        if threshold < 0 or int(min_updates) < 1:
            raise ValueError("threshold must be >= 0 and min_updates >= 1")
        if flip_test is not None and not flip_test > 0:
            raise ValueError(f"flip test ratio must be > 0 or None, got {flip_test}")
        self.lam, self.threshold, self.min_updates, self.p0 = float(lam), float(threshold), int(min_updates), float(p0)
        self.bias = bool(bias)
        self.flip_test = None if flip_test is None else float(flip_test)
        self.min_action, self.flip_z = float(min_action), float(flip_z)
        self.reset()

    def reset(self) -> None:
        self._theta = None

    def update(self, s_prev, a_prev, s) -> None:
        self._shape, (s_prev, a_prev, s) = _cells(s_prev, a_prev, s)
        if self._theta is None or self._theta.shape[0] != s.size:
            M = s.size
            self._theta, self._P = _rls_init(M, 3 if self.bias else 2, self.p0)
            self._unit = _first_unit(s, s_prev)
            self._sign = np.ones(M)
            self._res2 = np.zeros(M)
            self._n = 0
        u = self._unit
        phi = np.stack([s_prev / u, a_prev] + ([np.ones_like(s)] if self.bias else []), axis=-1)
        if self.flip_test is not None and self._n >= self.min_updates:
            th = self._theta
            pred = th[:, 1] * a_prev
            surprise = s / u - np.einsum("mi,mi->m", th, phi)
            seen = surprise + pred  # s_t - alpha_hat s_{t-1} (- c_hat)
            flip = ((np.abs(a_prev) >= self.min_action) & (np.abs(th[:, 1]) > self.threshold)
                    & (seen * pred < 0) & (np.abs(seen) >= self.flip_test * np.abs(pred))
                    & (surprise ** 2 > self.flip_z ** 2 * self._res2))
            self._res2 = np.where(flip, self._res2, 0.9 * self._res2 + 0.1 * surprise ** 2)
            if flip.any():
                self._theta[flip, 1] *= -1.0
                self._P[flip] = self.p0 * np.eye(self._P.shape[-1])
                self._sign = np.where(flip, -self._sign, self._sign)
        self._theta, self._P = _rls_step(self._theta, self._P, phi, s / u, self.lam)
        self._n += 1
        if self._n >= self.min_updates:
            b = self._theta[:, 1]
            self._sign = np.where(b < -self.threshold, -1.0, np.where(b > self.threshold, 1.0, self._sign))

    def sign(self) -> np.ndarray:
        """+1 / -1 per cell (float64, the shape of the last ``s``); +1 before any update."""
        if self._theta is None:
            raise RuntimeError("SignEstimator.sign() before any update()")
        return self._sign.reshape(self._shape).copy()


class SignMirrorController:
    """Run a positive-gain ``inner`` controller on cells of either (possibly changing) sign: mirror its actions.

    For a cell ``s_{t+1} = alpha s_t + b u_t`` with ``b < 0``, ``u' = -u`` makes it a positive-gain cell. At each
    call the estimator (default ``SignEstimator()``) is updated with ``(s_{t-1}, a_{t-1}, s_t)``; with
    ``m = estimator.sign()`` per cell, ``inner`` is asked ``act(s_prev, m a_prev, s, setpoint)`` and the answer
    returned as ``m * u'``. Outputs and setpoints are not touched. Where ``m = +1`` (every cell of a
    positive plant the estimator reads right) the actions are exactly ``inner``'s. A DDPM inner with history
    channels gets its past actions from this wrapper, each mirrored by the *current* sign.
    """

    def __init__(self, inner, estimator=None, name: str | None = None):
        self.inner = inner
        self.estimator = estimator if estimator is not None else SignEstimator()
        self.history = int(getattr(inner, "history", 0) or 0)
        self.name = name or f"sign+{getattr(inner, 'name', type(inner).__name__)}"
        self.reset()

    def reset(self, batch: int | None = None) -> None:
        self.estimator.reset()
        self._past: list[tuple[np.ndarray, np.ndarray]] = []
        if callable(getattr(self.inner, "reset", None)):
            self.inner.reset(batch)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        self.estimator.update(s_prev, a_prev, s)
        m = self.estimator.sign().astype(np.float32)
        a_prev = np.asarray(a_prev, np.float32)
        past = self._past
        self._past = (past + [(np.asarray(s_prev, np.float32), a_prev)])[-max(self.history, 1):]
        if self.history and hasattr(self.inner, "_past"):
            self.inner._past = [(ps, m * pa) for ps, pa in past[-self.history:]]
        u = self.inner.act(np.asarray(s_prev, np.float32), m * a_prev, np.asarray(s, np.float32),
                           np.asarray(setpoint, np.float32))
        return (m * np.asarray(u, np.float32)).astype(np.float32)
