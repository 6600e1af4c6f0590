"""The episode metrics of DESIGN §6: band reward per episode, tracking NRMSE, recovery after a switch,
ratio intervals; with the per-step metrics of ``datagen.metrics`` (band score, precision, correlation),
which this module imports and exports, so ``eval`` code finds every metric here.

Pure numpy functions: arrays in, arrays or floats out. Every other module (closed-loop runner, tables,
report) calls these; none re-implements a metric.

Conventions
-----------
- Windows are ``(B, C, N, N)``, channels as ``datagen.schema.CHANNELS`` (``s_prev, a_prev, s, a, s_next``).
- Closed-loop arrays are ``(E, T, N, N)``: E episodes, T scored steps, an N×N grid.
- ``reach`` is the per-cell setpoint half-range of ``datagen.setpoints.reachable_range``: the largest
  ``|s|`` constant actions in [-1, 1] reach at steady state. The setpoint *range* of cell k is
  ``2 * reach_k``; the band is 5% of that range, the NRMSE is normalised by it.
"""

from __future__ import annotations

import numpy as np

from datagen.metrics import (BAND_FRACTION, BAND_OUTSIDE, _as64, _same_shape, action_corr, action_precision,
                             band_score, band_tolerance, correlation_matrix, in_band, sign_precision)

__all__ = [
    "BAND_FRACTION",
    "BAND_OUTSIDE",
    "correlation_matrix",
    "action_precision",
    "sign_precision",
    "action_corr",
    "band_reward",
    "median_band_reward",
    "tracking_nrmse",
    "RECOVERY_HOLD",
    "AFTER_SWITCH_WINDOW",
    "recovery_times",
    "median_recovery",
    "band_reward_after",
    "ratio_interval",
]

def _reach_for(reach, s: np.ndarray) -> np.ndarray:
    r = _as64(reach, "reach")
    if np.any(~(r > 0)):
        raise ValueError("reach must be > 0 in every cell (a cell no action moves cannot track a setpoint)")
    try:
        np.broadcast_shapes(r.shape, s.shape)
    except ValueError:
        raise ValueError(
            f"reach of shape {r.shape} does not broadcast to the trajectories' shape {s.shape}; "
            "pass (N, N) for one plant or (E, 1, N, N) for one plant per episode"
        ) from None
    return r


def _episodes(s_next, sp_next, reach):
    s = _as64(s_next, "s_next")
    sp = _as64(sp_next, "sp_next")
    _same_shape(s, sp, "s_next", "sp_next")
    if s.ndim != 4:
        raise ValueError(f"trajectories must be (E, T, N, N); got shape {s.shape}")
    return s, sp, _reach_for(reach, s)


def band_reward(s_next, sp_next, reach) -> np.ndarray:
    """Closed-loop band reward per episode (paper eq. 8 on every cell, DESIGN §6).

    A cell-step scores 1 when ``|s_{t+1} - sp_{t+1}| <= 0.05 * (2 * reach_k)`` and 0.1 otherwise; an
    episode's reward is the mean over its cells and steps.

    Parameters
    ----------
    s_next : array_like, (E, T, N, N)
        Achieved next outputs ``s_{t+1}`` over the T scored steps of E episodes.
    sp_next : array_like, (E, T, N, N)
        The setpoints ``sp_{t+1}`` they were asked to reach.
    reach : array_like, (N, N) or (E, 1, N, N)
        Per-cell reachable half-range (``reachable_range(plant)``), > 0.

    Returns
    -------
    (E,) float64 in [0.1, 1]
    """
    s, sp, r = _episodes(s_next, sp_next, reach)
    score = band_score(s, sp, band_tolerance(r))
    return score.reshape(s.shape[0], -1).mean(axis=1)


def median_band_reward(rewards) -> float:
    """Median of per-episode band rewards (as the draft's Table 3). NaN for no episodes."""
    r = np.asarray(rewards, dtype=np.float64).ravel()
    return float(np.median(r)) if r.size else float("nan")


def tracking_nrmse(s_next, sp_next, reach) -> np.ndarray:
    """Normalised tracking RMSE per episode: RMS over cells and steps of ``(s - sp) / (2 * reach_k)``.

    Parameters are as for ``band_reward``. Returns (E,) float64 ≥ 0; 0.05 means a typical error of 5% of
    the setpoint range (the band's half-width).
    """
    s, sp, r = _episodes(s_next, sp_next, reach)
    e = (s - sp) / (2.0 * r)
    return np.sqrt((e**2).reshape(s.shape[0], -1).mean(axis=1))


RECOVERY_HOLD: int = 3
"""Consecutive in-band steps that count as recovered after a plant switch (issue 16)."""

AFTER_SWITCH_WINDOW: int = 20
"""Steps after a plant switch over which ``band_reward_after`` scores."""


