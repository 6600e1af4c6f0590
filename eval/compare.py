"""Every controller in every scenario on the same episodes, with ratios to the oracle (DESIGN §6):
``compare`` runs ``eval.closedloop.run_closed_loop`` per controller and scenario, ``Comparison`` holds the
results.

    from eval.compare import compare
    cmp = compare({"zero": ZeroController(), "pid": PIDController()}, plants, ClosedLoopConfig())
    cmp.median("constant", "pid"), cmp.ratio("constant", "pid"), cmp.to_dict()
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from .closedloop import ClosedLoopConfig, ClosedLoopResult, _as_plant_list, run_closed_loop

__all__ = ["Comparison", "compare"]


@dataclass(frozen=True)
class Comparison:
    """Every controller in every scenario on the same episodes; ``results[scenario][controller]``."""

    results: Mapping[str, Mapping[str, ClosedLoopResult]]
    oracle: str
    """Key of the oracle among the controllers (the ratios' denominator)."""
    config: ClosedLoopConfig

    @property
    def scenarios(self) -> list[str]:
        return list(self.results)

    @property
    def controllers(self) -> list[str]:
        return list(next(iter(self.results.values())))

    def median(self, scenario: str, controller: str) -> float:
        return self.results[scenario][controller].median_band_reward

    def ratio(self, scenario: str, controller: str) -> float:
        """Median band reward of ``controller`` over the oracle's median on the same episodes."""
        ref = self.median(scenario, self.oracle)
        return self.median(scenario, controller) / ref if ref > 0 else float("nan")

    def recovery_ratio(self, scenario: str, controller: str) -> float:
        """Median recovery time after a switch over the oracle's (> 1: slower); inf if it never recovers."""
        c = self.results[scenario][controller].median_recovery
        ref = self.results[scenario][self.oracle].median_recovery
        if c is None or ref is None or not np.isfinite(ref) or ref <= 0:
            return float("nan")
        return c / ref

    def band_after_ratio(self, scenario: str, controller: str) -> float:
        """Median band reward on the changed cells after a switch, over the oracle's."""
        c = self.results[scenario][controller].median_band_after
        ref = self.results[scenario][self.oracle].median_band_after
        return c / ref if c is not None and ref else float("nan")

    def rewards(self) -> dict:
        """``{scenario: {controller: [per-episode band reward]}}`` (for box plots)."""
        return {s: {c: [float(v) for v in r.band] for c, r in by.items()} for s, by in self.results.items()}

    def to_dict(self) -> dict:
        """``{scenario: {controller: {median_band_reward, ratio_to_oracle, median_nrmse, …}}}`` (JSON-ready)."""
        out = {}
        for s, by in self.results.items():
            out[s] = {}
            for c, r in by.items():
                d = r.to_dict()
                d["ratio_to_oracle"] = self.ratio(s, c)
                if r.recovery is not None:
                    rr = self.recovery_ratio(s, c)
                    d["recovery_ratio_to_oracle"] = rr if np.isfinite(rr) else None
                    d["band_after_ratio_to_oracle"] = self.band_after_ratio(s, c)
                out[s][c] = d
        return out


def compare(
    controllers: Mapping[str, object],
    plants,
    config: ClosedLoopConfig | None = None,
    *,
    oracle: str = "oracle",
    progress: Callable[[str], None] | None = None,
) -> Comparison:
    """Run every controller in every scenario of ``config`` on the same plants and episodes.

    Parameters
    ----------
    controllers : mapping name -> controller
        Baselines, ``DiffusionController``s, anything with ``act``. When ``oracle`` is not among them the
        one-step oracle (``eval.baselines.OracleController``) is added under that name, last.
    plants : Plant or sequence of Plant
    config : ClosedLoopConfig
    oracle : str
        Name of the oracle entry, the denominator of every ratio.
    progress : callable, optional
        Called with a one-line message after each run (e.g. ``print``).

    Returns
    -------
    Comparison
    """
    from .baselines import OracleController

    cfg = config or ClosedLoopConfig()
    ctls = dict(controllers)
    if oracle not in ctls:
        ctls[oracle] = OracleController()
    plant_list = _as_plant_list(plants)
    results: dict[str, dict[str, ClosedLoopResult]] = {}
    for scenario in cfg.scenarios:
        results[scenario] = {}
        for cname, ctl in ctls.items():
            r = run_closed_loop(ctl, plant_list, scenario, cfg.episodes, cfg.T, cfg.seed,
                                keep_traces=cfg.keep_traces, state_block=cfg.state_block, name=cname,
                                **cfg.switch_kwargs())
            results[scenario][cname] = r
            if progress:
                progress(f"{scenario:9s} {cname:12s} median band {r.median_band_reward:.3f} "
                         f"nrmse {r.median_nrmse:.3f} ({r.seconds:.1f} s)")
    return Comparison(results=results, oracle=oracle, config=cfg)

