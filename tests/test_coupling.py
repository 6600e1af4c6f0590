"""eval.coupling: the action-gap recorder plays the learned action and measures its distance to the oracle's."""

import numpy as np

from eval.baselines import OracleController, SetpointLead, ZeroController
from eval.closedloop import heldout_plants, run_closed_loop
from eval.coupling import ActionGap, gap_summary, render_coupling


def test_the_gap_recorder_plays_the_learned_action_and_measures_the_distance_to_the_reference():
    """Closed loop through ``ActionGap(zero, oracle)`` is the zero action's closed loop (the same band reward); the
    gap of the oracle to itself is 0, the zero action's equals the oracle's own RMS action in each class of cells;
    under a lead both controllers see the same target."""
    plants = heldout_plants("diffusion", 4, "gain", n=1, seed=0)
    ref = run_closed_loop(ZeroController(), plants, "fast", 2, 8, 0).median_band_reward
    gap = ActionGap(ZeroController(), OracleController())
    assert run_closed_loop(gap, plants, "fast", 2, 8, 0).median_band_reward == ref
    g = gap_summary(gap.log)
    ora = np.concatenate([o for _, o in gap.log])
    sat = np.abs(ora) >= 0.999
    assert g["cell_steps"] == ora.size == (8 - 1) * 2 * 16 and 0 < g["reference_saturated"] < 1
    assert np.isclose(g["rms_gap_unsaturated"], np.sqrt(np.mean(ora[~sat] ** 2)))
    assert np.isclose(g["rms_gap_saturated"], np.sqrt(np.mean(ora[sat] ** 2)))
    assert g["learned_saturated_where_reference_is"] == 0.0
    same = ActionGap(OracleController(), OracleController())
    run_closed_loop(SetpointLead(same, 0.5), plants, "fast", 2, 8, 0)
    s = gap_summary(same.log)
    assert s["rms_gap_unsaturated"] == 0.0 and s["rms_gap_saturated"] == 0.0


def test_the_coupling_block_says_whether_the_lead_lifts_the_oracle_above_pid():
    row = lambda pid, lead: {"oracle_band": 0.4, "pid": pid, "oracle_lead": {"0.5": lead, "1": 0.7},  # noqa: E731
                             "model": "runs/m", "model_band": 0.98,
                             "action_gap": {"reference_saturated": 0.85, "rms_gap_unsaturated": 0.227,
                                            "rms_gap_saturated": 0.034, "learned_saturated_where_reference_is": 0.955}}
    doc = {"config": {"family": "gain", "N": 32, "scenario": "fast", "split": "validation", "plants": 4,
                      "episodes": 4, "T": 50, "model_lead": 0.625, "init_noise": 0.0},
           "results": {"diffusion": row(1.0286, 1.0574), "independent": row(1.0721, 1.05)}}
    text = render_coupling(doc)
    assert "| diffusion | 1.0286 | 1.0574 | 0.7000 | 0.9800 | 85% | 0.227 | 0.034 | 95.5% |" in text
    assert "diffusion: the oracle with the best of these leads reaches 1.0574 of itself against PID's 1.0286 (above" in text
    assert "independent: the oracle with the best of these leads reaches 1.0500 of itself against PID's 1.0721 (not above" in text
