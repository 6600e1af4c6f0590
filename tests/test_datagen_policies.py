"""Reachable range, setpoint scenarios, excitation policies and the one-step oracle."""

import numpy as np
import pytest
import scipy.sparse as sp

from datagen import make_plant
from datagen.policies import draw_episode, oracle_action, random_actions, rollout, smooth_actions, stack_episodes
from datagen.setpoints import make_setpoints, reachable_range


def _band(s, spt, reach):
    """DESIGN §6 band reward per step: 1 where |s - sp| <= 0.05 * (2 reach), else 0.1; mean over batch and cells."""
    return np.where(np.abs(s - spt) <= 0.1 * reach, 1.0, 0.1).mean(axis=(0, 2, 3))


@pytest.mark.parametrize("topology", ["independent", "diffusion", "random", "mimo"])
def test_reachable_range_is_dc_row_abs_sum(topology):
    plant = make_plant(topology, 4, "first-order", rng=0)
    A, B, C = plant.Abar.toarray(), plant.Bbar.toarray(), plant.Cbar.toarray()
    G = C @ np.linalg.solve(np.eye(plant.n_x) - A, B)
    reach = reachable_range(plant)
    np.testing.assert_allclose(reach.ravel(), np.abs(G).sum(axis=1), rtol=1e-10)
    # the constant action sign(G[k]) holds cell k at +reach_k at steady state
    k = 5
    s = plant.output(plant.steady_state(np.sign(G[k]).reshape(1, 4, 4))).ravel()
    assert s[k] == pytest.approx(reach.ravel()[k], rel=1e-10)


@pytest.mark.parametrize("topology", ["independent", "diffusion", "random", "mimo"])
def test_setpoints_within_reach_and_shaped(topology):
    plant = make_plant(topology, 8, "gain", rng=1)
    reach, T = reachable_range(plant), 40
    rng = np.random.default_rng(0)
    assert not make_setpoints("zero", plant, 3, T, rng).any()
    const = make_setpoints("constant", plant, 3, T, rng)
    vary = make_setpoints("varying", plant, 3, T, rng)
    for spt in (const, vary):
        assert spt.shape == (3, T + 1, 8, 8)
        assert np.all(np.abs(spt) <= 0.9 * reach + 1e-12)
        assert np.abs(spt).max() > 0.1 * reach.min()  # not trivially small
    assert np.all(const == const[:, :1])  # held for the episode
    assert not np.allclose(const[0], const[1])  # random per episode
    dt_step = np.abs(np.diff(vary, axis=1)).mean()
    assert 0 < dt_step < 0.3 * np.abs(vary - vary.mean(axis=1, keepdims=True)).mean()  # smooth in time (white: ~1.1)


def test_setpoints_smooth_in_space_for_independent():
    plant = make_plant("independent", 16, "gain", rng=0)
    z = make_setpoints("constant", plant, 4, 2, np.random.default_rng(0))[:, 0] / (0.9 * reachable_range(plant))
    neighbour = np.abs(np.diff(z, axis=2)).mean()
    spread = np.abs(z - z.mean(axis=(1, 2), keepdims=True)).mean()
    assert neighbour < 0.45 * spread  # white noise gives ~1.1; a period-16 sinusoid 0.39


def test_random_and_smooth_actions():
    rng = np.random.default_rng(0)
    a = random_actions(rng, 400, 8, input_block=2)
    assert a.shape == (400, 8, 8) and a.min() >= -1 and a.max() <= 1
    assert np.all(a[:, 0::2, 0::2] == a[:, 1::2, 1::2])  # drawn on the 4x4 input-block grid
    assert a.std() == pytest.approx(1 / np.sqrt(3), rel=0.05)
    lag1 = lambda x: np.corrcoef(x[:-1].ravel(), x[1:].ravel())[0, 1]  # noqa: E731
    assert abs(lag1(a)) < 0.05
    s = smooth_actions(rng, 400, 8, input_block=1, sigma=3.0)
    assert s.min() >= -1 and s.max() <= 1 and lag1(s) > 0.9
    assert s.std() == pytest.approx(1 / np.sqrt(3), rel=0.15)


