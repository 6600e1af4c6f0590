"""Where in an episode a controller's tracking error lies: the opening steps against the rest (issue 12).

Issue 12's NRMSE target (within 1.1x the one-step oracle's) is missed in the ``zero`` scenario on ``first-order``
grids, by every plant-blind controller, while the band reward is within a few percent of the oracle's. In
``zero`` the setpoint is 0 and the plant starts at the steady state of a random action field
(``Plant.reset``), so the whole error is the initial offset and how fast it is removed: the oracle's error is
exactly 0 once the offset is gone, and its NRMSE is small, so a small absolute excess is a large ratio.

``error_profile`` splits a closed-loop run's squared error in time: the RMS normalised error
``(s_{t+1} - sp_{t+1}) / (2 reach)`` per scored step (over episodes and cells, as ``eval.metrics.tracking_nrmse``
but pooled), its sum over the first ``OPENING`` scored steps and over the rest, and the first action's size and
saturation. ``render_opening`` compares each controller with the oracle on the same episodes: the share of its
excess squared error that lies in the opening steps, and its RMS error after them.

``Handover(first, then)`` is a counterfactual controller for that split: its first ``calls`` actions of an
episode are ``first``'s and every later one is ``then``'s. With ``then`` the oracle it answers "what NRMSE would
this plant-blind opening leave if the controller knew the plant from its next call on?": the part of the ratio
that the first action alone costs, since at that call a controller has seen only the free response (the
runner's ``a_0 = 0``), which shows no cell's input gain.
"""

from __future__ import annotations

import numpy as np

from .baselines import _out
from .results_large import NRMSE_TARGET

__all__ = ["GAIN_BLIND", "OPENING", "GainBlind", "Handover", "Proportional", "error_profile", "render_opening"]

OPENING = 3
"""Scored steps that count as the opening (``s_2, s_3, s_4``: the first three a controller's actions move)."""

HANDED = "-then-oracle"
"""Name suffix of the ``Handover(first, oracle)`` rows of ``scripts/opening_profile.py --handover``."""

GAIN_BLIND = "gain-blind"
"""Name of the ``GainBlind`` controller; ``GAIN_BLIND + HANDED`` is its opening followed by the oracle."""

SCORED_FROM = 2
"""First scored output, as the closed-loop runner scores (``s_2``: ``a_0`` is the runner's shared probe)."""


class Handover:
    """The first ``calls`` actions of each episode from ``first``, every later one from ``then``.

    Both are reset with the episode; each is bound to the plant (``for_plant``) and observes the state
    (``observe``) where it asks to, so an oracle ``then`` knows the plant from its first own call on. ``first`` is
    called only on the steps it acts on (its history channels hold the runner's real ``a_{t-1}, s_{t-1}``).
    """

    def __init__(self, first, then, calls: int = 1, name: str | None = None):
        if calls < 1:
            raise ValueError(f"calls must be >= 1, got {calls}")
        self.first, self.then, self.calls = first, then, int(calls)
        self.name = name or f"{getattr(first, 'name', 'first')}-then-{getattr(then, 'name', 'then')}"
        self.needs_state = any(bool(getattr(c, "needs_state", False)) for c in (first, then))
        self._k = 0

    def _binds(self) -> bool:
        return any(callable(getattr(c, "for_plant", None)) for c in (self.first, self.then))

    def __getattr__(self, key):
        if key == "for_plant" and self._binds():
            def bind(plant):
                b = lambda c: c.for_plant(plant) if callable(getattr(c, "for_plant", None)) else c  # noqa: E731
                return Handover(b(self.first), b(self.then), self.calls, self.name)
            return bind
        raise AttributeError(key)

    def reset(self, batch: int) -> None:
        self._k = 0
        for c in (self.first, self.then):
            if callable(getattr(c, "reset", None)):
                c.reset(batch)

    def observe(self, x) -> None:
        for c in (self.first, self.then):
            if getattr(c, "needs_state", False):
                c.observe(x)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        self._k += 1
        ctl = self.first if self._k <= self.calls else self.then
        return ctl.act(s_prev, a_prev, s, setpoint)


class Proportional:
    """``a = k (sp_{t+1} - s_t)``: the plant-blind proportional action (a ``Handover`` opening to scan ``k`` over)."""

    def __init__(self, k: float):
        self.k = float(k)
        self.name = f"p{self.k:g}"

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        return (self.k * (np.asarray(setpoint, np.float64) - np.asarray(s, np.float64))).astype(np.float32)


