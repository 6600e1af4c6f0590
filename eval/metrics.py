"""The metrics of DESIGN §6, each defined once: correlation matrix, precision, band reward, tracking NRMSE.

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

__all__ = [
    "BAND_FRACTION",
    "BAND_OUTSIDE",
    "correlation_matrix",
    "action_precision",
    "sign_precision",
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

BAND_FRACTION: float = 0.05
"""Half-width of the reward band as a fraction of the setpoint range ``2 * reach`` (paper eq. 8)."""

BAND_OUTSIDE: float = 0.1
"""Reward of a cell-step outside the band (paper eq. 8: 1 inside, 0.1 outside)."""

# Comparisons ``|x - y| <= tol`` on float32 data: a difference that is exactly the tolerance in decimal
# (e.g. 0.1) is rounded above it in float32; this slack (well below any meaningful difference) counts such
# ties as inside, so hand-made examples give the answer a user expects.
_TIE_SLACK = 1e-6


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
    return float(np.mean(np.abs(ah - at) <= tol * 2.0 + _TIE_SLACK))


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
    inside = np.abs(s - sp) <= BAND_FRACTION * 2.0 * r + _TIE_SLACK * r
    score = np.where(inside, 1.0, BAND_OUTSIDE)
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
    inside = np.abs(s - sp) <= BAND_FRACTION * 2.0 * r + _TIE_SLACK * r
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
    inside = np.abs(s - sp) <= BAND_FRACTION * 2.0 * r + _TIE_SLACK * r
    score = np.where(inside, 1.0, BAND_OUTSIDE)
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