def recovery_times(s_after, sp_after, reach, hold: int = RECOVERY_HOLD) -> np.ndarray:
    """Steps after a plant switch until each cell is back in its band for ``hold`` consecutive steps.

    With the switch at step K, ``s_after[:, j - 1]`` is ``s_{K+j}``, the j-th output after it. A cell's
    recovery time is the smallest j >= 1 such that ``s_{K+j} … s_{K+j+hold-1}`` are all within the band
    (``|s - sp| <= 0.05 · 2 · reach``, as ``band_reward``). A controller that keeps every cell in band
    through the switch scores 1; a cell out of band at ``s_{K+1}, s_{K+2}`` and in band from ``s_{K+3}``
    on scores 3.

    Parameters
    ----------
    s_after, sp_after : array_like, (E, T', N, N)
        Outputs ``s_{K+1} … s_{K+T'}`` and their setpoints, T' >= ``hold``.
    reach : array_like, (N, N) or broadcastable to (E, T', N, N)
        Reach of the plant in force after the switch.
    hold : int >= 1

    Returns
    -------
    (E, N, N) float64: j per cell, ``inf`` where no run of ``hold`` in-band steps starts within the
    ``T' - hold + 1`` steps that leave room for one (never recovered in the episode).
    """
    s, sp, r = _episodes(s_after, sp_after, reach)
    hold = int(hold)
    if hold < 1:
        raise ValueError(f"hold must be >= 1, got {hold}")
    if s.shape[1] < hold:
        raise ValueError(f"{s.shape[1]} steps after the switch cannot hold the band for {hold} steps")
    inside = in_band(s, sp, band_tolerance(r))
    starts = s.shape[1] - hold + 1
    run = np.ones((s.shape[0], starts) + s.shape[2:], dtype=bool)
    for i in range(hold):
        run &= inside[:, i:i + starts]
    first = np.argmax(run, axis=1).astype(np.float64) + 1.0
    return np.where(run.any(axis=1), first, np.inf)


def median_recovery(times, mask=None) -> float:
    """Median recovery time over cells and episodes; never-recovered cells (``inf``) rank above all others.

    So the median is ``inf`` when more than half of the cells never recover, and finite otherwise (an
    even count whose two middle values are a finite one and ``inf`` gives ``inf``). ``mask`` (broadcastable
    to ``times``, bool) restricts the median to some cells, e.g. those the switch changed. NaN for no cells.
    """
    t = np.asarray(times, dtype=np.float64)
    if mask is not None:
        t = t[np.broadcast_to(np.asarray(mask, dtype=bool), t.shape)]
    t = t.ravel()
    if t.size == 0:
        return float("nan")
    t = np.sort(t)
    n = t.size
    lo, hi = t[(n - 1) // 2], t[n // 2]
    return float(hi) if not np.isfinite(hi) else float(0.5 * (lo + hi))


def band_reward_after(s_after, sp_after, reach, mask=None, window: int = AFTER_SWITCH_WINDOW) -> np.ndarray:
    """Band reward per episode over the first ``window`` steps after a switch, on the cells in ``mask``.

    Parameters
    ----------
    s_after, sp_after : array_like, (E, T', N, N)
        ``s_{K+1} …`` and their setpoints (as ``recovery_times``); the first ``min(window, T')`` are scored.
    reach : array_like, (N, N) or broadcastable
        Reach of the plant in force after the switch.
    mask : array_like of bool, (N, N) or (E, N, N), optional
        Cells to score (default all). Each episode needs at least one.
    window : int >= 1

    Returns
    -------
    (E,) float64 in [0.1, 1]: mean over the scored cells and steps of eq. 8 (1 in band, 0.1 outside).
    """
    s, sp, r = _episodes(s_after, sp_after, reach)
    if int(window) < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    w = min(int(window), s.shape[1])
    r = np.broadcast_to(r, s.shape)[:, :w]
    s, sp = s[:, :w], sp[:, :w]
    score = band_score(s, sp, band_tolerance(r))
    m = np.ones(s.shape[:1] + s.shape[2:], dtype=bool) if mask is None else \
        np.broadcast_to(np.asarray(mask, dtype=bool), s.shape[:1] + s.shape[2:])
    counts = m.reshape(m.shape[0], -1).sum(axis=1)
    if np.any(counts == 0):
        raise ValueError("mask selects no cell in some episode")
    per_cell = score.mean(axis=1)  # (E, N, N)
    return (per_cell * m).reshape(m.shape[0], -1).sum(axis=1) / (counts * 1.0)


def ratio_interval(rewards, oracle_rewards, *, n_boot: int = 2000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of ``median(rewards) / median(oracle_rewards)`` over paired episodes.

    Episode i of both arrays is the same plant, initial state and setpoints, so each resample draws the same
    episode indices for both. Returns ``(low, high)`` at ``level`` (default 95%); NaN where the oracle's
    resampled median is 0.
    """
    r = np.asarray(rewards, dtype=np.float64).ravel()
    o = np.asarray(oracle_rewards, dtype=np.float64).ravel()
    if r.shape != o.shape or r.size == 0:
        raise ValueError(f"need paired, non-empty per-episode rewards, got {r.shape} and {o.shape}")
    idx = np.random.default_rng([int(seed), 0xB007]).integers(0, r.size, (int(n_boot), r.size))
    num, den = np.median(r[idx], axis=1), np.median(o[idx], axis=1)
    ratios = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)
    lo, hi = np.nanpercentile(ratios, [50 * (1 - level), 50 * (1 + level)])
    return float(lo), float(hi)