@pytest.mark.parametrize("topology,family,block", [("independent", "first-order", 1), ("diffusion", "second-order", 1),
                                                   ("random", "gain", 2), ("mimo", "first-order", 1)])
def test_oracle_is_least_squares_one_step_inverse(topology, family, block):
    plant = make_plant(topology, 8, family, block=block, rng=2)
    rng = np.random.default_rng(1)
    x = plant.reset(6, rng)
    target = make_setpoints("varying", plant, 6, 3, rng)[:, 1]
    a = oracle_action(plant, x, target, clip=False)
    CB = (plant.Cbar @ plant.Bbar).toarray()
    r = (target.reshape(6, -1) - (plant.Cbar @ plant.Abar @ x.T).T)
    ref = np.linalg.lstsq(CB, r.T, rcond=None)[0].T
    np.testing.assert_allclose(a.reshape(6, -1), ref, rtol=1e-7, atol=1e-9)
    if topology != "mimo":  # square, invertible CB: where unclipped actions are in range, s_{t+1} lands on target
        _, s1 = plant.step(x, np.clip(a, -1, 1))
        feasible = np.abs(a) <= 1
        if block == 1:
            np.testing.assert_allclose(s1[feasible], target[feasible], atol=1e-10)
        assert np.abs(s1 - target).mean() < np.abs(plant.output(x) - target).mean()


@pytest.mark.parametrize("scenario", ["zero", "constant"])
def test_oracle_reaches_band_reward_one(scenario):
    plant = make_plant("independent", 8, "gain", rng=3)
    reach, T, B = reachable_range(plant), 60, 16
    rng = np.random.default_rng(4)
    spt = make_setpoints(scenario, plant, B, T, rng)
    x0 = plant.reset(B, rng)
    states, actions = rollout(plant, x0, T, setpoints=spt)
    assert not actions[:, 0].any()  # a_0 = 0, the shared probe step
    reward = _band(states, spt, reach)
    # From t = 1 on the oracle moves every cell as far as |a| <= 1 allows; each cell is within the band
    # once the bound stops binding (at most ~25 steps for a pole at 1 rad/s, dt = 0.1) and stays there.
    settle = np.argmax(reward == 1.0)
    assert 0 < settle <= 30 and np.all(reward[settle:] == 1.0)
    assert reward[2:].mean() >= 0.9
    err = np.abs(states - spt).max(axis=(0, 2, 3))
    assert np.all(np.diff(err[2:]) <= 1e-12)  # the worst cell's error never grows
    # where the bound does not bind, the next output lands on the setpoint exactly
    free = np.abs(actions[:, 1:]) < 1
    np.testing.assert_allclose(states[:, 2:][free], spt[:, 2:][free], atol=1e-10)


def test_setpoint_policy_episode_and_noise():
    plant = make_plant("diffusion", 8, "first-order", rng=0)
    rng = np.random.default_rng(0)
    eps = [draw_episode("setpoint", plant, 30, rng, scenario="varying", noise=0.3, input_block=2) for _ in range(4)]
    batch = stack_episodes(eps)
    assert batch["setpoints"].shape == (4, 31, 8, 8) and batch["noise"].shape == (4, 30, 8, 8)
    assert batch["noise"].std() == pytest.approx(0.3, rel=0.15)
    states, actions = rollout(plant, plant.reset(4, rng), 30, **batch)
    assert not actions[:, 0].any() and actions.min() >= -1 and actions.max() <= 1
    _, quiet = rollout(plant, plant.reset(4, np.random.default_rng(9)), 30, setpoints=batch["setpoints"])
    assert np.abs(actions - quiet).mean() > 0.05  # exploration noise changes the actions
    with pytest.raises(ValueError, match="unknown policy"):
        draw_episode("greedy", plant, 5, rng)


