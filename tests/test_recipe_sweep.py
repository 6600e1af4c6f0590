"""The recipe-sweep table (eval.recipe_sweep): one row per validation study, its change from the first, its ratios."""

import copy

import pytest

from datagen.errors import InputError
from eval.recipe_sweep import render_recipe_sweep


def _study(name, ratio, **cfg):
    proto = dict(split="validation", n_plants=4, episodes=8, T=50, plant_seed=1, episode_seed=1,
                 training_seeds=[0], scenarios=["zero", "fast"])
    cell = lambda r: {"ratio_to_oracle": r, "ratio_ci": [r - 0.01, r + 0.01], "median_band_reward": r}
    base = dict(name=name, topology="independent", family="gain", N=8, train_steps=600, prediction="epsilon")
    return {"kind": "study", "protocol": proto, "config": dict(base, **cfg),
            "models": [{"train_cpu_seconds": 70.0}],
            "cells": {s: {"pid": cell(1.0), "oracle": cell(1.0), name: cell(ratio[i])}
                      for i, s in enumerate(proto["scenarios"])}}


def test_each_study_is_a_row_named_by_its_change_from_the_first():
    docs = {"a_validation.json": _study("eps", (0.91, 0.5)),
            "b_validation.json": _study("v", (0.996, 0.74), prediction="v_prediction", train_steps=1500)}
    text = render_recipe_sweep(docs)
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[0].startswith("| recipe (change from the first row) | zero | fast | mean | train CPU-s |")
    assert rows[1] == "| base | 0.91 [0.90, 0.92] | 0.50 [0.49, 0.51] | 0.705 | 70 |"
    assert rows[2].startswith("| **train_steps 1500, prediction v_prediction (chosen)** | 1.00 [0.99, 1.01] | 0.74")
    assert "VALIDATION split" in text and "pid zero 1.00, fast 1.00" in text


def test_a_test_split_or_other_episodes_are_refused():
    a = _study("eps", (0.9, 0.5))
    b = copy.deepcopy(a)
    b["protocol"]["split"] = "test"
    with pytest.raises(InputError, match="VALIDATION studies only"):
        render_recipe_sweep({"a": a, "b": b})
    c = copy.deepcopy(a)
    c["protocol"]["episodes"] = 16
    with pytest.raises(InputError, match="episodes 16 differs"):
        render_recipe_sweep({"a": a, "c": c})


def test_a_study_of_a_model_another_row_trained_is_named_by_its_whole_recipe():
    """A ``--model`` study of the model a row of the sweep trained reads its training fields from that row (not
    the study defaults in its own config); one of a model from elsewhere is named by its column and sampling."""
    a = _study("cell", (0.9, 0.5), preset="cell", train_steps=2000, prediction="v_prediction")
    a["models"][0]["run_dir"] = "runs/m"
    b = _study("cell-init0", (0.95, 0.6), models=["runs/m"], init_noise=0.0)  # config: tiny/600/epsilon defaults
    c = _study("other-k5", (0.8, 0.4), models=["runs/elsewhere"], samples=5)
    rows = [ln for ln in render_recipe_sweep({"a": a, "b": b, "c": c}).splitlines() if ln.startswith("| ")]
    assert rows[2].startswith("| **init_noise 0.0 (chosen)** |")
    assert rows[3].startswith("| `other-k5`, samples 5 |")


def test_one_setpoint_lead_is_chosen_over_topologies_and_the_per_topology_pick_is_named():
    from eval.recipe_sweep import render_lead_validation

    fast = {"independent": {0.0: 0.97, 0.5: 1.06, 1.0: 1.09}, "diffusion": {0.0: 0.98, 0.5: 1.01, 1.0: 0.70}}
    docs = {f"{t}_{lead}_validation.json": _study(f"{t}-{lead}", (1.0, r), topology=t, setpoint_lead=lead)
            for t, by in fast.items() for lead, r in by.items()}
    text = render_lead_validation(docs)
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[2] == "| **0.5 (chosen)** | 1.060 | 1.0300 | 1.010 | 1.0050 | 1.0175 |"
    assert "0.5, the highest mean over the topologies (1.0175)" in text
    assert "1 (independent), 0.5 (diffusion)" in text and "PID in `fast` on the same episodes: independent 1.000" in text
    del docs["diffusion_1.0_validation.json"]
    with pytest.raises(InputError, match="every topology needs a study for every lead"):
        render_lead_validation(docs)


