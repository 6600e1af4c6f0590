"""Plants that change during an episode (issue 16): the switched plant, the recovery metrics on hand-computed
examples, the closed-loop runner's switch and the Gymnasium environments' switch option."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from datagen import make_plant
from datagen.errors import InputError
from datagen.setpoints import dc_gain, reachable_range
from datagen.switching import switch_plant, switched_setpoints
from eval.baselines import OracleController, PIDController
from eval.closedloop import ClosedLoopConfig, heldout_plants, run_closed_loop
from eval.compare import compare
from eval.metrics import band_reward_after, median_recovery, recovery_times


def _traj(errors):
    """(E, T', N, N) outputs whose error to a zero setpoint is ``errors`` (cells last), reach 1 (band 0.1)."""
    e = np.asarray(errors, dtype=float)
    e = np.moveaxis(e, 0, -1)[None, :, None, :] if e.ndim == 2 else e
    return e, np.zeros_like(e)


# --- metrics ---------------------------------------------------------------------------------------------


def test_recovery_times_hand_computed():
    # four cells over 6 steps after the switch; band half-width 0.1 (reach 1)
    cells = [
        [0.5, 0.2, 0.05, 0.0, 0.1, 0.3],   # out, out, in, in, in (tie), out -> back at step 3
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.0],    # in, in, out, in, in, in -> the first run of 3 starts at step 4
        [0.0, 0.0, 0.5, 0.0, 0.0, 0.5],    # never three in a row
        [0.0, -0.05, 0.02, 0.0, 0.0, 0.0],  # never left the band -> 1
    ]
    s, sp = _traj(cells)
    t = recovery_times(s, sp, reach=np.ones((1, 4)))
    assert t.shape == (1, 1, 4)
    assert_array_equal(t.ravel(), [3.0, 4.0, np.inf, 1.0])
    assert_array_equal(recovery_times(s, sp, np.ones((1, 4)), hold=1).ravel(), [3.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="cannot hold"):
        recovery_times(s[:, :2], sp[:, :2], np.ones((1, 4)))


def test_median_recovery_counts_never_recovered_as_largest():
    assert median_recovery([1.0, 3.0, 4.0, np.inf]) == 3.5
    assert median_recovery([1.0, 1.0, np.inf]) == 1.0
    assert median_recovery([1.0, 3.0, np.inf, np.inf]) == np.inf  # the upper middle one never recovers
    assert median_recovery([1.0, np.inf, np.inf]) == np.inf
    t = np.array([[[2.0, np.inf], [5.0, 7.0]]])
    assert median_recovery(t, mask=np.array([[True, False], [True, False]])) == 3.5
    assert np.isnan(median_recovery(t, mask=np.zeros((2, 2), bool)))


def test_band_reward_after_hand_computed():
    # two cells, three steps after the switch: cell 0 in, out, in; cell 1 out everywhere
    s, sp = _traj([[0.0, 0.3, 0.05], [0.5, 0.5, 0.5]])
    reach = np.ones((1, 2))
    assert_allclose(band_reward_after(s, sp, reach, mask=np.array([[True, False]])), [(1 + 0.1 + 1) / 3])
    assert_allclose(band_reward_after(s, sp, reach, mask=np.array([[True, False]]), window=2), [(1 + 0.1) / 2])
    assert_allclose(band_reward_after(s, sp, reach), [(2.1 + 0.3) / 6])
    with pytest.raises(ValueError, match="no cell"):
        band_reward_after(s, sp, reach, mask=np.zeros((1, 2), bool))


# --- the switched plant -----------------------------------------------------------------------------------


@pytest.mark.parametrize("topology", ["independent", "diffusion"])
def test_gain_flip_flips_the_chosen_gains_and_keeps_the_dynamics(topology):
    plant = make_plant(topology, 4, "first-order", rng=3)
    new, changed = switch_plant(plant, "gain-flip", rng=0, share=0.25)
    assert changed.sum() == 4
    assert_allclose((new.Abar - plant.Abar).toarray(), 0.0, atol=1e-15)
    d = np.where(changed.ravel(), -1.0, 1.0)
    assert_allclose(new.Bbar.toarray(), plant.Bbar.toarray() * d[None, :], atol=1e-15)
    assert_allclose(np.diag(dc_gain(new)), np.diag(dc_gain(plant)) * d, rtol=1e-12)
    assert_allclose(reachable_range(new), reachable_range(plant), rtol=1e-12)
    # a genuine Plant: python-control's interconnect of its cells gives the same step
    import control

    x0 = plant.reset(1, rng=1)[0]
    a = np.random.default_rng(2).uniform(-1, 1, (6, 16))
    res = control.forced_response(new.to_control(), T=np.arange(6) * new.dt, U=a.T, X0=x0)
    x, ours = x0[None], []
    for t in range(6):
        ours.append(new.output(x)[0].ravel())
        x, _ = new.step(x, a[t].reshape(1, 4, 4))
    assert_allclose(np.asarray(res.outputs).T, np.array(ours), atol=1e-9)
    again, changed2 = switch_plant(plant, "gain-flip", rng=0, share=0.25)
    assert_array_equal(changed, changed2)


def test_scale_and_redraw():
    plant = make_plant("independent", 4, "gain", rng=5)
    new, changed = switch_plant(plant, "scale", rng=1, share=1.0, scale=0.5)
    assert changed.all()
    assert_allclose(reachable_range(new), 0.5 * reachable_range(plant), rtol=1e-12)
    fo = make_plant("diffusion", 4, "first-order", rng=5)
    red, changed = switch_plant(fo, "redraw", rng=1)
    assert changed.all() and red.n_x == fo.n_x and red.radius < 1
    assert not np.allclose(red.cell_A, fo.cell_A)
    assert_allclose(red.Cbar.toarray(), fo.Cbar.toarray())  # first-order cells: the state is the output
    for kind, kw in (("sideways", {}), ("scale", {"scale": 0.0}), ("gain-flip", {"share": 0.0})):
        with pytest.raises(InputError):
            switch_plant(plant, kind, rng=0, **kw)


def test_switched_setpoints_clip_only_after_the_switch():
    plant = make_plant("independent", 2, "gain", rng=0)
    new, _ = switch_plant(plant, "scale", rng=0, share=1.0, scale=0.5)
    sp = np.broadcast_to(0.9 * reachable_range(plant), (1, 6, 2, 2))
    out = switched_setpoints(sp, 2, new)
    assert_allclose(out[:, :3], sp[:, :3])
    assert_allclose(out[:, 3:], np.broadcast_to(0.45 * reachable_range(plant), (1, 3, 2, 2)), rtol=1e-12)


# --- closed loop ------------------------------------------------------------------------------------------


def test_closed_loop_switch_oracle_follows_a_gain_flip_and_pid_does_not():
    plants = heldout_plants("independent", 4, "gain", n=1, seed=2)
    cfg = ClosedLoopConfig(scenarios=("constant",), episodes=4, T=30, seed=2, switch_at=15, switch="gain-flip")
    cmp = compare({"pid": PIDController(16.0, 8.0)}, plants, cfg)
    d = cmp.to_dict()["constant"]
    assert d["oracle"]["median_recovery"] == 1.0 and d["oracle"]["never_recovered"] == 0.0
    assert d["oracle"]["median_band_after"] > 0.95
    # a fixed-sign PID pushes the flipped cells the wrong way: they leave the band for good
    assert d["pid"]["median_recovery"] is None and d["pid"]["never_recovered"] > 0.5
    assert d["pid"]["band_after_ratio_to_oracle"] < 0.3
    assert cmp.recovery_ratio("constant", "pid") == np.inf


def test_closed_loop_switch_changes_nothing_before_k():
    plants = heldout_plants("diffusion", 4, "first-order", n=1, seed=2)
    kw = dict(episodes=3, T=20, seed=1, keep_traces=True)
    plain = run_closed_loop(OracleController(), plants, "varying", **kw)
    sw = run_closed_loop(OracleController(), plants, "varying", switch_at=8, switch="redraw", **kw)
    assert_array_equal(plain.traces["s"][:, :9], sw.traces["s"][:, :9])
    assert not np.allclose(plain.traces["s"][:, 10:], sw.traces["s"][:, 10:])
    assert sw.recovery.shape == (3, 4, 4) and sw.changed.all()
    for bad in (0, 18, 2.5):
        with pytest.raises(InputError, match="switch_at"):
            ClosedLoopConfig(T=20, switch_at=bad)
    with pytest.raises(InputError, match="plant switch"):
        ClosedLoopConfig(switch_at=5, switch="sideways")


# --- Gymnasium --------------------------------------------------------------------------------------------


def test_envs_switch_option():
    gym = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    from datagen.envs import LTIEnv, LTIGridVectorEnv, register_envs

    register_envs()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(gym.make("setpoint/LTI-v0", family="first-order", switch_at=3, switch="redraw",
                           horizon=10).unwrapped, skip_render_check=True)
    env = LTIEnv(family="gain", horizon=8)
    env.reset(seed=0, options={"switch_at": 3, "switch": "gain-flip"})
    g0 = float(dc_gain(env.plant)[0, 0])
    flags = []
    for _ in range(8):
        _, _, _, _, info = env.step(np.array([0.5], np.float32))
        flags.append(info["switched"])
    assert flags == [False, False, True, True, True, True, True, True]
    assert float(dc_gain(env.plant)[0, 0]) == pytest.approx(-g0)
    env.reset(seed=0)  # options hold for their reset only: no switch now
    assert env._runs.switched is None
    with pytest.raises(InputError, match="switch_at"):
        env.reset(options={"switch_at": 9})

    # grid: after the switch, the zero-action step is the switched plant's
    envs = LTIGridVectorEnv(3, topology="independent", N=2, family="gain", horizon=6, switch_at=2,
                            switch="scale", switch_share=1.0, switch_scale=0.5)
    envs.reset(seed=4)
    a = np.full((3, 2, 2), 0.7, np.float32)
    envs.step(a)
    x = envs.state
    _, _, _, _, info = envs.step(a)
    assert info["switched"].all() and envs.changed.all()
    _, s_next = envs.switched_plant.step(x, a)
    assert_allclose(envs._runs.s, s_next, atol=1e-12)


# --- the study's README block and command line ------------------------------------------------------------


def _entry(rec, band_after, ratio):
    return {"median_recovery": rec, "recovery_ratio_to_oracle": rec, "never_recovered": 0.0,
            "median_band_after": band_after, "band_after_ratio_to_oracle": ratio, "median_band_reward": 0.9,
            "ratio_to_oracle": 0.95}


def test_render_plant_switch_table_and_readings():
    from eval.plant_switch import PlantSwitchConfig
    from eval.plant_switch_results import _targets, render_plant_switch

    cells = [
        {"family": "gain", "topology": "independent", "switch": "gain-flip",
         "controllers": {"ddpm-h0": _entry(None, 0.2, 0.2), "pid": _entry(None, 0.13, 0.13),
                         "oracle": _entry(1.0, 1.0, 1.0)}},
        {"family": "gain", "topology": "independent", "switch": "scale",
         "controllers": {"ddpm-h0": _entry(2.0, 0.95, 0.95), "pid": _entry(1.0, 1.0, 1.0),
                         "oracle": _entry(1.0, 1.0, 1.0)}},
    ]
    cfg = PlantSwitchConfig(history=(0,))
    data = {"cells": cells, "targets": _targets(cells, cfg),
            "protocol": {"switch_at": 25, "T": 50, "scenario": "constant", "split": "TEST", "plants": 4,
                         "episodes": 8, "training_seeds": [0], "not_met": ["plants_ge_8"], "note": "budget"}}
    assert data["targets"]["ddpm-h0"] == {"cells": 2, "recovery_within_3": 1, "band_after_ge_0.9_oracle": 1,
                                          "gain_flip_cells": 1, "gain_flip_band_after_above_pid": 1,
                                          "gain_flip_recovered": 0}
    md = render_plant_switch(data)
    lines = md.splitlines()
    assert "| family | grid | switch | ddpm-h0 | pid | oracle |" in lines
    assert "| `gain` | independent | gain-flip | never / 0.20 | never / 0.13 | 1 / 1.00 |" in lines
    assert "| `gain` | independent | scale | 2 / 0.95 | 1 / 1.00 | 1 / 1.00 |" in lines
    assert any(l.startswith("- `ddpm-h0`: recovery within 3 steps in 1 of 2 rows") for l in lines)
    assert any("Protocol not met: plants_ge_8" in l for l in lines)


def test_plant_switch_cli_bad_input_is_one_line(capsys):
    from eval.plant_switch import main

    assert main(["--switches", "sideways", "--out", "/tmp/never.json"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "sideways" in err[0]


@pytest.mark.slow
def test_plant_switch_quick_command(tmp_path):
    """Toy-size run of the real command: the JSON records the protocol and provenance, the oracle recovers."""
    import json
    import subprocess
    import sys

    out = tmp_path / "ps.json"
    res = subprocess.run([sys.executable, "-m", "eval.plant_switch", "--quick", "--switches", "gain-flip",
                          "--work", str(tmp_path / "work"), "--out", str(out)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-2000:]
    data = json.loads(out.read_text())
    assert data["protocol"]["split"].startswith("TEST") and "plants_ge_8" in data["protocol"]["not_met"]
    assert data["provenance"]["versions"]["numpy"] and data["config"]["switch_at"] == 25
    (cell,) = data["cells"]
    assert cell["controllers"]["oracle"]["median_recovery"] == 1.0
    assert set(cell["controllers"]) == {"ddpm-h0", "ddpm-h2", "sign-ddpm-h0", "sign-ddpm-h2", "rls", "pid", "lqr",
                                        "bang-bang", "oracle"}
    assert set(data["targets"]) == {"ddpm-h0", "ddpm-h2", "sign-ddpm-h0", "sign-ddpm-h2", "rls"}
    assert data["config"]["sign_lam"] == 0.6 and data["config"]["rls_lam"] == 0.8


def test_merge_results_joins_families_and_recounts_targets():
    from datagen.errors import InputError
    from eval.plant_switch import PlantSwitchConfig, merge_results
    from eval.plant_switch_results import _config_dict

    def part(family, rec, switch="gain-flip"):
        cfg = PlantSwitchConfig(families=(family,), history=(0,), switches=(switch,))
        cell = {"family": family, "topology": "independent", "switch": switch,
                "controllers": {"ddpm-h0": _entry(rec, 0.5, 0.5), "pid": _entry(None, 0.1, 0.1),
                                "oracle": _entry(1.0, 1.0, 1.0)}}
        return {"config": _config_dict(cfg), "cells": [cell], "models": {family: []}, "tunings": {},
                "wall_seconds": 10.0, "cpu_seconds": 5.0, "provenance": {"git_commit": "abc"}, "targets": {}}

    out = merge_results([part("gain", 2.0), part("first-order", None)])
    assert out["config"]["families"] == ["gain", "first-order"] and len(out["cells"]) == 2
    assert out["cpu_seconds"] == 10.0 and out["wall_seconds"] == 10.0
    assert out["targets"]["ddpm-h0"]["recovery_within_3"] == 1 and out["targets"]["ddpm-h0"]["cells"] == 2
    with pytest.raises(InputError, match="overlap"):
        merge_results([part("gain", 2.0), part("gain", 2.0)])
    both = merge_results([part("gain", 2.0), part("gain", 3.0, switch="redraw")])  # a --switches split
    assert both["config"]["switches"] == ["gain-flip", "redraw"] and len(both["cells"]) == 2
    assert both["targets"]["ddpm-h0"]["gain_flip_cells"] == 1 and both["targets"]["ddpm-h0"]["recovery_within_3"] == 2


class _Constant:
    """a = 0.6 everywhere; plant-blind, so the runner batches every plant's episodes together."""

    name = "constant"

    def act(self, s_prev, a_prev, s, setpoint):
        return np.full(np.shape(s), 0.6, np.float32)


class _BoundConstant(_Constant):
    def for_plant(self, plant):  # binds: the runner goes plant by plant
        return self


def test_grouped_and_per_plant_runs_switch_alike():
    plants = heldout_plants("independent", 4, "gain", n=2, seed=2)
    kw = dict(episodes=2, T=20, seed=3, keep_traces=True, switch_at=6, switch="gain-flip")
    grouped = run_closed_loop(_Constant(), plants, "constant", **kw)
    single = run_closed_loop(_BoundConstant(), plants, "constant", **kw)
    assert_allclose(grouped.traces["s"], single.traces["s"], atol=1e-6)
    assert_array_equal(grouped.recovery, single.recovery)
    plain = run_closed_loop(_Constant(), plants, "constant", **{**kw, "switch_at": None})
    assert not np.allclose(plain.traces["s"][:, 8:], grouped.traces["s"][:, 8:])


def test_merge_over_topologies_counts_the_sign_aware_and_rls_rows():
    """A --topologies split merges; the targets and the rendered readings cover sign-ddpm-h0 and rls,
    computed from the entries (met in one of two gain-flip rows, above PID in both)."""
    from eval.plant_switch import PlantSwitchConfig, merge_results
    from eval.plant_switch_results import _config_dict, render_plant_switch

    def part(topo, rec):
        cfg = PlantSwitchConfig(families=("gain",), topologies=(topo,), switches=("gain-flip",), history=(0,))
        ctl = {"ddpm-h0": _entry(None, 0.15, 0.15), "sign-ddpm-h0": _entry(rec, 0.95, 0.95),
               "rls": _entry(5.0, 0.6, 0.6), "pid": _entry(None, 0.1, 0.1), "oracle": _entry(1.0, 1.0, 1.0)}
        cell = {"family": "gain", "topology": topo, "switch": "gain-flip", "controllers": ctl}
        return {"config": _config_dict(cfg), "cells": [cell], "models": {"gain": [{"seed": 0}]}, "tunings": {},
                "wall_seconds": 10.0, "cpu_seconds": 5.0, "provenance": {"git_commit": "abc"}, "targets": {},
                "protocol": {"switch_at": 25, "T": 50, "scenario": "constant", "split": "TEST", "plants": 8,
                             "episodes": 16, "training_seeds": [0, 1, 2], "not_met": []}}

    out = merge_results([part("independent", 2.0), part("diffusion", 4.0)])
    assert out["config"]["topologies"] == ["independent", "diffusion"] and out["models"] == {"gain": [{"seed": 0}]}
    t = out["targets"]
    assert t["sign-ddpm-h0"] == {"cells": 2, "recovery_within_3": 1, "band_after_ge_0.9_oracle": 2,
                                 "gain_flip_cells": 2, "gain_flip_band_after_above_pid": 2, "gain_flip_recovered": 2}
    assert t["rls"]["recovery_within_3"] == 0 and t["ddpm-h0"]["gain_flip_recovered"] == 0
    text = render_plant_switch(out)
    assert "| sign-ddpm-h0 | rls |" in text.split("\n")[2].replace("| family | grid | switch ", "")
    assert "`sign-ddpm-h0`: recovery within 3 steps in 1 of 2 rows" in text


def test_study_resumes_a_model_an_interrupted_run_left_incomplete(tmp_path, monkeypatch):
    """A model folder whose run.json says ``complete: false`` (training killed) is trained again with
    ``resume=True``, not used; a complete one is used as it is."""
    import json

    import diffusion.train as dtrain
    from eval.plant_switch import PlantSwitchConfig, _hash, _model

    cfg = PlantSwitchConfig(work=str(tmp_path))
    dkey = dict(cfg.data, topology=cfg.train_topology, grid=cfg.N, family="gain", seed=0)
    data = tmp_path / "data" / f"{_hash(dkey)}.h5"
    data.parent.mkdir(parents=True)
    data.write_bytes(b"")  # exists: not generated again
    out = tmp_path / "models" / _hash(dict(cfg.train, history=0, seed=0, data=data.name))
    (out / "checkpoint").mkdir(parents=True)
    (out / "metrics.jsonl").write_text('{"step": 1, "train_loss": 1.0, "seconds": 1.0}\n')
    calls = []

    class _Res:
        step, train_loss = cfg.train["steps"], 0.5

    def fake_train(c):
        calls.append(c)
        (out / "run.json").write_text(json.dumps({"complete": True}))
        return _Res()

    monkeypatch.setattr(dtrain, "train", fake_train)
    (out / "run.json").write_text(json.dumps({"complete": False}))
    _model(cfg, "gain", 0, 0, log=lambda s: None)
    assert len(calls) == 1 and calls[0].resume is True and calls[0].steps == cfg.train["steps"]
    _model(cfg, "gain", 0, 0, log=lambda s: None)
    assert len(calls) == 1  # complete now: used as it is


def test_validation_summary_keeps_each_recipe_and_refuses_test_runs():
    from datagen.errors import InputError
    from eval.plant_switch import PlantSwitchConfig
    from eval.plant_switch_results import _config_dict, render_plant_switch_validation, validation_summary

    def part(steps, ft, split="VALIDATION (held-out plant seed 1, episode seed 1)", **train):
        cfg = PlantSwitchConfig(families=("gain",), history=(0,), switches=("gain-flip",), plant_seed=1,
                                episode_seed=1, sign_flip_test=ft, sign_samples=5,
                                train=dict(PlantSwitchConfig().train, steps=steps, **train))
        cell = {"family": "gain", "topology": "independent", "switch": "gain-flip",
                "controllers": {"ddpm-h0": _entry(None, 0.2, 0.2), "sign-ddpm-h0": _entry(2.0, 0.9, 0.93),
                                "oracle": _entry(1.0, 1.0, 1.0)}}
        return {"protocol": {"split": split}, "config": _config_dict(cfg), "cells": [cell],
                "provenance": {"git_commit": "abc"}}

    data = validation_summary([part(300, None), part(1000, 0.5)])
    assert [r["recipe"]["train_steps"] for r in data["runs"]] == [300, 1000]
    assert data["runs"][1]["recipe"]["flip_test"] == 0.5 and data["runs"][1]["recipe"]["sign_samples"] == 5
    md = render_plant_switch_validation(data)
    assert "| 300 | ε | 5 | off | `gain` | independent | gain-flip | never / 0.20 | 2 / 0.93 |" in md
    assert "| 1000 | ε | 5 | 0.5 |" in md and "not test results" in md
    # a committed summary plus a new run of another recipe: the old runs unchanged, the new one after them
    newer = part(2000, 0.5, prediction="v_prediction")
    newer["config"]["ctl"]["governor"] = True
    both = validation_summary([data, newer])
    assert both["runs"][:2] == data["runs"] and both["runs"][2]["recipe"]["prediction"] == "v_prediction"
    assert "| 2000 | v, governor | 5 | 0.5 | `gain` |" in render_plant_switch_validation(both)
    with pytest.raises(InputError, match="not a validation"):
        validation_summary([part(300, None, split="TEST (held-out plant seed 2, episode seed 2)")])


def test_render_names_the_rows_an_incomplete_run_did_not_reach():
    from eval.plant_switch import PlantSwitchConfig
    from eval.plant_switch_results import _config_dict, render_plant_switch

    cfg = PlantSwitchConfig(families=("gain",), topologies=("independent", "diffusion"), switches=("redraw",),
                            history=(0,))
    cell = {"family": "gain", "topology": "independent", "switch": "redraw",
            "controllers": {"ddpm-h0": _entry(1.0, 0.9, 0.9), "oracle": _entry(1.0, 1.0, 1.0)}}
    data = {"config": _config_dict(cfg), "cells": [cell], "complete": False, "targets": {},
            "protocol": {"switch_at": 25, "T": 50, "scenario": "constant", "split": "TEST", "plants": 8,
                         "episodes": 16, "training_seeds": [0, 1, 2]}}
    assert "not run (stopped for the CPU budget): gain diffusion redraw." in render_plant_switch(data)
