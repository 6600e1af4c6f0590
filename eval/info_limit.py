"""What a plant-blind controller that sees only the five channels can reach on ``mimo`` grids (issue 12).

On a ``mimo`` grid every action moves every output, through a fresh random ``C B`` (``datagen.cells.mimo_matrices``:
``B, C ~ N(0, 1)``). A controller that did not see the plant and sees only ``(s_{t-1}, a_{t-1}, s_t, sp_{t+1})``
knows the effect of one action direction and nothing else. For the ``gain`` family the free response is the
family's, not the plant's (``A = -I``, so ``A_d = e^{-dt} I`` for every plant), and the last step gives exactly

    d = s_t - e^{-dt} s_{t-1} = C B_d a_{t-1},

the response to ``a_{t-1}``. Any other direction ``r`` orthogonal to ``a_{t-1}`` has an effect ``C B_d r`` whose
posterior mean is zero: the draw of ``B`` is invariant to rotations of the input space that fix ``a_{t-1}``
(exactly before the scalar normalisation of ``C``, which depends on ``B`` only through one median of ``N^2`` row
sums and concentrates). So, for squared error, the best one-step action is ``a_t = λ a_{t-1}`` with

    λ* = argmin_λ ||sp_{t+1} - e^{-dt} s_t - λ d||^2   subject to |λ a_{t-1}| <= 1 (a clipped least squares),

and adding any orthogonal component only adds variance. ``FiveChannelLimit`` is that controller: the
information limit of the memoryless five-channel class the DDPM (without history) belongs to, reported beside the
one-step oracle (which knows the plant and its state) and the zero action. Two caveats, both in the tables' notes:
the closed-loop score is the band reward, not squared error, and a controller with memory (history channels,
RLS) can learn more directions over an episode.

The runner's shared first action is ``a_0 = 0``, which identifies nothing, so the first call applies a probe
(``+amplitude`` everywhere; ``amplitude=0`` keeps the zero action, and then ``λ a_{t-1}`` stays 0).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["FiveChannelLimit", "BASELINE", "render_mimo_fit"]

BASELINE = "five-channel-limit"
"""Its name as an ``eval study`` baseline and a results column."""


class FiveChannelLimit:
    """Plant-blind, memoryless one-step controller along the last action (the module docstring derives it).

    Parameters
    ----------
    rho : float
        The free-response factor every plant of the family shares (``e^{-dt}`` for ``gain``; ``for_family``).
    amplitude : float
        Probe action of the first call after ``reset`` (0: no probe).
    """

    name = BASELINE

    def __init__(self, rho: float, amplitude: float = 0.5):
        if not 0.0 <= rho < 1.0:
            raise ValueError(f"free-response factor rho must be in [0, 1), got {rho}")
        if not 0.0 <= amplitude <= 1.0:
            raise ValueError(f"probe amplitude must be in [0, 1], got {amplitude}")
        self.rho, self.amplitude = float(rho), float(amplitude)
        self._calls = 0

    @classmethod
    def for_family(cls, family: str, dt: float, amplitude: float = 0.5) -> "FiveChannelLimit":
        """The limit controller of a cell family whose free response is shared by all its plants (``gain`` only)."""
        if family != "gain":
            raise ValueError(f"the five-channel limit is derived for the gain family (A_d = e^(-dt) I on every plant); "
                             f"the free response of a {family!r} plant is the plant's own")
        return cls(float(np.exp(-dt)), amplitude)

    def reset(self, batch: int | None = None) -> None:
        self._calls = 0

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        shape = np.shape(s)
        self._calls += 1
        if self._calls == 1 and self.amplitude > 0:
            return np.full(shape, self.amplitude, dtype=np.float32)
        flat = lambda v: np.asarray(v, np.float64).reshape(shape[0] if len(shape) > 2 else 1, -1)
        sp, sn, a = flat(s_prev), flat(s), flat(a_prev)
        d = sn - self.rho * sp                     # C B_d a_{t-1}: the one response the channels show
        e = flat(setpoint) - self.rho * sn         # what a_t must add to the free response
        dd = np.einsum("bi,bi->b", d, d)
        peak = np.abs(a).max(axis=1)
        known = (dd > 1e-12) & (peak > 0)
        lam = np.where(known, np.einsum("bi,bi->b", e, d) / np.where(known, dd, 1.0), 0.0)
        bound = 1.0 / np.where(peak > 0, peak, 1.0)
        lam = np.clip(lam, -bound, bound)
        return np.clip(lam[:, None] * a, -1.0, 1.0).reshape(shape).astype(np.float32)


def render_mimo_fit(data: dict) -> str:
    """README block ``mimo_fit`` from ``scripts/mimo_fit.py``'s JSON: per model its relative error on its own
    training windows beside the limit's, and one reading computed from the rows."""
    rows = data["rows"]
    lines = ["| model | preset | data policy | training plants | windows | DDPM rel. RMSE | limit rel. RMSE "
             "| factor rank corr. DDPM / limit |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e = r["relative_rmse"]
        fc = r.get("factor_rank_correlation")
        lines.append(f"| `{Path(r['model']).name}` | `{r['preset']}` | `{r['policy']}` | {r['data_plants']} | "
                     f"{r['windows']} | {e['ddpm']:.2f} | {e['five-channel-limit']:.2f} | "
                     + (f"{fc['ddpm']:.2f} / {fc['five-channel-limit']:.2f}" if fc else "–") + " |")
    worse = [r for r in rows if r["relative_rmse"]["ddpm"] > r["relative_rmse"]["five-channel-limit"]]
    reading = (f"On its own training windows the DDPM's error is above the limit's for {len(worse)} of {len(rows)} "
               f"models")
    resc = [r for r in rows if r.get("factor_rank_correlation")]
    if resc:
        fc = lambda who: ", ".join(f"{r['factor_rank_correlation'][who]:.2f}" for r in resc)  # noqa: E731
        reading += (f"; on `rescale` data the rank correlation of the grid factor with the true one is "
                    f"{fc('five-channel-limit')} for the limit and {fc('ddpm')} for the DDPM")
    return ("\n".join(lines) + f"\n\nRelative RMSE: RMS of (action − the window's a_t) over RMS of a_t (1 = the zero "
            f"action). {reading}. Commit `{str(data.get('git_commit'))[:10]}`"
            + (f" (uncommitted edits: {data['git_dirty']})" if data.get("git_dirty") else "") + ".\n")