def test_the_nrmse_sweep_chooses_the_lowest_largest_nrmse_among_rows_not_below_the_first_in_band():
    """``render_nrmse_sweep``: a row lower in mean band ratio than the first is never chosen, however low its
    NRMSE; among the others the lowest largest NRMSE ratio wins, and the chosen row's misses of 1.1x are named."""
    from eval.recipe_sweep import render_nrmse_sweep

    def with_nrmse(doc, q):
        name = doc["config"]["name"]
        for s, v in zip(doc["cells"], q):
            doc["cells"][s][name]["nrmse_ratio"] = v
        return doc

    docs = {"base": with_nrmse(_study("b", (0.99, 0.98)), (1.6, 1.0)),
            "worse-band": with_nrmse(_study("w", (0.99, 0.96), samples=5), (1.05, 1.0)),
            "k": with_nrmse(_study("k", (0.99, 0.99), init_noise=0.0), (1.3, 1.01)),
            "h": with_nrmse(_study("h", (0.995, 0.98), history=4), (1.4, 1.0))}
    text = render_nrmse_sweep(docs)
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[1] == "| base | 0.9900 / 1.600 | 0.9800 / 1.000 | 0.9850 | 1.600 | 70 |"
    assert rows[2].startswith("| samples 5 |")  # the lowest NRMSE, but below the first row in band
    assert rows[3].startswith("| **init_noise 0.0 (chosen)** |")
    assert "within issue 12's 1.1x in 1 of 2 scenarios; above it in zero 1.300." in text
    assert ("Rows below the first in largest NRMSE ratio: `samples 5`; `init_noise 0.0`; `history 4`. Rows at or "
            "above its mean band ratio: `init_noise 0.0`; `history 4`. Chosen: `init_noise 0.0`.") in text
    del docs["base"]["cells"]["fast"]["b"]
    with pytest.raises(InputError, match="lacks a scenario"):
        render_nrmse_sweep(docs)


def test_the_pid_sweep_counts_scenarios_at_or_above_pid_among_rows_that_meet_both_targets():
    """``render_pid_sweep``: a row that misses the ratio or NRMSE target is never chosen, however often it beats
    PID; among the others the most scenarios with paired DDPM / PID >= 1 (to 4 decimals) wins, whatever the mean
    band; equal counts go to the higher mean band, then to the earlier row."""
    from eval.recipe_sweep import render_pid_sweep

    def with_pid(doc, vs, q=(1.0, 1.0)):
        name = doc["config"]["name"]
        for s, v, n in zip(doc["cells"], vs, q):
            doc["cells"][s][name].update(vs_pid={"ratio": v, "ratio_ci": [v - 0.001, v + 0.001]}, nrmse_ratio=n)
        return doc

    def chosen(docs):
        return [ln for ln in render_pid_sweep(docs).splitlines() if "(chosen)**" in ln]

    docs = {"base": with_pid(_study("b", (1.0, 1.07)), (0.9998, 0.994)),
            "bad-nrmse": with_pid(_study("n", (1.0, 1.10), setpoint_lead=1.0), (1.001, 1.01), (1.0, 1.2)),
            "one": with_pid(_study("i", (1.0, 1.09), init_noise=0.0), (1.0, 0.995)),  # higher mean, one scenario
            "two": with_pid(_study("l", (1.0, 1.08), init_noise=0.0, setpoint_lead=0.75), (0.99996, 1.002))}
    text = render_pid_sweep(docs)
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[1] == "| base | 1.0000 / 0.9998 | 1.0700 / 0.9940 | yes | 0 of 2 | 1.0350 |"
    assert rows[2].endswith("| no | 2 of 2 | 1.0500 |")  # beats PID twice, misses the NRMSE target
    # 0.99996 counts as at least 1 to 4 decimals, so two scenarios beat one despite the lower mean band
    assert rows[4].startswith("| **init_noise 0.0, setpoint_lead 0.75 (chosen)** | 1.0000 / 1.0000 |")
    assert "at least 1 in 2 of 2 scenarios." in text and "to 4 decimals, as shown" in text
    docs["two"]["cells"]["zero"]["l"]["vs_pid"]["ratio"] = 0.99994  # now one scenario: a tie, the higher mean wins
    assert chosen(docs)[0].startswith("| **init_noise 0.0 (chosen)** |")
    docs["one"]["cells"]["fast"]["i"]["ratio_to_oracle"] = 1.08  # the same count and mean: the earlier row wins
    assert chosen(docs)[0].startswith("| **init_noise 0.0 (chosen)** |")
    docs["one"]["cells"]["zero"]["i"]["vs_pid"]["ratio"] = float("nan")  # unmeasured: below PID, named so
    assert ("Chosen: `init_noise 0.0, setpoint_lead 0.75`. Its paired DDPM / PID point estimate is at least 1 in 1 of "
            "2 scenarios; below it in zero.") in render_pid_sweep(docs)
    for key, d in docs.items():  # no row meets the ratio target
        d["cells"]["fast"][d["config"]["name"]]["ratio_to_oracle"] = 0.94
    assert not chosen(docs) and "No row meets the ratio and NRMSE targets" in render_pid_sweep(docs)
    del docs["base"]["cells"]["fast"]["b"]["vs_pid"]
    with pytest.raises(InputError, match="paired ratio to PID"):
        render_pid_sweep(docs)