class GainBlind:
    """The one-step inverse of a controller that knows everything about the plant but its cells' gains.

    On ``first-order`` and ``gain`` cells (one state each, ``s_{t+1} = α x + c b (a + w)`` with ``w = (W y)`` the
    coupling) the free response that a controller has seen at its first call (the runner's ``a_0 = 0``) shows
    each cell's pole, its state and its neighbours' outputs, but nothing of its input gain ``c b = g (1 - α)``.
    With ``g`` unknown and drawn from the family's prior, the action that minimises the expected squared error of
    ``s_{t+1}`` is the oracle's with ``c b`` replaced by ``κ (1 - α)``, ``κ = E[g²] / E[g]``
    (``a = (sp - α x) / (κ (1 - α)) - w``, then clipped to [-1, 1], which is still the minimiser of a convex
    error in one variable). As the opening of ``Handover(GainBlind(), oracle)`` it prices the first action of
    a controller that lacks only what the free response cannot show: no controller that reads the plant only
    through its outputs has a smaller expected squared error at ``s_2`` (a bound on that error, not on the
    per-episode NRMSE statistic the protocol reports).

    Parameters
    ----------
    gain_range : (float, float)
        The prior ``g ~ U(lo, hi)`` of each cell's DC gain (``datagen.cells.GAIN_RANGE`` for the ``first-order``
        family, whose gains are independent per cell).
    """

    name = GAIN_BLIND
    needs_state = True

    def __init__(self, gain_range: tuple[float, float] | None = None, plant=None):
        from datagen.cells import GAIN_RANGE

        lo, hi = (float(v) for v in (GAIN_RANGE if gain_range is None else gain_range))
        if not 0 < lo <= hi:
            raise ValueError(f"gain_range must satisfy 0 < lo <= hi, got {(lo, hi)}")
        self.gain_range = (lo, hi)
        # E[g²] / E[g] of U(lo, hi); lo == hi: the gain itself
        self.kappa = (lo * lo + lo * hi + hi * hi) / 3.0 / ((lo + hi) / 2.0)
        self.plant, self._x = plant, None
        if plant is not None:
            if plant.topology == "mimo" or plant.block != 1 or plant.cell_A.shape[1:] != (1, 1):
                raise ValueError("GainBlind needs a grid of one-state cells (first-order or gain families, block 1)")
            self._alpha = plant.cell_A[:, 0, 0]
            self._c = plant.cell_C[:, 0, 0]
            self._cb_hat = self.kappa * (1.0 - self._alpha)

    def for_plant(self, plant) -> "GainBlind":
        return GainBlind(self.gain_range, plant)

    def reset(self, batch: int) -> None:
        self._x = None

    def observe(self, x) -> None:
        self._x = np.asarray(x, dtype=np.float64)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        if self.plant is None or self._x is None:
            raise ValueError("GainBlind needs for_plant(plant) and observe(x) before act")
        x = self._x.reshape(self._x.shape[0], -1)
        w = np.asarray(self.plant.W @ (self._c * x).T).T           # coupling input from the outputs y = c x
        sp = np.asarray(setpoint, dtype=np.float64).reshape(x.shape)
        return _out((sp - self._c * self._alpha * x) / self._cb_hat - w, np.shape(s))  # float32, clipped


