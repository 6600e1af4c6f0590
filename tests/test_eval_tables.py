"""The claim tables: values come from the comparisons, markdown and dict agree, shapes are the draft's."""

import json

import numpy as np
import pytest

from eval.baselines import BangBangController, PIDController, ZeroController
from eval.closedloop import ClosedLoopConfig, ClosedLoopResult
from eval.compare import Comparison
from eval.tables import generalisation_table, run_generalisation, tracking_table


def _result(name, scenario, band):
    band = np.asarray(band, dtype=float)
    return ClosedLoopResult(name, scenario, band, 1.0 - band, np.zeros(band.size, int), 10, 0, 0.0, 0.0)


def _comparison(scale=1.0):
    bands = {"zero": [0.1, 0.2, 0.3], "pid": [0.5, 0.6, 0.9], "oracle": [0.8, 0.8, 1.0]}
    res = {sc: {c: _result(c, sc, np.array(b) * (scale if sc == "varying" else 1.0)) for c, b in bands.items()}
           for sc in ("zero", "constant", "varying")}
    return Comparison(res, "oracle", ClosedLoopConfig(episodes=3, T=10))


def test_tracking_table_rows_scenarios_columns_controllers():
    t = tracking_table(_comparison(0.5), meta={"family": "gain"})
    assert t.rows == ("zero", "constant", "varying") and t.columns == ("zero", "pid", "oracle")
    assert t.cells["constant"]["pid"]["median_band_reward"] == 0.6
    assert t.cells["constant"]["pid"]["ratio_to_oracle"] == pytest.approx(0.75)
    assert t.cells["varying"]["zero"]["median_band_reward"] == pytest.approx(0.1)
    md = t.markdown()
    assert "| constant | 0.200 (0.250) | 0.600 (0.750) | 0.800 (1.000) |" in md
    assert "| varying | 0.100 (0.250) | 0.300 (0.750) | 0.400 (1.000) |" in md
    assert "| constant | 0.800 | 0.400 | 0.200 |" in t.markdown("median_nrmse")
    d = json.loads(json.dumps(t.to_dict()))
    assert d["meta"]["family"] == "gain" and d["meta"]["T"] == 10
    assert d["cells"]["zero"]["oracle"]["ratio_to_oracle"] == 1.0
    with pytest.raises(ValueError, match="value must be"):
        t.markdown("mean")


def test_generalisation_table_rows_evaluation_sets():
    t = generalisation_table({"independent (trained)": _comparison(), "diffusion": _comparison(0.5)}, "pid")
    assert t.rows == ("independent (trained)", "diffusion") and t.columns == ("zero", "constant", "varying")
    assert t.cells["diffusion"]["varying"]["median_band_reward"] == pytest.approx(0.3)
    assert t.cells["diffusion"]["varying"]["ratio_to_oracle"] == pytest.approx(0.75)
    assert "| independent (trained) | 0.600 (0.750) | 0.600 (0.750) | 0.600 (0.750) |" in t.markdown()


def test_run_generalisation_on_real_plants():
    cfg = ClosedLoopConfig(scenarios=("constant",), episodes=4, T=25, seed=0)
    ctl = {"pid": PIDController(4.0, 1.0, 0.0), "zero": ZeroController(), "bang-bang": BangBangController()}
    out = run_generalisation(ctl, "first-order", 4, "independent", topologies=("independent", "diffusion", "mimo"),
                             n_plants=1, config=cfg)
    assert list(out) == ["independent (trained)", "diffusion", "mimo"]
    t = generalisation_table(out, "pid")
    for row in t.rows:
        cell = t.cells[row]["constant"]
        assert 0.1 <= cell["median_band_reward"] <= 1.0
        assert cell["ratio_to_oracle"] == pytest.approx(
            cell["median_band_reward"] / out[row].results["constant"]["oracle"].median_band_reward)
    # on its own family the tuned-style PID tracks constant setpoints far better than doing nothing
    zero = out["independent (trained)"].results["constant"]["zero"].median_band_reward
    assert t.cells["independent (trained)"]["constant"]["median_band_reward"] > zero + 0.4


def test_reference_tunes_compares_and_writes_json(tmp_path):
    from datagen.outputs import write_json
    from eval.tables import reference

    r = reference(("gain",), "independent", 4, n_plants=1, episodes=3, T=12, seed=0)
    write_json(tmp_path / "ref.json", r)
    d = json.loads((tmp_path / "ref.json").read_text())
    t = d["tables"]["gain"]
    assert t["columns"] == ["zero", "random", "bang-bang", "pid", "lqr", "oracle"]
    assert t["rows"] == ["zero", "constant", "varying"] and t["meta"]["family"] == "gain"
    c = t["cells"]["constant"]["pid"]
    assert f"{c['median_band_reward']:.3f} ({c['ratio_to_oracle']:.3f})" in d["markdown"]
    assert set(d["tunings"]["gain"]["pid"]["params"]) == {"kp", "ki", "kd"}
    assert d["provenance"]["seed"] == 0 and "versions" in d["provenance"]
    assert reference(("gain",), "independent", 4, n_plants=1, episodes=3, T=12, seed=0)["tables"] == r["tables"]