def test_the_target_sweep_counts_scenarios_meeting_all_three_targets():
    """``render_target_sweep``: a scenario counts where the band ratio reaches the floor, the NRMSE ratio (to 3
    decimals) is at most 1.1 and the paired DDPM / PID interval is not wholly below 1; the most such scenarios
    wins, then the higher mean band ratio, then the earlier row."""
    from eval.recipe_sweep import render_target_sweep

    def with_pid(doc, q, hi=(1.01, 1.01)):
        name = doc["config"]["name"]
        for s, n, h in zip(doc["cells"], q, hi):
            doc["cells"][s][name].update(vs_pid={"ratio": h - 0.01, "ratio_ci": [h - 0.02, h]}, nrmse_ratio=n)
        return doc

    def chosen(docs):
        return [ln for ln in render_target_sweep(docs).splitlines() if "(chosen)**" in ln]

    docs = {"base": with_pid(_study("b", (1.0, 1.0)), (1.3, 1.0)),          # NRMSE misses zero: 1 of 2
            "pid": with_pid(_study("p", (1.0, 1.0), init_noise=0.0), (1.0, 1.0), (0.999, 1.01)),  # below PID: 1
            "both": with_pid(_study("a", (0.99, 0.98), still_approach=0.7), (1.1004, 1.05))}      # 2 of 2
    text = render_target_sweep(docs)
    rows = [ln for ln in text.splitlines() if ln.startswith("| ") and "---" not in ln]
    assert rows[1] == "| base | 1.0000 / 1.300 / 1.0000 * | 1.0000 / 1.000 / 1.0000 | 1 of 2 | 1.0000 |"
    assert rows[2].startswith("| init_noise 0.0 | 1.0000 / 1.000 / 0.9890 * |")
    # 1.1004 is 1.1 to 3 decimals; two scenarios beat one despite the lower mean band
    assert rows[3].startswith("| **still_approach 0.7 (chosen)** |") and rows[3].endswith("| 2 of 2 | 0.9850 |")
    assert "Chosen: `still_approach 0.7`. It meets all three targets in 2 of 2 scenarios." in text
    docs["both"]["cells"]["fast"]["a"]["ratio_to_oracle"] = 0.94  # under the floor: 1 of 2, a three-way tie
    assert chosen(docs)[0].startswith("| **base (chosen)** |") and "So the first row stays." in render_target_sweep(docs)
    docs["pid"]["cells"]["zero"]["p"]["ratio_to_oracle"] = 1.01  # the same count, a higher mean band
    assert chosen(docs)[0].startswith("| **init_noise 0.0 (chosen)** |")
    docs["base"]["cells"]["zero"]["b"]["vs_pid"]["ratio_ci"] = [float("nan")] * 2  # unmeasured: below PID
    docs["base"]["cells"]["zero"]["b"]["nrmse_ratio"] = 1.0
    assert chosen(docs)[0].startswith("| **init_noise 0.0 (chosen)** |")
    del docs["base"]["cells"]["fast"]["b"]["vs_pid"]
    with pytest.raises(InputError, match="paired ratio to PID"):
        render_target_sweep(docs)