def error_profile(result, plants) -> dict:
    """Per-step RMS error of a ``run_closed_loop(..., keep_traces=True)`` result on ``plants`` (in its order).

    Returns
    -------
    dict with ``per_step`` (RMS normalised error of ``s_2 ... s_T``), ``sse_opening`` and ``sse_rest`` (sums of
    the squared per-step RMS over the first ``OPENING`` scored steps and the rest), ``pooled_nrmse``
    (``sqrt`` of their mean over steps), ``median_nrmse`` (the runner's, per-episode), ``first_action_mean_abs``
    (mean ``|a_1|``), ``first_action_saturated`` (share of cells with ``|a_1| >= 0.99``), and of the error after
    the opening (from ``s_{2 + OPENING}``): ``rest_lag1``, its lag-1 autocorrelation about 0 pooled over episodes
    and cells (-1: a period-2 oscillation, 0: white, +1: a slow drift or a constant offset; NaN where the error
    is 0), and ``rest_static_share``, the share of its squared error that is each episode's and cell's time mean
    (a constant offset that integral action would remove); ``band_out_per_step``, the share of cell-steps outside
    the band of eq. 8 per scored step (where the band reward scores 0.1, ``eval.metrics.band_reward``).
    """
    from datagen.metrics import band_tolerance, in_band
    from datagen.setpoints import reachable_range

    tr = result.traces
    if tr is None:
        raise ValueError("error_profile needs a closed-loop result run with keep_traces=True")
    if getattr(result, "band_after", None) is not None:
        raise ValueError("error_profile reads one plant's reach; a run with a plant switch has two")
    s, sp, a = (np.asarray(tr[k], dtype=np.float64) for k in ("s", "sp", "a"))
    E = s.shape[0] // len(plants)
    reach = np.concatenate([np.broadcast_to(reachable_range(p), (E,) + s.shape[2:]) for p in plants])[:, None]
    e = (s[:, SCORED_FROM:] - sp[:, SCORED_FROM:]) / (2.0 * reach)
    per_step = np.sqrt((e ** 2).mean(axis=(0, 2, 3)))
    sq = per_step ** 2
    late = e[:, OPENING:]
    x, y = late[:, :-1], late[:, 1:]
    den = float(np.sqrt((x ** 2).sum() * (y ** 2).sum()))
    total = float((late ** 2).sum())
    return {
        "per_step": [float(x) for x in per_step],
        "sse_opening": float(sq[:OPENING].sum()),
        "sse_rest": float(sq[OPENING:].sum()),
        "pooled_nrmse": float(np.sqrt(sq.mean())),
        "median_nrmse": float(result.median_nrmse),
        "first_action_mean_abs": float(np.abs(a[:, 1]).mean()),
        "first_action_saturated": float((np.abs(a[:, 1]) >= 0.99).mean()),
        "rest_lag1": float((x * y).sum() / den) if den > 0 else float("nan"),
        "rest_static_share": float((late.mean(axis=1) ** 2).sum() * late.shape[1] / total) if total > 0 else float("nan"),
        "band_out_per_step": [float(x) for x in
                              (~in_band(s[:, SCORED_FROM:], sp[:, SCORED_FROM:], band_tolerance(reach))).mean(axis=(0, 2, 3))],
    }


def _excess_opening(c: dict, o: dict) -> float:
    """Share of ``c``'s squared error beyond the oracle's ``o`` that lies in the opening steps (NaN if none)."""
    total = (c["sse_opening"] + c["sse_rest"]) - (o["sse_opening"] + o["sse_rest"])
    return (c["sse_opening"] - o["sse_opening"]) / total if total > 0 else float("nan")


def _band_lines(rows: dict) -> list[str]:
    """Per controller row, not a handover, of a profile that recorded ``band_out_per_step``: its share of cell-steps
    out of the band against the oracle's and, where it is out more often, the share of that net excess at the first
    scored step, where a controller has seen only the free response (above 100% where later steps are out less
    often than the oracle's)."""
    o = rows["oracle"].get("band_out_per_step")
    if o is None:
        return []
    out = []
    for name, c in rows.items():
        b = c.get("band_out_per_step")
        if name == "oracle" or b is None or name.endswith(HANDED):
            continue
        extra = [x - y for x, y in zip(b, o)]
        total = sum(extra)
        if total <= 0:
            out.append(f"- `{name}`: out of the band in no more scored cell-steps than the oracle "
                       f"({np.mean(b):.4%} against {np.mean(o):.4%}).")
            continue
        out.append(f"- `{name}`: out of the band (band reward 0.1) in {np.mean(b):.4%} of scored cell-steps against the "
                   f"oracle's {np.mean(o):.4%}; {extra[0] / total:.0%} of that net excess lies at s_2, the output of "
                   "its first action.")
    return out


def _near(x: float) -> str:
    """``x`` to two places, or to three where two would not show which side of the NRMSE target it lies."""
    return f"{x:.3f}" if abs(x - NRMSE_TARGET) < 0.005 else f"{x:.2f}"


def _rest_shape(c: dict, n: int) -> str:
    """A sentence on the shape of a row's error after the opening, for profiles that recorded it."""
    lag, static = c.get("rest_lag1"), c.get("rest_static_share")
    if lag is None or static is None or np.isnan(lag):
        return ""
    shape = ("alternates in sign from step to step (a period-2 oscillation)" if lag <= -0.3 else
             "drifts or holds an offset" if lag >= 0.3 else "is close to white")
    return (f" From s_{2 + n} on its error {shape}: lag-1 autocorrelation {lag:+.2f}, and {static:.0%} of its "
            "squared error there is a constant offset per episode and cell.")


