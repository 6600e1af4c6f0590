"""Gymnasium setpoint environments (issue 6): checker, eq. 8 rewards on hand-set states, eq. 4/7 observations,
vector-env autoreset and seeding, and a slow smoke run of the Table 3 script."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

gym = pytest.importorskip("gymnasium")
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402

from datagen.envs import LTIEnv, LTIGridVectorEnv, register_envs  # noqa: E402
from datagen.errors import InputError  # noqa: E402
from datagen.metrics import band_score  # noqa: E402
from datagen.setpoint_wrapper import SetpointWrapper, random_schedule  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
THETA_MAX = 12 * 2 * np.pi / 360  # CartPole-v1 pole-angle termination, 0.2095 rad


@pytest.fixture(scope="module", autouse=True)
def _registered():
    register_envs()


def _check(env):
    """check_env, tolerating only its note on unbounded Box limits (the states have no a-priori bound,
    as CartPole's velocities) and on checking a wrapped env."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=True)
    other = [str(w.message) for w in caught if "infinity" not in str(w.message) and "unwrapped" not in str(w.message)]
    assert other == []


# --- eq. 8 -------------------------------------------------------------------------------------------


def test_band_reward_values_of_eq8():
    r = band_score([0.5, 0.59, 0.61, 0.2, 1.6], sp=0.5, tol=0.1, bound=1.5)
    assert_allclose(r, [1.0, 1.0, 0.1, 0.1, 0.0])
    assert_allclose(band_score([[0.0, 1.0]], [[0.04, 0.0]], tol=[[0.05, 2.0]]), [[1.0, 1.0]])


def test_lti_reward_on_hand_set_state():
    """A first-order cell (one state): x0 is set so that s_2 = C A^2 x0 + C B a lands inside or outside the band."""
    env = LTIEnv(family="first-order", mode="constant", horizon=10)
    p = env.plant
    A, B, C = p.cell_A[0, 0, 0], p.cell_B[0, 0, 0], p.cell_C[0, 0, 0]
    reach = float(env.reset(seed=0)[1]["reach"])
    tol = 0.05 * 2 * reach
    assert_allclose(env.reset(seed=0)[1]["tol"], tol)
    sp, a = 0.5 * reach, 0.25
    for offset, expected in ((0.0, 1.0), (0.9 * tol, 1.0), (-0.9 * tol, 1.0), (1.1 * tol, 0.1), (-1.5 * tol, 0.1)):
        x0 = (sp + offset - C * B * a) / (C * A * A)
        obs, info = env.reset(options={"x0": x0, "setpoint": sp})
        assert_allclose(obs, [0.0, C * x0, C * A * x0, sp], rtol=1e-6)  # [a_0 = 0, s_0, s_1, sp_2]
        obs, r, term, trunc, info = env.step(np.array([a], dtype=np.float32))
        assert r == expected and info["in_band"] == (expected == 1.0)
        assert_allclose(obs[:3], [a, C * A * x0, sp + offset], rtol=1e-5)  # [a_1, s_1, s_2]
        assert not term and not trunc


def test_grid_cell_rewards_and_mean():
    env = LTIGridVectorEnv(2, topology="independent", N=2, family="gain", horizon=5)
    p, reach = env.plant, env.reach
    A, C = p.cell_A[:, 0, 0].reshape(2, 2), p.cell_C[:, 0, 0].reshape(2, 2)
    sp = 0.4 * reach
    offset = np.array([[0.0, 0.5], [2.0, -3.0]]) * 0.1 * reach  # in, in, out, out (tol = 0.1 reach)
    target = np.stack([sp + offset, sp - offset])                # s_2 of each run
    x0 = (target / (C * A * A)).reshape(2, 4)                    # a = 0 throughout: s_2 = C A^2 x0
    env.reset(seed=0, options={"x0": x0, "setpoint": sp})
    obs, reward, term, trunc, info = env.step(np.zeros((2, 2, 2), dtype=np.float32))
    expected = np.array([[1.0, 1.0], [0.1, 0.1]])
    assert_allclose(info["cell_reward"], [expected, expected])
    assert_allclose(reward, [0.55, 0.55])
    assert obs.shape == (2, 4, 2, 2) and obs.dtype == np.float32
    assert_allclose(obs[:, 0], 0.0)                              # a_{t-1}
    assert_allclose(obs[:, 1], target / A, rtol=1e-5)            # s_{t-1} = s_1 = C A x0
    assert_allclose(obs[:, 2], target, rtol=1e-5)                # s_t = s_2
    assert_allclose(obs[:, 3], [sp, sp], rtol=1e-6)              # sp_{t+1}


def test_grid_oracle_scores_high_zero_action_low():
    """The one-step oracle with the true plant tracks the band; doing nothing does not (constant setpoints)."""
    from datagen.policies import oracle_action

    scores = {}
    for name in ("oracle", "zero"):
        env = LTIGridVectorEnv(8, topology="diffusion", N=4, family="gain", mode="constant", horizon=30)
        obs, _ = env.reset(seed=0)
        total = 0.0
        for _ in range(30):
            a = oracle_action(env.plant, env.state, obs[:, 3]) if name == "oracle" else np.zeros((8, 4, 4))
            obs, r, *_ = env.step(a.astype(np.float32))
            total += r.mean() / 30
        scores[name] = total
    assert scores["oracle"] > 0.8 and scores["zero"] < 0.4, scores


def test_env_reward_equals_eval_band_reward_on_the_same_trajectories():
    """One band definition (issue 17): the vector env's per-step rewards, averaged over an episode, equal
    ``eval.metrics.band_reward`` of the states and setpoints it produced, cell-step by cell-step."""
    from datagen.policies import oracle_action
    from datagen.setpoints import reachable_range
    from eval.metrics import band_reward

    env = LTIGridVectorEnv(6, topology="diffusion", N=4, family="gain", mode="varying", horizon=20, normalize=False)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    s_next, sp_next, rewards, cells = [], [], [], []
    for _ in range(20):
        a = np.clip(oracle_action(env.plant, env.state, obs[:, 3]) + rng.normal(0, 0.05, (6, 4, 4)), -1, 1)
        sp_next.append(obs[:, 3].astype(np.float64))
        obs, r, _, _, info = env.step(a.astype(np.float32))
        s_next.append(obs[:, 2].astype(np.float64))
        rewards.append(r)
        cells.append(info["cell_reward"])
    S, SP = np.stack(s_next, axis=1), np.stack(sp_next, axis=1)  # (E, T, N, N)
    expected = band_reward(S, SP, reachable_range(env.plant))
    assert_allclose(np.mean(rewards, axis=0), expected, rtol=1e-12)
    per_cell = np.stack(cells, axis=1)
    assert 0.1 < per_cell.mean() < 1.0 and set(np.unique(per_cell)) == {0.1, 1.0}  # both sides of the band occur


# --- single environments -----------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["setpoint/LTI-v0", "setpoint/LTIDiscrete-v0"])
@pytest.mark.parametrize("mode", ["zero", "constant", "varying"])
def test_check_env_lti(env_id, mode):
    _check(gym.make(env_id, mode=mode, family="second-order").unwrapped)


@pytest.mark.parametrize("observation,reward", [("setpoint", "setpoint"), ("original", "original"),
                                                ("original", "setpoint"), ("setpoint", "original")])
def test_check_env_cartpole(observation, reward):
    _check(gym.make("setpoint/CartPole-v1", mode="varying", observation=observation, reward=reward))


def test_lti_episode_truncates_and_repeats_with_seed():
    def rollout(seed):
        env = gym.make("setpoint/LTI-v0", family="gain", mode="varying", horizon=7)
        obs, _ = env.reset(seed=seed)
        out, rng = [obs], np.random.default_rng(1)
        for k in range(7):
            obs, r, term, trunc, _ = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
            out.append(obs)
            assert not term and trunc == (k == 6)
        return np.array(out)

    a, b, c = rollout(3), rollout(3), rollout(4)
    assert_allclose(a, b)
    assert not np.allclose(a, c)
    assert_allclose(a[1:, 1], a[:-1, 2])  # s_{t-1} of one step is s_t of the step before
    assert np.all(np.abs(a[:, 3]) <= 0.9 * gym.make("setpoint/LTI-v0", family="gain").reset(seed=3)[1]["reach"] + 1e-6)


def test_lti_discrete_levels_and_constant_setpoint():
    env = gym.make("setpoint/LTIDiscrete-v0", mode="constant")
    assert env.action_space.n == 11
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(0)
    assert obs[0] == -1.0
    obs, *_ = env.step(10)
    assert obs[0] == 1.0
    sps = [env.reset(seed=s)[0][3] for s in range(20)]
    reach = env.reset(seed=0)[1]["reach"]
    assert len(set(np.round(sps, 6))) == 20 and max(np.abs(sps)) <= 0.9 * reach + 1e-6
    assert min(np.abs(sps)) < 0.5 * reach  # not only +-0.9 reach


def test_lti_resample_plant_and_normalize():
    env = LTIEnv(family="first-order", mode="constant", resample_plant=True, normalize=True)
    _check(env)
    reaches = {round(env.reset(seed=s)[1]["reach"], 9) for s in range(5)}
    assert len(reaches) == 5  # a new cell per seeded episode
    obs, info = env.reset(seed=0)
    assert abs(obs[3]) <= 0.9 + 1e-6 and env.observation_space.contains(obs)
    assert_allclose(env.reset(seed=0)[0], obs)


def test_bad_input_is_input_error():
    with pytest.raises(InputError, match="setpoint mode"):
        LTIEnv(mode="ramp")
    with pytest.raises(InputError, match="reachable range"):
        LTIEnv().reset(seed=0, options={"setpoint": 100.0})
    env = LTIEnv(horizon=2)
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    assert env.step(np.zeros(1, np.float32))[3]
    with pytest.raises(InputError, match="call reset"):
        env.step(np.zeros(1, np.float32))
    with pytest.raises(InputError, match="topology"):
        LTIGridVectorEnv(2, topology="ring")


# --- CartPole wrapper --------------------------------------------------------------------------------


def test_cartpole_wrapper_observation_is_eq7():
    env = SetpointWrapper(gym.make("CartPole-v1"), state_index=2, mode="varying")
    bare = gym.make("CartPole-v1")
    obs, info = env.reset(seed=5)
    raw, _ = bare.reset(seed=5)
    sched = env.schedule
    assert_allclose(obs, [0.0, raw[2], raw[2], sched(1)], rtol=1e-6)
    assert info["setpoint"] == pytest.approx(sched(1))
    for t, a in enumerate([1, 1, 0, 1]):
        prev = raw
        obs, r, term, _, info = env.step(a)
        raw, *_ = bare.step(a)
        assert_allclose(obs, [a, prev[2], raw[2], sched(t + 2)], rtol=1e-5, atol=1e-7)
        assert r == band_score(raw[2], sched(t + 1), 0.1 * THETA_MAX, THETA_MAX)
    assert env.observation_space.shape == (4,) and env.tol == pytest.approx(0.05 * 2 * THETA_MAX)


def test_cartpole_setpoint_modes_and_bounds():
    env = SetpointWrapper(gym.make("CartPole-v1"), 2, "constant")
    sps = [env.reset(seed=s)[0][3] for s in range(30)]
    assert len(set(sps)) == 30 and max(np.abs(sps)) <= 0.5 * THETA_MAX
    obs, _ = env.reset(seed=0)
    assert all(env.step(i % 2)[0][3] == obs[3] for i in range(20))  # constant within the episode
    assert SetpointWrapper(gym.make("CartPole-v1"), 2, "zero").reset(seed=1)[0][3] == 0.0
    rng = np.random.default_rng(0)
    for _ in range(20):
        f = random_schedule("varying", 0.1, rng)
        v = f(np.arange(600))
        assert np.abs(v).max() <= 0.1 and np.ptp(v) > 0.01 and np.abs(np.diff(v)).max() < 0.02  # bounded, smooth


def test_cartpole_cart_limit_removed_pole_limit_kept():
    env = SetpointWrapper(gym.make("CartPole-v1"), 2, "zero")
    env.reset(seed=0)
    env.unwrapped.state = np.array([3.0, 1.0, 0.0, 0.0])  # beyond CartPole's x limit of 2.4
    obs, r, term, _, _ = env.step(1)
    assert not term and r == 1.0
    env.unwrapped.state = np.array([0.0, 0.0, 0.21, 0.5])  # pole past 0.2095 rad
    obs, r, term, _, _ = env.step(1)
    assert term and r == 0.0
    bare = gym.make("CartPole-v1")
    bare.reset(seed=0)
    bare.unwrapped.state = np.array([3.0, 1.0, 0.0, 0.0])
    assert bare.step(1)[2]


def test_cartpole_reward_original_is_eq6():
    env = gym.make("setpoint/CartPole-v1", mode="constant", reward="original")
    env.reset(seed=0, options={"setpoint": 0.1})
    rewards = [env.step(i % 2)[1] for i in range(10)]
    assert rewards == [1.0] * 10  # eq. 6 ignores the setpoint


# --- vector environment ------------------------------------------------------------------------------


def _grid(num_envs=3, **kw):
    kw = {"topology": "diffusion", "N": 4, "family": "first-order", "mode": "varying", "horizon": 4, **kw}
    return gym.make_vec("setpoint/LTIGrid-v0", num_envs=num_envs, vectorization_mode="vector_entry_point", **kw)


def test_grid_spaces_and_metadata():
    env = _grid()
    assert env.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert env.observation_space.shape == (3, 4, 4, 4) and env.single_observation_space.shape == (4, 4, 4)
    assert env.action_space.shape == (3, 4, 4)
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    assert_allclose(obs[:, 0], 0.0)  # probe a_0 = 0
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs) and r.shape == (3,) and r.dtype == np.float64
    assert info["cell_reward"].shape == (3, 4, 4) and not term.any()
    assert_allclose(r, info["cell_reward"].mean(axis=(1, 2)))
    assert set(np.unique(info["cell_reward"])) <= {0.1, 1.0}


