"""Issue 18: controllers from other environments (as_gym_policy, for_plant of any LTI, serve) and the draft's
setpoint LTI environment options of ``setpoint/LTI-v0``."""

import json
import subprocess
import sys

import control
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import datagen  # noqa: F401  (registers setpoint/*)
from datagen.envs import DRAFT_ENV_KWARGS, LTIEnv
from eval.adapters import as_gym_policy
from eval.adaptive import RLSController
from eval.baselines import BangBangController, PIDController


class _Recorder:
    """Returns a = column index / N (a known grid pattern) and records the shapes it was called with."""

    grid = 4

    def __init__(self):
        self.calls = []

    def reset(self, batch=None):
        self.calls.append(("reset", batch))

    def act(self, s_prev, a_prev, s, setpoint):
        self.calls.append(("act", s.shape, float(setpoint[0, 0, 0]), float(a_prev[0, 3, 3])))
        B = s.shape[0]
        return np.broadcast_to(np.arange(4, dtype=np.float32) / 4, (B, 4, 4)).copy()


def test_as_gym_policy_tiles_the_grid_and_takes_the_mean():
    rec = _Recorder()
    pol = as_gym_policy(rec)
    a = pol(np.array([0.2, 1.0, 1.5, 3.0]))
    assert a.shape == (1,) and a.dtype == np.float32
    assert a[0] == pytest.approx(np.mean(np.arange(4) / 4))
    assert rec.calls[-1] == ("act", (1, 4, 4), 3.0, pytest.approx(0.2))
    ab = pol(np.array([[0.0, 1.0, 1.5, 3.0], [0.1, -1.0, -1.5, -3.0], [0, 0, 0, 0]]))
    assert ab.shape == (3, 1)
    assert ("reset", 3) in rec.calls  # a new batch size resets the controller
    with pytest.raises(ValueError, match=r"\(4,\) or \(B, 4\)"):
        pol(np.zeros(5))


def test_for_plant_accepts_any_lti_system():
    neg = control.tf([-3.0], [1.0, 2.0, 1.0])  # DC gain -3, continuous
    bb = BangBangController().for_plant(neg)
    assert float(bb.gain_sign) == -1.0
    pid = PIDController(0.5, 0.1).for_plant(control.c2d(control.ss(neg), 0.1))
    assert float(pid.gain_sign) == -1.0 and float(pid.reach) == pytest.approx(3.0)
    # s above the setpoint on a negative-gain plant: bang-bang pushes the action up
    pol = as_gym_policy(bb)
    assert pol(np.array([0.0, 1.0, 1.0, 0.0]))[0] == 1.0
    with pytest.raises(ValueError, match="SISO"):
        PIDController().for_plant(control.rss(2, 2, 2))


def test_readme_example_drives_the_draft_env_and_rls_tracks():
    env = gym.make("setpoint/LTI-v0", **{**DRAFT_ENV_KWARGS, "terminate_outside": None}, horizon=150)
    totals = {}
    for name, ctl in (("rls", RLSController()), ("zero", None)):
        rewards = []
        for ep in range(6):
            pol = as_gym_policy(ctl) if ctl else (lambda o: np.zeros(1, np.float32))
            obs, _ = env.reset(seed=ep)
            if ctl:
                pol.reset()
            done, total = False, []
            while not done:
                obs, r, term, trunc, _ = env.step(pol(obs))
                total.append(r)
                done = term or trunc
            rewards.append(np.mean(total[20:]))
        totals[name] = float(np.mean(rewards))
    assert totals["rls"] > totals["zero"] + 0.2, totals


