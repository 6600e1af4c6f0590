"""Why a setpoint lead fails a learned controller on a coupled grid: the lead on the oracle, and the action gap.

A diagnosis for issue 12 (the `diffusion` N = 32 `gain` row below PID in `fast`). Two questions, per topology:

- does a setpoint lead (``eval.baselines.SetpointLead``) help the one-step *oracle* itself? If it does, the lead is
  a sound lever and what fails is the learned controller's inverse of the plant;
- how far is the learned controller's action from the oracle's on the same observation and the same (lead)
  target? ``ActionGap`` runs both on every call and plays the learned one's action, so the closed loop is the
  learned controller's; the gap is split between the cells where the oracle's action is saturated (any action at
  the bound is as good there) and the rest.

    python scripts/coupling_diagnosis.py --out data/results/coupling_gain32.json
    python -m eval render                      # README block ``coupling-gain32`` (``render_coupling``)
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

__all__ = ["ActionGap", "gap_summary", "diagnose", "render_coupling"]

SATURATED = 0.999
"""|a| at or above this (of the bound 1) counts as saturated."""


class ActionGap:
    """Plays ``learned``'s action and records, per call, it and ``reference``'s action on the same inputs.

    Both controllers see the same ``act`` arguments (wrap this in ``SetpointLead`` to give both the same lead
    target); ``for_plant``, ``reset`` and ``observe`` are passed to each that has them. ``log`` collects
    ``(learned action, reference action)`` pairs, flattened.
    """

    needs_state = True
    name = "action-gap"

    def __init__(self, learned, reference, log: list | None = None):
        self.learned, self.reference = learned, reference
        self.log = [] if log is None else log

    def for_plant(self, plant) -> "ActionGap":
        bind = lambda c: c.for_plant(plant) if callable(getattr(c, "for_plant", None)) else c  # noqa: E731
        return ActionGap(bind(self.learned), bind(self.reference), self.log)

    def reset(self, batch: int) -> None:
        for c in (self.learned, self.reference):
            if callable(getattr(c, "reset", None)):
                c.reset(batch)

    def observe(self, x) -> None:
        for c in (self.learned, self.reference):
            if getattr(c, "needs_state", False):
                c.observe(x)

    def act(self, s_prev, a_prev, s, setpoint) -> np.ndarray:
        a = np.asarray(self.learned.act(s_prev, a_prev, s, setpoint))
        ref = np.asarray(self.reference.act(s_prev, a_prev, s, setpoint))
        self.log.append((a.astype(np.float64).ravel(), ref.astype(np.float64).ravel()))
        return a


def gap_summary(log: list) -> dict:
    """RMS of (learned − reference) where the reference is saturated and where it is not, and the shares."""
    a = np.concatenate([x for x, _ in log])
    ref = np.concatenate([y for _, y in log])
    sat = np.abs(ref) >= SATURATED
    rms = lambda m: float(np.sqrt(np.mean((a[m] - ref[m]) ** 2))) if m.any() else float("nan")  # noqa: E731
    return {"cell_steps": int(a.size), "reference_saturated": float(sat.mean()),
            "rms_gap_unsaturated": rms(~sat), "rms_gap_saturated": rms(sat),
            "learned_saturated_where_reference_is": float((np.abs(a[sat]) >= SATURATED).mean()) if sat.any()
            else float("nan")}


def diagnose(models: Mapping[str, str], *, family: str = "gain", N: int = 32, split: str = "validation",
             scenario: str = "fast", plants: int = 4, episodes: int = 4, T: int = 50,
             leads: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0), model_lead: float = 0.625,
             init_noise: float = 0.0) -> dict:
    """Per key of ``models`` (``topology`` or ``topology/label`` -> a trained run folder): band-reward ratios to the oracle of PID and
    of the oracle wrapped in each lead, and the action gap of the model (DDIM-10, one sample, ``init_noise``)
    under ``model_lead``, all on the split's held-out plants and episodes in ``scenario``."""
    from diffusion.regression import load_controller

    from .baselines import OracleController, SetpointLead
    from .closedloop import heldout_plants, run_closed_loop
    from .protocol import SPLITS
    from .study import other_grid
    from .tables import baseline_controllers

    sp = SPLITS[split]
    out: dict[str, Any] = {}
    plants_of: dict[str, list] = {}
    baseline_of: dict[str, dict] = {}  # the oracle, PID and lead rows depend on the topology only
    for key, model in models.items():
        topology = key.split("/")[0]
        if topology not in plants_of:
            plants_of[topology] = heldout_plants(topology, N, family, n=plants, seed=sp.plant_seed)
        hp = plants_of[topology]
        band = lambda c: run_closed_loop(c, hp, scenario, episodes, T, sp.episode_seed).median_band_reward  # noqa: E731
        if topology not in baseline_of:
            oracle = band(OracleController())
            ctls, _ = baseline_controllers(family, topology, N, seed=0)
            baseline_of[topology] = {
                "oracle_band": oracle, "pid": band(ctls["pid"]) / oracle,
                "oracle_lead": {f"{x:g}": band(SetpointLead(OracleController(), x)) / oracle for x in leads}}
        row = dict(baseline_of[topology], oracle_lead=dict(baseline_of[topology]["oracle_lead"]))
        oracle = row["oracle_band"]
        learned = load_controller(model, sampler="ddim", steps=10, samples=1, seed=0, governor=False,
                                  init_noise=init_noise, combine="median", **other_grid(model, N, False))
        gap = ActionGap(learned, OracleController())
        row["model"] = model
        row["model_band"] = band(SetpointLead(gap, model_lead)) / oracle
        row["action_gap"] = gap_summary(gap.log)
        out[key] = row
    return out