def render_opening(doc: dict) -> str:
    """Markdown of one ``scripts/opening_profile.py`` JSON: a row per controller, the oracle first, and a reading."""
    rows = doc["rows"]
    o = rows["oracle"]
    n = doc["opening_steps"]
    head = (f"| controller | median NRMSE (× oracle) | RMS error s_2 | s_3 | s_4 | RMS error from s_{2 + n} | "
            f"excess squared error in s_2–s_{1 + n} | mean abs(a_1) | a_1 saturated |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    rest = {k: float(np.sqrt(np.mean(np.square(c["per_step"][n:])))) for k, c in rows.items()}
    excess = {k: _excess_opening(c, o) for k, c in rows.items() if k != "oracle"}
    for name, c in rows.items():
        ps = c["per_step"]
        share = excess.get(name, float("nan"))
        lines.append(f"| `{name}` | {c['median_nrmse']:.4f} ({c['median_nrmse'] / o['median_nrmse']:.2f}) | "
                     + " | ".join(f"{x:.4f}" for x in ps[:3]) + f" | {rest[name]:.4f} | "
                     + ("–" if np.isnan(share) else f"{share:.0%}")
                     + f" | {c['first_action_mean_abs']:.2f} | {c['first_action_saturated']:.0%} |")
    cfg = doc["config"]
    lines += ["", f"{cfg['topology']} `{cfg['family']}`, N = {cfg['N']}, `{cfg['scenario']}` scenario, "
                  f"{doc['split']} split (plant seed {doc['plant_seed']}, episode seed {doc['episode_seed']}), "
                  f"{cfg['plants']} plants × {cfg['episodes']} episodes, T = {cfg['T']}; "
                  f"{', '.join(f'`{k}`: {v}' for k, v in doc['models'].items())}. RMS errors are of "
                  "(s − sp) / (2 · reach) over episodes and cells per scored step; \"excess\" is the squared error "
                  "beyond the oracle's on the same episodes. A diagnosis on the validation split, not a result."]
    handed = {k: rows[k]["median_nrmse"] / o["median_nrmse"] for k in rows if k.endswith(HANDED)}
    blind = handed.pop(GAIN_BLIND + HANDED, None)  # not plant-blind: its own line below
    for name, share in excess.items():
        if name in handed or name == GAIN_BLIND + HANDED:
            continue
        c = rows[name]
        lines.append(f"- `{name}`: NRMSE {c['median_nrmse'] / o['median_nrmse']:.2f}× the oracle's; "
                     + (f"{share:.0%} of its squared error beyond the oracle's lies in the first {n} scored steps, "
                        if not np.isnan(share) else "no squared error beyond the oracle's; ")
                     + f"and from s_{2 + n} on its RMS error is {rest[name]:.4f} against the oracle's {rest['oracle']:.4f}; "
                     f"its first action is saturated in {c['first_action_saturated']:.0%} of cells "
                     f"(the oracle's in {o['first_action_saturated']:.0%})." + _rest_shape(c, n))
    lines += _band_lines(rows)
    if handed:
        order = sorted(handed, key=handed.get)
        lines.append(f"- With the plant known from the second call on (`<x>{HANDED}`: x's first action, then the "
                     f"oracle's; `p<k>`: the action k (sp − s)), NRMSE "
                     + ", ".join(f"`{k}` {handed[k]:.2f}×" for k in order)
                     + f" the oracle's: the lowest, {_near(handed[order[0]])}×, is what the best of these plant-blind "
                       "first actions costs with nothing else missing: "
                     + ("above" if handed[order[0]] > NRMSE_TARGET else "within")
                     + f" issue 12's {NRMSE_TARGET:g}× NRMSE target.")
    if blind is not None:
        lines.append(f"- `{GAIN_BLIND}{HANDED}` (`eval.opening.GainBlind`: a first action that knows the plant, "
                     "its state and the coupling, all but each cell's gain, which the free response before it does "
                     "not show, and minimises the expected squared error of s_2 over the family's gain prior; then "
                     f"the oracle's): NRMSE {_near(blind)}× the oracle's, "
                     + ("above" if blind > NRMSE_TARGET else "within")
                     + f" the {NRMSE_TARGET:g}× target. No controller that reads the plant only through its outputs "
                       "makes a smaller expected squared error at s_2 (a bound on that error; the NRMSE is a median "
                       "over episodes of each episode's RMS error, which it bounds only approximately).")
    return "\n".join(lines) + "\n"