def test_draft_env_options_and_check_env():
    env = LTIEnv(**DRAFT_ENV_KWARGS, mode="constant", horizon=40)
    check_env(env, skip_render_check=True)
    assert env.dt == pytest.approx(10 / 249)
    gains, ds = [], []
    for seed in range(40):
        env.reset(seed=seed)
        gains.append(float(np.diag(datagen.setpoints.dc_gain(env.plant))[0]))
        ds.append(env.plant.n_x)
    assert min(gains) < 0 < max(gains)  # either sign
    assert set(ds) == {4}  # order <= 3 plus the held-input state of feedthrough
    # three-tier reward: 1 inside the band D, 0.5 inside 2D, 0 outside
    env = LTIEnv(family="gain", reward="three-tier", mode="constant", horizon=5)
    obs, info = env.reset(seed=0, options={"setpoint": 0.0})
    seen = set()
    for a in (1.0, 1.0, -1.0, -1.0, 0.0):
        obs, r, term, trunc, info = env.step(np.array([a], np.float32))
        err = abs(obs[2] - info["setpoint"])
        expect = 1.0 if err <= info["tol"] else 0.5 if err <= 2 * info["tol"] else 0.0
        assert r == expect
        seen.add(r)
    assert 0.0 in seen
    # out-of-envelope termination: a setpoint-free push beyond 0.5 reach ends the episode
    env = LTIEnv(family="gain", terminate_outside=0.3, mode="zero", horizon=100)
    env.reset(seed=1)
    for t in range(100):
        _, _, term, trunc, _ = env.step(np.array([1.0], np.float32))
        if term or trunc:
            break
    assert term and not trunc and t < 99


def _serve(args, lines):
    p = subprocess.run([sys.executable, "-m", "eval", "serve", *args], input="".join(l + "\n" for l in lines),
                       capture_output=True, text=True, timeout=120)
    return p.returncode, [json.loads(l) for l in p.stdout.splitlines()], p.stderr


def test_serve_round_trip_matches_the_python_policy():
    obs = [[0.0, 0.2, 0.2, 1.0], [0.5, 0.2, 0.4, 1.0], [0.7, 0.4, 0.6, 1.0]]
    lines = [json.dumps({"reset": True})] + [json.dumps({"obs": o}) for o in obs] + ["not json", json.dumps({"obs": [[0, 0, 0, 0]] * 2})]
    rc, replies, err = _serve(["--controller", "rls"], lines)
    assert rc == 0, err
    pol = as_gym_policy(RLSController())
    pol.reset()
    assert replies[0] == {"ok": True}
    for o, rep in zip(obs, replies[1:4]):
        assert rep["action"] == pytest.approx(pol(np.array(o)).tolist(), abs=1e-7)
    assert "error" in replies[4] and len(replies[5]["action"]) == 2
    rc, replies, _ = _serve(["--controller", "pid", "--gain", "-2"], [json.dumps({"obs": [0, 1.0, 1.0, 0.0]})])
    assert rc == 0 and replies[0]["action"][0] > 0  # negative gain: action up to bring s down


@pytest.mark.parametrize("estimator", ["none", "exact"])
def test_serve_ddpm_round_trip_matches_the_python_policy(tmp_path, estimator):
    """``serve --controller ddpm`` (behind the probe, or gain-normalised with ``--estimator exact``) answers each
    observation with the in-process policy's action: the wrappers hand the model's 8x8 grid to the tiling."""
    from test_adaptive import _random_ddpm_run

    from eval.serve import ServeConfig, build_controller

    run = _random_ddpm_run(tmp_path / "run")
    obs = [[0.0, 0.2, 0.2, 1.0], [0.5, 0.2, 0.4, 1.0], [0.3, 0.4, 0.5, 1.0], [0.1, 0.5, 0.55, 1.0]]
    args = ["--controller", "ddpm", "--model", str(run), "--estimator", estimator]
    rc, replies, err = _serve(args, [json.dumps({"reset": True})] + [json.dumps({"obs": o}) for o in obs])
    assert rc == 0, err
    assert all("action" in r for r in replies[1:]), replies
    pol = as_gym_policy(build_controller(ServeConfig(controller="ddpm", model=str(run), estimator=estimator)))
    assert pol.grid == 8
    pol.reset()
    for o, rep in zip(obs, replies[1:]):
        a = pol(np.array(o))
        assert rep["action"] == pytest.approx(a.tolist(), abs=1e-6) and np.all(np.abs(a) <= 1)
    assert replies[1]["action"] == [0.5]  # the probe


def test_serve_bad_input_exits_2():
    p = subprocess.run([sys.executable, "-m", "eval", "serve", "--controller", "pid"], input="", capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "--gain" in p.stderr