def render_coupling(doc: dict) -> str:
    """Markdown of one ``scripts/coupling_diagnosis.py`` JSON: per row, PID's and the lead-wrapped oracle's band
    ratios, and the model's action gap."""
    cfg = doc["config"]
    res = doc["results"]
    leads = list(next(iter(res.values()))["oracle_lead"])
    head = ("| topology / model | PID | " + " | ".join(f"oracle + lead {x}" for x in leads)
            + f" | model + lead {cfg['model_lead']:g} | oracle saturated | RMS action gap, unsaturated cells"
            " | RMS action gap, saturated cells | model saturated where the oracle is |")
    lines = [head, "|---" * (len(leads) + 7) + "|"]
    for topo, r in res.items():
        g = r["action_gap"]
        lines.append(f"| {topo} | {r['pid']:.4f} | " + " | ".join(f"{r['oracle_lead'][x]:.4f}" for x in leads)
                     + f" | {r['model_band']:.4f} | {g['reference_saturated']:.0%} | {g['rms_gap_unsaturated']:.3f}"
                     f" | {g['rms_gap_saturated']:.3f} | {g['learned_saturated_where_reference_is']:.1%} |")
    lines += ["", f"`{cfg['family']}` cells, N = {cfg['N']}, `{cfg['scenario']}`, {cfg['split']} split, "
              f"{cfg['plants']} plants × {cfg['episodes']} episodes, T = {cfg['T']}: band-reward ratios to the one-step "
              f"oracle on the same episodes; the model (each row's: "
              + "; ".join(f"{t} `{r['model']}`" for t, r in res.items())
              + f", DDIM-10, one sample, init-noise {cfg['init_noise']:g}) plays its own action, and the gap is "
              "its action less the oracle's on the same observation and target (action bound 1). A diagnosis on a "
              "validation split, not a result."]
    hi = {t: max(r["oracle_lead"].values()) for t, r in res.items()}  # the oracle rows repeat per topology
    lines += [f"- {t}: the oracle with the best of these leads reaches {hi[t]:.4f} of itself against PID's "
              f"{r['pid']:.4f} ({'above' if hi[t] > r['pid'] else 'not above'} PID); the model with lead "
              f"{cfg['model_lead']:g} reaches {r['model_band']:.4f}." for t, r in res.items()]
    return "\n".join(lines) + "\n"