def test_the_target_sweep_counts_its_boundaries_as_met_rounds_the_mean_and_names_the_narrowest_pass():
    """An upper end of exactly 1 and a band ratio exactly at the floor count as met; the mean band ratio is read
    to 4 decimals (a lead in the fifth decimal loses to the earlier row); a NaN band ratio is a miss that never
    wins a tie; the chosen row's narrowest pass is named; a validation2 study is read and any other split refused."""
    from eval.recipe_sweep import render_target_sweep

    def sweep_doc(name, ratio, hi, **cfg):
        doc = _study(name, ratio, **cfg)
        doc["protocol"].update(split="validation2", plant_seed=3, episode_seed=3)
        for s, h in zip(doc["cells"], hi):
            doc["cells"][s][name].update(vs_pid={"ratio": h, "ratio_ci": [h - 0.01, h]}, nrmse_ratio=1.0)
        return doc

    def chosen(docs):
        return [ln.split(" |")[0] for ln in render_target_sweep(docs).splitlines() if "(chosen)**" in ln]

    docs = {"base": sweep_doc("b", (1.0, 0.94), (1.0, 1.0)),                       # fast under the floor: 1 of 2
            "edge": sweep_doc("e", (0.95, 0.95), (1.0, 1.0), init_noise=0.0)}      # both exactly at a boundary: 2
    text = render_target_sweep(docs)
    assert chosen(docs) == ["| **init_noise 0.0 (chosen)**"] and "in 2 of 2 scenarios" in text
    assert "Its narrowest pass: fast, band ratio 0.950000 against 0.95 (a margin of 0.0e+00)." in text
    docs["edge"]["cells"]["zero"]["e"]["ratio_to_oracle"] = float("nan")  # a miss: 1 of 2 each, NaN never wins
    assert chosen(docs) == ["| **base (chosen)**"]
    docs["edge"]["cells"]["zero"]["e"]["ratio_to_oracle"] = 1.05
    docs["edge"]["cells"]["fast"]["e"]["ratio_to_oracle"] = 0.94
    docs["base"]["cells"]["zero"]["b"]["ratio_to_oracle"] = 1.10004  # means 1.02002 and 0.99500: 1 of 2 each
    docs["edge"]["cells"]["zero"]["e"]["ratio_to_oracle"] = 1.10006  # means 1.02003 against 1.02002
    assert chosen(docs) == ["| **base (chosen)**"]  # equal to 4 decimals: the earlier row
    docs["edge"]["protocol"]["split"] = docs["base"]["protocol"]["split"] = "validation4"
    assert chosen(docs) == ["| **base (chosen)**"]  # validation4 is a split too
    docs["edge"]["protocol"]["split"] = docs["base"]["protocol"]["split"] = "validation9"
    with pytest.raises(InputError, match="VALIDATION studies only"):
        render_target_sweep(docs)


def test_a_chosen_given_model_is_named_once_in_code():
    """A row of given models (``--model``) is labelled by its column name in code; the closing sentence names it
    as the table does, without doubling the backticks."""
    from eval.recipe_sweep import render_target_sweep

    docs = {}
    for key, name, models, ratio, cfg in (("base", "b", ["runs/m0"], 1.0, {}),
                                          ("nbr", "ddpm-nbr", ["runs/m1"], 1.01, {"still_approach": 0.85})):
        doc = _study(name, (ratio, ratio), models=models, **cfg)
        for s in doc["cells"]:
            doc["cells"][s][name].update(vs_pid={"ratio": 1.0, "ratio_ci": [0.99, 1.0]}, nrmse_ratio=1.0)
        docs[key] = doc
    text = render_target_sweep(docs)
    assert "| **`ddpm-nbr`, still_approach 0.85 (chosen)** |" in text
    assert "Chosen: `ddpm-nbr`, still_approach 0.85. It meets" in text and "``" not in text
