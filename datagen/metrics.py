"""Per-step metrics shared by all three stages, each defined once (DESIGN §6): the eq. 8 band score of a
cell-step, action precision, sign precision, the correlation matrix and the action correlation.

Pure numpy functions: arrays in, arrays or floats out. They live in the lowest layer (datagen) because the
environments (``datagen.envs``, ``datagen.setpoint_wrapper``), the sampler's summary (``diffusion.sample_cli``)
and the evaluation (``eval.metrics``, ``eval.offline``) all score with them; none re-implements one.
Episode-level metrics (band reward per episode, NRMSE, recovery) are in ``eval.metrics``.

    from datagen.metrics import band_score, band_tolerance
    r = band_score(s_next, sp_next, band_tolerance(reach))   # 1 in the band, 0.1 outside, per cell-step
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BAND_FRACTION",
    "BAND_OUTSIDE",
    "TIE_SLACK",
    "band_tolerance",
    "in_band",
    "band_score",
    "correlation_matrix",
    "action_precision",
    "sign_precision",
    "action_corr",
]

BAND_FRACTION: float = 0.05
"""Half-width of the reward band as a fraction of the setpoint range ``2 * reach`` (paper eq. 8)."""

BAND_OUTSIDE: float = 0.1
"""Reward of a cell-step outside the band (paper eq. 8: 1 inside, 0.1 outside)."""

TIE_SLACK: float = 1e-5
"""Relative slack of every band comparison ``|x - y| <= tol * (1 + TIE_SLACK)``: on float32 data a difference
that is exactly the tolerance in decimal (e.g. 0.1) is rounded above it; the slack (well below any meaningful
difference) counts such ties as inside, so hand-made examples give the answer a user expects."""


def band_tolerance(reach):
    """Half-width of the eq. 8 band for a cell of reachable half-range ``reach``: 5% of the range ``2 * reach``."""
    return BAND_FRACTION * 2.0 * np.asarray(reach, dtype=np.float64)


def in_band(s, sp, tol) -> np.ndarray:
    """Where ``|s - sp| <= tol`` (ties within ``TIE_SLACK``): the band test of eq. 8, broadcast, bool."""
    err = np.abs(np.asarray(s, dtype=np.float64) - np.asarray(sp, dtype=np.float64))
    return err <= np.asarray(tol, dtype=np.float64) * (1.0 + TIE_SLACK)


def band_score(s, sp, tol, bound=None) -> np.ndarray:
    """Paper eq. 8 per cell-step: 1 where ``|s - sp| <= tol`` (ties within ``TIE_SLACK``), else ``BAND_OUTSIDE``
    (0.1); 0 where ``|s| >= bound`` when a bound is given (the draft's admissible range).

    Parameters
    ----------
    s, sp : array_like, broadcastable
        Reached state ``s_{t+1}`` and the setpoint ``sp_{t+1}`` it was asked to reach.
    tol : float or array_like, broadcastable
        Half-width of the band (the draft's ``theta_Omega / 2``); DESIGN §6 uses ``band_tolerance(reach)``.
    bound : float or array_like, optional
        Admissible range ``(-bound, bound)`` of ``s``; outside it the score is 0.

    Returns
    -------
    numpy.ndarray of float64, the broadcast shape of the inputs.
    """
    s = np.asarray(s, dtype=np.float64)
    r = np.where(in_band(s, sp, tol), 1.0, BAND_OUTSIDE)
    if bound is not None:
        r = np.where(np.abs(s) < np.asarray(bound, dtype=np.float64), r, 0.0)
    return r


def _as64(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.size == 0:
        raise ValueError(f"{name} is empty")
    return arr


def _same_shape(a: np.ndarray, b: np.ndarray, na: str, nb: str) -> None:
    if a.shape != b.shape:
        raise ValueError(f"{na} has shape {a.shape} but {nb} has shape {b.shape}; they must match")


def correlation_matrix(generated, true) -> np.ndarray:
    """Pearson correlation between every generated channel and every true channel (DESIGN §6).

    Parameters
    ----------
    generated, true : array_like, (B, C, N, N)
        Generated and true held-out windows, channels as ``CHANNELS`` (any C ≥ 1).

    Returns
    -------
    (C, C) float64
        Entry ``(i, j)`` is Pearson's r between ``generated[:, i]`` and ``true[:, j]`` over all B·N·N
        cells. A channel that is constant (zero variance, e.g. ``a_prev`` at episode starts only, or a
        ``zero`` setpoint channel) has no defined correlation: its row or column is NaN, never a warning
        or a made-up 0. Known (conditioned) channels show their conditioning, e.g. r = 1 on the diagonal.
    """
    g = _as64(generated, "generated")
    t = _as64(true, "true")
    _same_shape(g, t, "generated", "true")
    if g.ndim != 4:
        raise ValueError(f"windows must be (B, C, N, N); got shape {g.shape}")
    C = g.shape[1]
    gc = np.moveaxis(g, 1, 0).reshape(C, -1)
    tc = np.moveaxis(t, 1, 0).reshape(C, -1)
    gc = gc - gc.mean(axis=1, keepdims=True)
    tc = tc - tc.mean(axis=1, keepdims=True)
    gn = np.sqrt(np.einsum("ij,ij->i", gc, gc))
    tn = np.sqrt(np.einsum("ij,ij->i", tc, tc))
    # zero variance up to rounding: relative to the channel's magnitude (scale-free)
    gscale = np.abs(g).max() * np.sqrt(gc.shape[1]) * 1e-12
    tscale = np.abs(t).max() * np.sqrt(tc.shape[1]) * 1e-12
    gok = gn > gscale
    tok = tn > tscale
    cov = gc @ tc.T
    denom = np.outer(np.where(gok, gn, 1.0), np.where(tok, tn, 1.0))
    r = np.clip(cov / denom, -1.0, 1.0)
    r[~gok, :] = np.nan
    r[:, ~tok] = np.nan
    return r


def action_precision(a_hat, a, tol: float = BAND_FRACTION) -> float:
    """Share of cells with ``|â - a| <= tol * 2``: precision@5% of the action range [-1, 1] (DESIGN §6).

    Parameters
    ----------
    a_hat, a : array_like, same shape (e.g. (B, N, N))
        Generated and true actions.
    tol : float
        Tolerance as a fraction of the action range (width 2); 0.05 gives |â - a| <= 0.1.

    Returns
    -------
    float in [0, 1]. Differences equal to the tolerance up to float32 rounding count as inside.
    """
    ah = _as64(a_hat, "a_hat")
    at = _as64(a, "a")
    _same_shape(ah, at, "a_hat", "a")
    if not tol > 0:
        raise ValueError(f"tol must be > 0, got {tol}")
    return float(np.mean(np.abs(ah - at) <= tol * 2.0 * (1.0 + TIE_SLACK)))


def sign_precision(a_hat, a) -> float:
    """Share of cells with ``sign(â) == sign(a)`` (DESIGN §6); an exact 0 only matches an exact 0.

    Parameters
    ----------
    a_hat, a : array_like, same shape

    Returns
    -------
    float in [0, 1]
    """
    ah = _as64(a_hat, "a_hat")
    at = _as64(a, "a")
    _same_shape(ah, at, "a_hat", "a")
    return float(np.mean(np.sign(ah) == np.sign(at)))


def action_corr(a_hat, a) -> float:
    """Pearson's r between generated and true actions over all cells; NaN when either is constant.

    Parameters
    ----------
    a_hat, a : array_like, same shape (e.g. (B, N, N))

    Returns
    -------
    float in [-1, 1], or NaN
    """
    ah = _as64(a_hat, "a_hat").ravel()
    at = _as64(a, "a").ravel()
    if ah.shape != at.shape:
        raise ValueError(f"a_hat has {ah.size} values but a has {at.size}; they must match")
    if not (ah.std() > 0 and at.std() > 0):
        return float("nan")
    return float(np.corrcoef(ah, at)[0, 1])
