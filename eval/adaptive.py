"""Controllers that need no plant knowledge: they identify each cell's sign and scale from its own first steps.

No ``for_plant``: nothing about the plant is read, neither its gain nor its reach nor its state; everything comes
from the eq. 4 variables ``(a_{t-1}, s_{t-1}, s_t, sp_{t+1})`` the controller is called with (issue 18).

- ``ProbeController(inner, amplitude)``: the episode-start probe. At an episode's start (``a_{t-1} = 0``,
  ``s_{t-1} = s_t``: DESIGN §8) nothing identifies a cell, not even its gain's sign. This wrapper applies the
  probe action ``+amplitude`` on the first call after ``reset``, then hands over to ``inner``, which sees the
  cell's response to the probe in its ``a_{t-1}, s_{t-1}, s_t`` (and history) channels. Used around the DDPM
  controller, whose history channels carry the identification.
- ``GainEstimator``: a per-cell running estimate of the signed DC gain, from the stream of
  ``(a_{t-1}, s_{t-1}, s_t)`` alone (recursive least squares on an ARX model, ARX(2, 2) by default, no
  forgetting; the estimate is ``(b1 + b2) / (1 - a1 - a2)``, clipped into ``gain_range``; ``exact_estimator(3)``
  is the ARX(3, 4) one, exact for the ``random`` family's order-3 cells). ``FixedGain(g)`` is the informed
  stand-in (known gains) for tests and diagnostics.
- ``NormalisedController(inner, estimator)``: per-cell normalisation for a model trained on normalised windows
  (issue 18). At each call the estimator's signed gain ``g_hat`` turns the cell into a positive unit-gain one:
  the inner controller sees ``s / g_hat`` (states, setpoint and its own history channels) and raw actions, so a
  cell of any sign and size looks like a DC gain of about +1 and a reach of about 1. The first ``probe_steps``
  calls apply ``+amplitude`` (the episode-start probe) while the estimator learns. Training windows are
  normalised by the same estimator run on the training runs (``normalised_windows``), so train and test match.
- ``saturated_windows``: relabelled copies of training windows whose target is beyond one step's reach, labelled
  with the saturated action (the clipped one-step inverse there), from each cell's one-step response ``C B``.
- ``RLSController``: a model-free adaptive one-step inverse (the classical self-tuning regulator). Per cell, a
  recursive-least-squares ARX model ``s_{t+1} = th . [s_t, s_{t-1}, a_t, a_{t-1}, 1]`` (forgetting factor
  ``lam``) is updated from each new observation; the action solves that model for ``sp_{t+1}``, clipped to
  [-1, 1]. The probe step (same convention) makes the first regression informative.

Cells whose sign may change during an episode (issue 16): ``eval.sign`` (``SignEstimator``, ``SignMirrorController``),
built on this module's RLS step.

Example::

    from eval.adaptive import ProbeController, RLSController
    ctl = ProbeController(DiffusionController.from_pretrained("runs/x"), amplitude=0.5)
    res = run_closed_loop(RLSController(), heldout_plants("independent", 8, "random"), "constant")
"""

from __future__ import annotations

import numpy as np

__all__ = ["ProbeController", "RLSController", "GainEstimator", "exact_estimator", "ESTIMATORS", "make_estimator",
           "FixedGain", "NormalisedController", "normalised_windows", "saturated_windows"]