def test_grid_next_step_autoreset():
    env = _grid(horizon=3)
    obs, _ = env.reset(seed=1)
    a = np.full(env.action_space.shape, 0.5, dtype=np.float32)
    for k in range(3):
        last, (obs, r, term, trunc, _) = obs, env.step(a)
        assert trunc.all() == (k == 2)
    assert_allclose(obs[:, 1], last[:, 2])
    obs, r, term, trunc, _ = env.step(a)  # the reset step: action ignored, reward 0
    assert_allclose(r, 0.0)
    assert not trunc.any()
    assert_allclose(obs[:, 0], 0.0)
    assert not env.step(a)[3].any()  # a new episode is running


def test_grid_same_step_autoreset_and_reset_mask():
    env = LTIGridVectorEnv(2, N=2, horizon=2, mode="constant", autoreset_mode="SameStep")
    assert env.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    env.reset(seed=0)
    a = np.full((2, 2, 2), 0.3, dtype=np.float32)
    env.step(a)
    obs, r, term, trunc, info = env.step(a)
    assert trunc.all() and info["_final_obs"].all()
    assert_allclose(info["final_obs"][0][0], 0.3, rtol=1e-6)  # the last observation, a_{t-1} = 0.3
    assert_allclose(obs[:, 0], 0.0)                          # already the next episode
    before, _ = env.reset(seed=2)
    after, _ = env.reset(options={"reset_mask": np.array([False, True])})
    assert_allclose(after[0], before[0])
    assert not np.allclose(after[1], before[1])