def test_noise_low_scales_each_runs_noise_to_a_level_between_low_and_noise(tmp_path):
    """``noise_low``: a run's setpoints and the pattern of its noise are those of a run without it (drawn first),
    the noise scaled by one factor per run in [low / noise, 1]; a file generated with it holds quiet and loud
    runs, and a level outside [0, noise] is refused."""
    from datagen.errors import InputError
    from datagen.generate import GenerateConfig, generate

    plant = make_plant("diffusion", 8, "first-order", rng=0)
    base = [draw_episode("setpoint", plant, 30, np.random.default_rng(r), scenario="varying", noise=0.3)
            for r in range(12)]
    low = [draw_episode("setpoint", plant, 30, np.random.default_rng(r), scenario="varying", noise=0.3, noise_low=0.0)
           for r in range(12)]
    factors = []
    for b, m in zip(base, low):
        np.testing.assert_array_equal(b["setpoints"], m["setpoints"])
        f = m["noise"] / b["noise"]
        assert np.allclose(f, f.flat[0]) and 0.0 <= f.flat[0] <= 1.0
        factors.append(f.flat[0])
    assert min(factors) < 0.3 and max(factors) > 0.7  # quiet runs and loud ones
    same = draw_episode("setpoint", plant, 30, np.random.default_rng(0), scenario="varying", noise=0.3, noise_low=None)
    np.testing.assert_array_equal(same["noise"], base[0]["noise"])
    kw = dict(topology="diffusion", family="first-order", grid=4, runs=4, plants=1, steps=5, policy="setpoint")
    with pytest.raises(InputError, match=r"noise-low must be in \[0, noise = 0.3\], got 0.5"):
        generate(GenerateConfig(out=str(tmp_path / "bad.h5"), noise_low=0.5, **kw))
    with pytest.raises(InputError, match="the random policy has none"):
        generate(GenerateConfig(out=str(tmp_path / "bad.h5"), noise_low=0.1, **dict(kw, policy="random")))
    assert not (tmp_path / "bad.h5").exists()


def test_rescale_actions_are_multiples_of_the_last_action_or_fresh():
    """``rescale``: every step is either ``clip(λ a_{t-1}, -1, 1)`` with one λ in [-2, 2] for the whole grid, or a
    fresh uniform action (at t = 0 and about 30% of steps); input blocks repeat; same seed, same actions."""
    from datagen.policies import RESCALE_FACTOR, RESCALE_FRESH, rescale_actions

    a = rescale_actions(np.random.default_rng(4), 400, 6, input_block=2)
    assert a.dtype == np.float32 and a.shape == (400, 6, 6) and np.abs(a).max() <= 1.0
    assert np.array_equal(a[:, ::2, ::2], a[:, 1::2, 1::2])
    multiple = []
    for t in range(1, 400):
        prev, cur = a[t - 1].ravel(), a[t].ravel()
        free = np.abs(prev) > 1e-3
        if not free.any():  # a run of small factors: the last action is ~0, and so is any multiple of it
            multiple.append(bool(np.abs(cur).max() < 1e-2))
            continue
        lam = np.median(cur[free] / prev[free])
        is_multiple = abs(lam) <= RESCALE_FACTOR and np.allclose(cur, np.clip(lam * prev, -1, 1), atol=1e-6)
        multiple.append(is_multiple)
    assert abs((1 - np.mean(multiple)) - RESCALE_FRESH) < 0.08
    assert np.array_equal(a, rescale_actions(np.random.default_rng(4), 400, 6, input_block=2))
    ep = draw_episode("rescale", make_plant("mimo", 4, "gain", rng=0), 20, np.random.default_rng(1))
    assert set(ep) == {"actions"} and ep["actions"].shape == (20, 4, 4)