def _rls_init(M: int, d: int, p0: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell RLS state for ``d`` unknowns: ``theta`` (M, d) zeros and ``P`` (M, d, d) = ``p0 I``."""
    return np.zeros((M, d)), np.broadcast_to(p0 * np.eye(d), (M, d, d)).copy()


def _rls_step(theta, P, phi, y, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """One recursive-least-squares update per cell with forgetting ``lam``: regressors ``phi`` (M, d), outputs
    ``y`` (M,); returns the new ``(theta, P)``."""
    Pphi = np.einsum("mij,mj->mi", P, phi)
    k = Pphi / (lam + np.einsum("mi,mi->m", phi, Pphi))[:, None]
    err = y - np.einsum("mi,mi->m", theta, phi)
    return theta + k * err[:, None], (P - np.einsum("mi,mj->mij", k, Pphi)) / lam


def _first_unit(*xs) -> np.ndarray:
    """Per-cell unit fixed at an episode's first call: the largest ``|x|`` over ``xs``, 1 where all are 0."""
    unit = np.max(np.abs(np.stack(xs)), axis=0)
    return np.where(unit > 0, unit, 1.0)


def _cells(s_prev, a_prev, s):
    """``(shape, (s_prev, a_prev, s))``: the three channels as flat float64 per-cell vectors, and the shape of ``s``."""
    s = np.asarray(s, np.float64)
    return s.shape, tuple(np.asarray(x, np.float64).reshape(s.shape).ravel() for x in (s_prev, a_prev, s))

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

    @property
    def grid(self) -> int | None:
        """The inner controller's grid side (``eval.adapters.as_gym_policy`` tiles observations over it)."""
        return getattr(self.inner, "grid", None)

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
            self._theta, self._P = _rls_init(M, 5, self.p0)
            self._prev = None
            # unit of each cell's outputs, fixed at the episode's first call: makes the estimate (and so the
            # actions) exactly invariant to the gain's sign and size, which the prior theta = 0 would not be
            self._unit = _first_unit(s, s_prev, sp)
            self._scale = np.ones(M)
            self._calls = 0
        s, s_prev, sp = s / self._unit, s_prev / self._unit, sp / self._unit
        self._calls += 1
        self._scale = np.maximum(self._scale, np.abs(s))
        if self._prev is not None:
            # the last call's regressor phi_{t-1} = [s_{t-1}, s_{t-2}, a_{t-1}, a_{t-2}, 1] predicts s_t
            self._theta, self._P = _rls_step(self._theta, self._P, self._prev, s, self.lam)
        th = self._theta
        rest = th[:, 0] * s + th[:, 1] * s_prev + th[:, 3] * a_prev + th[:, 4]
        ok = np.abs(th[:, 2]) > 1e-6 * self._scale
        a = np.where(ok, (sp - rest) / np.where(ok, th[:, 2], 1.0), self.probe)
        if self._calls == 1:
            a = np.full(M, self.probe)
        a = np.clip(a, -1.0, 1.0)
        self._prev = self._phi(s, s_prev, a, a_prev)
        return a.reshape(shape).astype(np.float32)


class GainEstimator:
    """Per-cell signed DC gain from the cell's own steps: RLS on an ARX(``order``, ``input_lags``) model.

    The model is ``s_t = a1 s_{t-1} + ... + a_n s_{t-n} + b1 a_{t-1} + ... + b_m a_{t-m}`` (n = ``order``,
    m = ``input_lags``, default n) and the estimate ``(b1 + ... + b_m) / (1 - a1 - ... - a_n)``. A cell of
    order n is exactly such a model with m = n, or m = n + 1 when it has feedthrough (the held action's direct
    share ``D a_{t-1}`` in ``s_t``, ``datagen.random_cells``, is one more input lag), so
    ``GainEstimator(order=3, input_lags=4)`` is exact for the whole ``random`` family; the default ARX(2, 2) is
    exact for order <= 2 without feedthrough.

    Call ``update(s_prev, a_prev, s)`` once per step, from the episode's first call on (any array shape, one
    estimate per element), then ``gain()``. The first equation needs ``max(n, m)`` past steps, so it comes at
    call ``max(n, m)``; before it (and wherever ``|1 - a1 - ... - a_n|`` is not above ``min_den``) the estimate
    is the fallback ``+max(|s_0|, |s_1|)``, or with ``early`` that estimator's, which is then fed the same
    stream and answers until this model has as many equations as unknowns (``n + m``): a larger model is
    underdetermined for its first calls, a smaller one is not. Outputs are divided by a per-cell unit fixed at
    the first call (that same maximum), so the estimate scales with the cell: ``gain`` of the cell ``k * s`` is
    ``k`` times that of ``s``, sign included. ``|g_hat|`` is clipped into ``gain_range`` (the family's declared
    range, not the plant's).

    Parameters
    ----------
    gain_range : (float, float)
        Bounds of ``|g_hat|``, in output units per unit action.
    p0 : float
        Initial covariance scale (large: trust the data, an almost exact least-squares fit).
    lam : float
        Forgetting factor in (0, 1] (1: the cells are time-invariant).
    order : int >= 1
        Output lags n of the ARX model.
    input_lags : int >= 1, optional
        Action lags m (default: ``order``).
    min_den : float > 0
        Smallest ``|1 - a1 - ... - a_n|`` that makes an estimate (a cell with several slow poles has a small one).
    early : GainEstimator, optional
        The estimate of the first calls, before this model is determined (see above).
    """

    def __init__(self, gain_range=(0.05, 30.0), p0: float = 1e6, lam: float = 1.0, order: int = 2,
                 input_lags: int | None = None, min_den: float = 1e-3, early: "GainEstimator | None" = None):
        lo, hi = (float(v) for v in gain_range)
        if not 0 < lo <= hi:
            raise ValueError(f"gain range must be 0 < low <= high, got {gain_range}")
        if not 0 < lam <= 1:
            raise ValueError(f"forgetting factor must be in (0, 1], got {lam}")
        m = order if input_lags is None else input_lags
        if int(order) != order or order < 1 or int(m) != m or m < 1:
            raise ValueError(f"order and input lags must be integers >= 1, got {order} and {m}")
        if not min_den > 0:
            raise ValueError(f"min_den must be > 0, got {min_den}")
        self.gain_range, self.p0, self.lam = (lo, hi), float(p0), float(lam)
        self.order, self.input_lags, self.min_den, self.early = int(order), int(m), float(min_den), early
        self.reset()

    def reset(self) -> None:
        self._theta = None
        if self.early is not None:
            self.early.reset()

    def update(self, s_prev, a_prev, s) -> None:
        if self.early is not None:
            self.early.update(s_prev, a_prev, s)
        self._shape, (s_prev, a_prev, s) = _cells(s_prev, a_prev, s)
        n, m = self.order, self.input_lags
        if self._theta is None or self._theta.shape[0] != s.size:
            self._theta, self._P = _rls_init(s.size, n + m, self.p0)
            self._unit = _first_unit(s, s_prev)
            self._n = 0
            self._s_lags, self._a_lags = [], []  # s_{t-1}, s_{t-2}, ... and a_{t-1}, a_{t-2}, ..., newest first
        self._s_lags = [s_prev] + self._s_lags[:n - 1]
        self._a_lags = [a_prev] + self._a_lags[:m - 1]
        if len(self._s_lags) == n and len(self._a_lags) == m:
            u = self._unit
            phi = np.stack([x / u for x in self._s_lags] + self._a_lags, axis=-1)
            self._theta, self._P = _rls_step(self._theta, self._P, phi, s / u, self.lam)
            self._n += 1

    def gain(self) -> np.ndarray:
        """Signed estimate per cell, the shape of the last ``s``, float64, ``|g| in gain_range``."""
        if self._theta is None:
            raise RuntimeError("GainEstimator.gain() before any update()")
        th, n = self._theta, self.order
        if self.early is not None and self._n < n + self.input_lags:
            return self.early.gain()
        den = 1.0 - th[:, :n].sum(axis=1)
        ok = (self._n > 0) & (np.abs(den) > self.min_den)
        g = np.where(ok, self._unit * th[:, n:].sum(axis=1) / np.where(ok, den, 1.0), self._unit)
        g = np.where(np.isfinite(g) & (g != 0), g, self._unit)
        lo, hi = self.gain_range
        return (np.sign(g) * np.clip(np.abs(g), lo, hi)).reshape(self._shape)


def exact_estimator(max_order: int = 3, gain_range=(0.05, 30.0)) -> GainEstimator:
    """The ``GainEstimator`` that is exact for cells of order <= ``max_order``, feedthrough included (the
    ``random`` family's ``--max-order``): ARX(``max_order``, ``max_order + 1``), an almost exact least-squares
    fit (``p0 = 1e10``), ``min_den = 1e-6``. Until it has ``2 max_order + 1`` equations (as many as unknowns)
    the default ARX(2, 2) answers for it."""
    return GainEstimator(gain_range, p0=1e10, order=max_order, input_lags=max_order + 1, min_den=1e-6,
                         early=GainEstimator(gain_range))


ESTIMATORS: tuple[str, ...] = ("arx22", "exact")
"""Names of the plant-blind estimators ``make_estimator`` builds (``scripts/random_family.py --estimator``, ``eval serve``)."""


def make_estimator(name: str, max_order: int = 3) -> GainEstimator:
    """``arx22``: ``GainEstimator()``; ``exact``: ``exact_estimator(max_order)``; ValueError for another name."""
    if name not in ESTIMATORS:
        raise ValueError(f"unknown estimator {name!r}; choose one of {', '.join(ESTIMATORS)}")
    return exact_estimator(max_order) if name == "exact" else GainEstimator()


class FixedGain:
    """Known per-cell gains (informed: for tests and diagnostics, not a plant-blind estimator)."""

    def __init__(self, gain):
        self.value = np.asarray(gain, np.float64)
        if np.any(self.value == 0) or not np.all(np.isfinite(self.value)):
            raise ValueError("fixed gains must be finite and non-zero")

    def reset(self) -> None:
        self._shape = None

    def update(self, s_prev, a_prev, s) -> None:
        self._shape = np.shape(s)

    def gain(self) -> np.ndarray:
        return np.broadcast_to(self.value, self._shape).astype(np.float64)


class NormalisedController:
    """Run ``inner`` on per-cell normalised inputs: ``s / g_hat`` with ``g_hat`` from ``estimator``.

    At each call ``act(s_prev, a_prev, s, setpoint)`` the estimator is updated with ``(s_prev, a_prev, s)``;
    the first ``probe_steps`` calls after ``reset`` return ``+amplitude``; later calls return
    ``inner.act(s_prev / g, a_prev, s / g, setpoint / g)`` with ``g = estimator.gain()`` (signed, per cell).
    Actions are not scaled: dividing by a signed ``g`` makes every cell one of positive gain about 1, whose
    actions are the raw ones. A DDPM inner with history channels (``DiffusionController``, ``history`` > 0)
    gets them from this wrapper, every past state divided by the *current* ``g`` (its buffer is refilled
    before each call, probe calls included), which is how ``normalised_windows`` builds training windows.

    Parameters
    ----------
    inner : controller
        Plant-blind, trained on windows normalised by the same estimator (``normalised_windows``).
    estimator : GainEstimator, FixedGain or anything with ``reset``, ``update`` and ``gain``
        Default ``GainEstimator()``.
    probe_steps : int >= 0
        Calls answered with the probe before ``inner`` takes over.
    amplitude : float
        Probe action, non-zero, in [-1, 1].
    step_limit : float, optional
        Reference governor in normalised units (DESIGN §8): the inner controller is asked for
        ``s' + clip(sp' - s', -step_limit, step_limit)``, a step toward the setpoint it can take in one step
        (``DiffusionController(governor=True)`` does the same with the training data's ``step_p95``).
    """

    def __init__(self, inner, estimator=None, probe_steps: int = 1, amplitude: float = 0.5, name: str | None = None,
                 step_limit: float | None = None):
        if step_limit is not None and not step_limit > 0:
            raise ValueError(f"step limit must be > 0, got {step_limit}")
        self.step_limit = None if step_limit is None else float(step_limit)
        if int(probe_steps) < 0:
            raise ValueError(f"probe steps must be >= 0, got {probe_steps}")
        if not -1.0 <= amplitude <= 1.0 or amplitude == 0:
            raise ValueError(f"probe amplitude must be non-zero and in [-1, 1], got {amplitude}")
        self.inner = inner
        self.estimator = estimator if estimator is not None else GainEstimator()
        self.probe_steps, self.amplitude = int(probe_steps), float(amplitude)
        self.history = int(getattr(inner, "history", 0) or 0)
        self.name = name or f"normalised+{getattr(inner, 'name', type(inner).__name__)}"
        self.reset()

    @property
    def grid(self) -> int | None:
        """The inner controller's grid side (``eval.adapters.as_gym_policy`` tiles observations over it)."""
        return getattr(self.inner, "grid", None)

    def reset(self, batch: int | None = None) -> None:
        self.estimator.reset()
        self._calls = 0
        self._past: list[tuple[np.ndarray, np.ndarray]] = []  # raw (s_prev, a_prev) of earlier calls
        if callable(getattr(self.inner, "reset", None)):
            self.inner.reset(batch)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        self._calls += 1
        self.estimator.update(s_prev, a_prev, s)
        raw = (np.asarray(s_prev, np.float64), np.asarray(a_prev, np.float32))
        past = self._past
        self._past = (past + [raw])[-max(self.history, 1):]
        if self._calls <= self.probe_steps:
            return np.full(np.shape(s), self.amplitude, dtype=np.float32)
        g = self.estimator.gain()
        if self.history and hasattr(self.inner, "_past"):
            # the DDPM's history buffer, newest last, in the current units (DiffusionController.window)
            self.inner._past = [((ps / g).astype(np.float32), pa) for ps, pa in past[-self.history:]]
        f = lambda x: (np.asarray(x, np.float64) / g).astype(np.float32)  # noqa: E731
        s_n, sp_n = f(s), f(setpoint)
        if self.step_limit is not None:
            sp_n = s_n + np.clip(sp_n - s_n, -self.step_limit, self.step_limit)
        return self.inner.act(f(s_prev), np.asarray(a_prev, np.float32), s_n, sp_n)


def normalised_windows(states, actions, history: int, estimator=None, gain=None, first: int | None = None):
    """Training runs in the units ``NormalisedController`` feeds its inner model: one short run per window.

    Parameters
    ----------
    states : (R, T+1, N, N) array, actions : (R, T, N, N) array
        Raw runs (a dataset's ``states`` / ``actions``; ``a_0`` is the episode-start step).
    history : int
        History steps H of the model to train.
    estimator : GainEstimator, optional
        Run along each run exactly as the controller runs it (``update(s_{t-1}, a_{t-1}, s_t)`` at t = 1 …);
        the window at step t is divided by its estimate after step t.
    gain : (R, N, N) array, optional
        Known gains instead of an estimator (informed; one unit per run and cell).
    first : int, optional
        Step of the first window, 1 … 1+H (default 1+H: every channel comes from the run). Below 1+H the
        windows of the opening are included too, their history before the run's start filled as the
        controller fills it (``DiffusionController.window``): ``s_0`` and a zero action. That is the window
        the model is fed at those steps in closed loop, and the opening is where the estimate is least sure.

    Returns
    -------
    states (R', H+3, N, N), actions (R', H+2, N, N) float32: R' = R (T - first) short runs, each holding
    ``s_{t-1-H} … s_{t+1}`` and ``a_{t-1-H} … a_t`` of one window at step t = first … T-1, states divided by
    that window's unit; a dataset of them has exactly one window per run (``diffusion.data``).
    """
    S = np.asarray(states, np.float64)
    A = np.asarray(actions, np.float64)
    R, T1 = S.shape[:2]
    T, H = T1 - 1, int(history)
    if (estimator is None) == (gain is None):
        raise ValueError("give exactly one of estimator and gain")
    first = 1 + H if first is None else int(first)
    if not 1 <= first <= 1 + H:
        raise ValueError(f"first window step must be in 1 … {1 + H}, got {first}")
    if gain is not None:
        units = np.broadcast_to(np.asarray(gain, np.float64)[:, None], S.shape)
    else:
        units = np.empty_like(S)
        estimator.reset()
        for t in range(1, T):
            estimator.update(S[:, t - 1], A[:, t - 1], S[:, t])
            units[:, t] = estimator.gain()
    # the run with the controller's history before its start: s_0 repeated, zero actions (pad = 1 + H - first)
    pad = 1 + H - first
    if pad:
        S = np.concatenate([np.repeat(S[:, :1], pad, axis=1), S], axis=1)
        A = np.concatenate([np.zeros((R, pad) + A.shape[2:]), A], axis=1)
    ts = np.arange(first, T)
    out_s = np.empty((R, len(ts), H + 3) + S.shape[2:], np.float32)
    out_a = np.empty((R, len(ts), H + 2) + S.shape[2:], np.float32)
    for j, t in enumerate(ts):
        i = t + pad  # step t's index in the padded run
        out_s[:, j] = S[:, i - 1 - H:i + 2] / units[:, t][:, None]
        out_a[:, j] = A[:, i - 1 - H:i + 1]
    return out_s.reshape((-1,) + out_s.shape[2:]), out_a.reshape((-1,) + out_a.shape[2:])


def saturated_windows(states, actions, response, rng, share: float = 0.5, span: float = 2.0):
    """Relabelled copies of training windows that teach the model the clipped one-step inverse (issue 18).

    The data policy's windows never ask for an ``s_{t+1}`` beyond what ``|a_t| <= 1`` reaches, but a controller
    asked for the setpoint often does (a setpoint step): there the one-step oracle saturates, and a model that
    has only seen reachable targets answers with a moderate action (on the validation split, where the oracle
    saturates in ``constant``, the chosen DDPM's mean ``|a|`` was 0.55-0.8, the RLS baseline's 0.99). Each copy
    keeps a window's history and ``s_t``, takes ``a_t = ±1`` (random sign) and moves ``s_{t+1}`` to that action's
    edge, ``s_{t+1} + response (a' - a_t)``, and beyond it by ``U(0, span)`` in the direction ``a'`` moves it.
    For that target the clipped one-step inverse is exactly ``a'`` (tested against ``oracle_action``).

    Parameters
    ----------
    states (R, H+3, N, N), actions (R, H+2, N, N) : short runs of one window each (``normalised_windows``).
    response (R, N, N) : each window's cell's one-step response ``C B`` (``C B_d + D`` with feedthrough: how much
        ``s_{t+1}`` moves per unit of ``a_t``), in the window's units (divided by its unit).
    rng : numpy Generator; which windows are copied, the signs and the distances.
    share : expected share of windows copied.
    span : the largest distance beyond the edge, in the window's units (2: a unit-gain cell's reachable width).

    Returns
    -------
    states (R', H+3, N, N), actions (R', H+2, N, N) float32: the copies, R' ~ share R.
    """
    S = np.asarray(states, np.float64)
    A = np.asarray(actions, np.float64)
    h = np.asarray(response, np.float64)
    pick = np.flatnonzero(rng.random(S.shape[0]) < share)
    S, A, h = S[pick].copy(), A[pick].copy(), h[pick]
    label = rng.choice([-1.0, 1.0], size=A[:, -1].shape)
    edge = S[:, -1] + h * (label - A[:, -1])
    S[:, -1] = edge + np.sign(h * label) * rng.uniform(0.0, span, size=edge.shape)
    A[:, -1] = label
    return S.astype(np.float32), A.astype(np.float32)