def test_grid_seeding_repeats_episodes():
    def rollout(seed):
        env = _grid(topology="random", mode="constant")
        obs, _ = env.reset(seed=seed)
        out, rng = [obs], np.random.default_rng(0)
        for _ in range(6):  # crosses an autoreset
            out.append(env.step(rng.uniform(-1, 1, env.action_space.shape))[0])
        return np.array(out)

    assert_allclose(rollout(7), rollout(7))
    assert not np.allclose(rollout(7), rollout(8))


# --- Table 3 script (slow; needs stable-baselines3, the `rl` extra) ---------------------------------


@pytest.mark.slow
def test_cartpole_table3_smoke(tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "t3"
    cmd = [sys.executable, str(ROOT / "scripts" / "cartpole_table3.py"), "--timesteps", "300", "--episodes", "3",
           "--models", "S-R,St-RfX", "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr
    doc = json.loads((out / "table3.json").read_text())
    assert set(doc["results"]) == {"S-R", "St-RfX"}
    for model in doc["results"].values():
        for test in ("R_θ0", "R_θX", "R_θf(X)"):
            assert 0.0 <= model["tests"][test]["median_reward_per_step"] <= 1.0
            assert len(model["tests"][test]["reward_per_step"]) == 3
    assert "0.911" in (out / "table3.md").read_text()  # the draft's number sits beside ours
    bad = subprocess.run(cmd[:2] + ["--models", "nope"], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1
