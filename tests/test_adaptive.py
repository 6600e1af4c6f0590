"""Plant-blind controllers (eval.adaptive) and the README renderer of issue 18's measurement."""

import json
from pathlib import Path

import numpy as np
import pytest

from eval.adaptive import ProbeController, RLSController
from eval.baselines import OracleController, ZeroController
from eval.closedloop import heldout_plants, run_closed_loop

ROOT = Path(__file__).resolve().parent.parent


def test_probe_then_delegate():
    ctl = ProbeController(ZeroController(), amplitude=0.5, steps=2)
    ctl.reset(3)
    z = np.zeros((3, 2, 2), np.float32)
    assert np.all(ctl.act(z, z, z, z) == 0.5) and np.all(ctl.act(z, z, z, z) == 0.5)
    assert np.all(ctl.act(z, z, z, z) == 0.0)
    ctl.reset(3)
    assert np.all(ctl.act(z, z, z, z) == 0.5)
    with pytest.raises(ValueError):
        ProbeController(ZeroController(), amplitude=0.0)


def test_rls_knows_nothing_and_tracks_random_cells_of_either_sign():
    assert not hasattr(RLSController, "for_plant")
    plants = heldout_plants("independent", 4, "random", n=2, seed=1, cell_options={"feedthrough": 0.3})
    rls = run_closed_loop(RLSController(), plants, "constant", episodes=8, T=50, seed=1)
    orc = run_closed_loop(OracleController(), plants, "constant", episodes=8, T=50, seed=1)
    zero = run_closed_loop(ZeroController(), plants, "constant", episodes=8, T=50, seed=1)
    assert rls.median_band_reward >= 0.85 * orc.median_band_reward
    assert rls.median_band_reward > zero.median_band_reward + 0.2


def test_rls_is_scale_and_sign_equivariant():
    """Scaling a cell's outputs by -50 (gain sign and size) leaves RLS's actions unchanged."""
    rng = np.random.default_rng(0)
    s_hist = rng.normal(size=(6, 2, 3, 3)).cumsum(0)
    sp = rng.normal(size=(2, 3, 3))
    out = []
    for k in (1.0, -50.0):
        ctl, a_prev = RLSController(), np.zeros((2, 3, 3), np.float32)
        acts = []
        for t in range(1, 6):
            a = ctl.act(k * s_hist[t - 1], a_prev, k * s_hist[t], k * sp)
            acts.append(a)
            a_prev = a
        out.append(np.array(acts))
    np.testing.assert_allclose(out[0], out[1], atol=1e-4)


def test_render_random_family_reads_the_committed_json():
    from eval.random_family import render_random_family

    path = ROOT / "data/results/random_family.json"
    if not path.exists():
        pytest.skip("data/results/random_family.json not committed yet")
    data = json.loads(path.read_text())
    md = render_random_family(data)
    for sc, rows in data["scenarios"].items():
        for name, v in rows.items():
            assert f"| {name} |" in md and f"{v['mean']:.3f} ({v['ratio']:.2f}" in md
    assert data["protocol"]["split"] == "test" and "git_commit" in data and "versions" in data


def test_render_random_family_says_whether_a_shortfall_to_pid_is_inside_the_intervals():
    """Below PID in a scenario, the reading says in how many the two 95% intervals overlap, and names the
    controller's estimator; the target is "not met" by the medians, and with a paired interval in all three
    scenarios a second reading applies the grid's rule: below PID only where that interval lies wholly below 1."""
    from eval.random_family import render_random_family

    def row(mean, lo, hi):
        return {"mean": mean, "ratio": mean / 0.8, "ratio_ci95": [lo, hi], "ci95": [0, 1]}

    scen = {sc: {"ddpm (no plant knowledge)": row(0.76, 0.94, 0.96), "pid (sign, reach given)": row(0.74, 0.91, 0.94),
                 "oracle": row(0.8, 1, 1)} for sc in ("zero", "varying")}
    scen["constant"] = {"ddpm (no plant knowledge)": row(0.74, 0.92, 0.935), "pid (sign, reach given)": row(0.75, 0.93, 0.95),
                        "oracle": row(0.8, 1, 1)}
    data = {"scenarios": scen, "setting": {"normalisation": {"norm": "true", "estimator": "eval.adaptive.exact_estimator(3)"}},
            "protocol": {"split": "test", "plant_seed": 2, "episode_seed": 2, "plants": 8, "episodes": 16, "T": 50,
                         "training_seeds": 3}}
    md = render_random_family(data)
    assert "at least as good as PID given the sign in 2 of 3 scenarios; below it in constant, with overlapping 95% " \
           "intervals in 1 of 1." in md
    assert "control through exact_estimator(3)" in md and "test split): not met." in md
    scen["constant"]["ddpm (no plant knowledge)"]["ratio_ci95"] = [0.90, 0.925]
    assert "overlapping 95% intervals in 0 of 1." in render_random_family(data)
    data["paired"] = {"constant": {"pid (sign, reach given)": {"ratio": 0.99, "ratio_ci95": [0.97, 1.01]}},
                      "zero": {"pid (sign, reach given)": {"ratio": 1.02, "ratio_ci95": [1.01, 1.03]}}}
    md = render_random_family(data)
    assert "On the same episodes in constant, DDPM / PID = 0.990 [0.970, 1.010] (paired 95% interval), which " \
           "includes 1." in md and "in zero, DDPM / PID" not in md  # only where DDPM is below PID
    assert "not met by the medians" not in md  # no paired interval in varying: no second reading
    data["paired"]["varying"] = {"pid (sign, reach given)": {"ratio": 1.02, "ratio_ci95": [1.01, 1.03]}}
    assert "test split): not met by the medians; by the grid's rule (not below PID beyond the paired 95% " \
           "interval of DDPM / PID), met." in render_random_family(data)
    data["paired"]["constant"]["pid (sign, reach given)"]["ratio_ci95"] = [0.97, 0.995]
    md = render_random_family(data)
    assert "(paired 95% interval), entirely below 1." in md and "interval of DDPM / PID), not met." in md


# -- per-cell normalisation (issue 18: NormalisedController, GainEstimator, normalised_windows) ---------------


def _random_ddpm_run(path, history=2):
    """A run folder with random tiny-preset weights and history channels (what it computes is irrelevant)."""
    import torch
    from diffusers import DDPMScheduler

    from diffusion.data import channel_names
    from diffusion.presets import make_unet
    from diffusion.run import save_run

    channels = channel_names(history)
    torch.manual_seed(0)
    unet = make_unet("tiny", len(channels), 8)
    meta = {"mode": "fixed-target", "channels": list(channels), "known": [c for c in channels if c != "a"],
            "grid": 8, "preset": "tiny", "norm": {"mean": [0.0] * len(channels), "std": [0.5] * len(channels)},
            "target": "s_next", "noisy_target_max_ratio": 0.5, "step_p95": 0.05, "history": history, "seed": 0,
            "step": 0, "config": {}, "versions": {}}
    return save_run(path, unet, DDPMScheduler(num_train_timesteps=50, beta_end=0.2), meta)


def _stream(steps=6, B=2, seed=0):
    rng = np.random.default_rng(seed)
    s = rng.normal(0, 0.4, (steps + 1, B, 8, 8)).cumsum(0).astype(np.float32)
    a = rng.uniform(-1, 1, (steps, B, 8, 8)).astype(np.float32)
    sp = rng.normal(0, 0.4, (B, 8, 8)).astype(np.float32)
    return s, a, sp


def test_normalised_path_on_a_unit_gain_cell_is_the_inner_controller(tmp_path):
    """Gain +1: the wrapper (history refilled from its own buffer) gives the DDPM's own actions to 1e-6."""
    from diffusion import DiffusionController
    from eval.adaptive import FixedGain, NormalisedController

    run = _random_ddpm_run(tmp_path / "h2")
    plain = DiffusionController.from_pretrained(run, steps=3, seed=4)
    wrapped = NormalisedController(DiffusionController.from_pretrained(run, steps=3, seed=4), FixedGain(1.0),
                                   probe_steps=0)
    s, a, sp = _stream()
    plain.reset(2), wrapped.reset(2)
    for t in range(1, 6):
        a1 = plain.act(s[t - 1], a[t - 1], s[t], sp)
        a2 = wrapped.act(s[t - 1], a[t - 1], s[t], sp)
        np.testing.assert_allclose(a2, a1, atol=1e-6)
    assert np.abs(a1).max() > 0.05  # the actions are not trivially zero


class _Linear:
    """Toy plant-blind inner controller: the one-step inverse of a unit-gain cell, ``clip(2 (sp - s))``."""

    history = 0

    def act(self, s_prev, a_prev, s, sp):
        return np.clip(2.0 * (sp - s), -1, 1).astype(np.float32)


def test_sign_flip_of_the_plant_flips_the_action():
    """Same observations, gain -g instead of +g: the action is the negative one; mirrored outputs and
    setpoints with the estimator (it sees -s): the same actions, since the estimate flips with the cell."""
    from eval.adaptive import FixedGain, GainEstimator, NormalisedController

    s, a, sp = _stream(seed=1)
    g = np.random.default_rng(2).uniform(0.1, 10, (2, 8, 8))
    pos, neg = (NormalisedController(_Linear(), FixedGain(k * g), probe_steps=0) for k in (1, -1))
    for t in range(1, 6):
        ap, an = pos.act(s[t - 1], a[t - 1], s[t], sp), neg.act(s[t - 1], a[t - 1], s[t], sp)
        np.testing.assert_allclose(an, -ap, atol=1e-6)
    assert np.abs(ap).max() > 0.1
    one, mirror = NormalisedController(_Linear()), NormalisedController(_Linear())
    for t in range(1, 6):
        a1 = one.act(s[t - 1], a[t - 1], s[t], sp)
        a2 = mirror.act(-s[t - 1], a[t - 1], -s[t], -sp)
        np.testing.assert_allclose(a2, a1, atol=1e-5)
    assert np.any(a1 != 0.5)  # past the probe


def test_gain_estimator_recovers_the_dc_gain_of_random_cells_against_python_control():
    """Order <= 2 cells are exactly ARX(2, 2): after 20 steps of random actions the estimate is python-control's
    DC gain (sign and size, |g| from 0.07 to 20) to 1e-4 relative; and it scales with the outputs."""
    import control

    from datagen.random_cells import RandomCellOptions, random_cell_systems
    from eval.adaptive import GainEstimator

    opts = RandomCellOptions(max_order=2, gain_range=(0.07, 20.0), sign="mixed")
    systems = random_cell_systems(32, 0.1, np.random.default_rng(3), opts)
    g = np.array([float(np.squeeze(control.dcgain(sys))) for sys in systems])
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, (32, 25))
    u[:, 0] = 0.0
    # each cell starts at rest at the steady state of the constant action 0.3 (as plant.reset does): from zero
    # state, the response to u - 0.3 plus the steady output g * 0.3
    y = np.stack([control.forced_response(sys, U=u[k] - 0.3).outputs for k, sys in enumerate(systems)])
    y = y + (g * 0.3)[:, None]
    for k_scale in (1.0, -50.0):
        est = GainEstimator(gain_range=(1e-3, 1e3), p0=1e10)
        for t in range(1, 25):
            est.update(k_scale * y[:, t - 1], u[:, t - 1], k_scale * y[:, t])
        np.testing.assert_allclose(est.gain(), k_scale * g, rtol=1e-4)
    assert (g < 0).any() and (g > 0).any() and np.abs(g).max() / np.abs(g).min() > 10


def test_exact_estimator_recovers_the_gain_of_order_3_cells_with_feedthrough():
    """``exact_estimator(3)`` (ARX(3, 4)) recovers every cell's DC gain (python-control's, through ``dc_gain``)
    to 1 % (the RLS prior's ridge on cells with several slow poles) on order-3 ``random`` cells, half of them
    with feedthrough, after 60 steps of random actions from the plant's own reset; the default ARX(2, 2)
    misses some of those cells by more than 10 %. Until the larger model has 7 equations (call 10) it answers
    with the ARX(2, 2) estimate."""
    from datagen.setpoints import dc_gain
    from eval.adaptive import GainEstimator, exact_estimator
    from eval.closedloop import heldout_plants

    co = {"max_order": 3, "gain_range": [0.07, 20.0], "sign": "mixed", "feedthrough": 0.5}
    plant = heldout_plants("independent", 8, "random", n=1, seed=3, cell_options=co)[0]
    g = np.diag(dc_gain(plant)).reshape(8, 8)
    rng = np.random.default_rng(0)
    x = plant.reset(2, rng)
    s_prev = plant.output(x)
    a_prev = np.zeros_like(s_prev)
    x, s = plant.step(x, a_prev)  # the closed loop's shared first step a_0 = 0: the first call sees s_0, a_0, s_1
    exact, arx22 = exact_estimator(3, gain_range=(1e-3, 1e3)), GainEstimator(gain_range=(1e-3, 1e3))
    for call in range(1, 61):
        for est in (exact, arx22):
            est.update(s_prev, a_prev, s)
        if call in (2, 9):
            np.testing.assert_array_equal(exact.gain(), arx22.gain())
        a = rng.uniform(-1, 1, s.shape)
        x, s_next = plant.step(x, a)
        s_prev, s, a_prev = s, s_next, a
    np.testing.assert_allclose(exact.gain(), np.broadcast_to(g, (2, 8, 8)), rtol=1e-2)
    assert (np.abs(arx22.gain() / g - 1) > 0.1).any()
    assert (g < 0).any() and (g > 0).any()


def test_training_windows_are_the_windows_the_controller_feeds_its_model():
    """``normalised_windows`` (training) and ``NormalisedController`` (closed loop) give the inner model the
    same normalised channels, history included, on the same run."""
    from eval.adaptive import GainEstimator, NormalisedController, normalised_windows

    H = 2
    s, a, _ = _stream(steps=8, B=3, seed=5)
    S, A = s.transpose(1, 0, 2, 3), a.transpose(1, 0, 2, 3)  # (R, T+1, N, N), (R, T, N, N)
    ws, wa = normalised_windows(S, A, H, estimator=GainEstimator())
    per_run = 8 - 1 - H

    class Recorder:
        history = H

        def __init__(self):
            self._past, self.seen = [], []

        def reset(self, batch=None):
            self._past = []

        def act(self, s_prev, a_prev, s_, sp):
            self.seen.append((s_prev, a_prev, s_, sp, list(self._past)))
            return np.zeros_like(s_)

    rec = Recorder()
    ctl = NormalisedController(rec, GainEstimator(), probe_steps=1)
    ctl.reset(3)
    for t in range(1, 8):
        ctl.act(s[t - 1], a[t - 1], s[t], s[t + 1])  # setpoint = the hindsight target s_{t+1}
    for j, t in enumerate(range(1 + H, 8)):
        s_prev, a_prev, s_t, sp, past = rec.seen[t - 2]  # call t; the first (probe) call never reaches it
        w_s, w_a = ws[np.arange(3) * per_run + j], wa[np.arange(3) * per_run + j]  # s_{t-3} ... s_{t+1}
        np.testing.assert_allclose(s_prev, w_s[:, H], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s_t, w_s[:, H + 1], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(sp, w_s[:, H + 2], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a_prev, w_a[:, H], atol=1e-7)
        for k in range(2, H + 2):  # history channel k: s_{t-k}, a_{t-k}, newest last in the buffer
            ps, pa = past[-(k - 1)]
            np.testing.assert_allclose(ps, w_s[:, H + 1 - k], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(pa, w_a[:, H + 1 - k], atol=1e-7)


def test_opening_windows_are_the_windows_the_controller_feeds_its_model_at_its_first_calls(tmp_path):
    """``normalised_windows(first=1)``: the opening steps' windows (history before the run's start) equal the
    window ``DiffusionController.window`` builds inside ``NormalisedController`` at those calls, padding included,
    and the later windows are those of the default ``first``."""
    from diffusion import DiffusionController
    from diffusion.data import channel_names
    from eval.adaptive import NormalisedController, exact_estimator, normalised_windows

    H, T, B = 4, 9, 3
    s, a, _ = _stream(steps=T, B=B, seed=7)
    S, A = s.transpose(1, 0, 2, 3), a.transpose(1, 0, 2, 3)
    ws, wa = normalised_windows(S, A, H, estimator=exact_estimator(3), first=1)
    late_s, late_a = normalised_windows(S, A, H, estimator=exact_estimator(3))
    per_run = T - 1
    assert ws.shape == (B * per_run, H + 3, 8, 8) and late_s.shape == (B * (T - 1 - H), H + 3, 8, 8)
    w_s, w_a = ws.reshape(B, per_run, H + 3, 8, 8), wa.reshape(B, per_run, H + 2, 8, 8)
    np.testing.assert_array_equal(w_s[:, H:], late_s.reshape(B, T - 1 - H, H + 3, 8, 8))
    np.testing.assert_array_equal(w_a[:, H:], late_a.reshape(B, T - 1 - H, H + 2, 8, 8))

    class Recording(DiffusionController):
        def act(self, s_prev, a_prev, s_, sp):
            self.seen.append(self.window(s_prev, a_prev, s_, sp))
            return np.zeros_like(s_)

    inner = Recording.from_pretrained(_random_ddpm_run(tmp_path / "h4", history=H), steps=2, seed=0)
    inner.seen = []
    ctl = NormalisedController(inner, exact_estimator(3), probe_steps=1)
    ctl.reset(B)
    for t in range(1, T):
        ctl.act(s[t - 1], a[t - 1], s[t], s[t + 1])  # setpoint = the hindsight target s_{t+1}
    names = channel_names(H)
    for t in range(2, T):  # call t (the first call is the probe's): window j = t - 1
        win, j = inner.seen[t - 2], t - 1
        want = {"s_prev": w_s[:, j, H], "s": w_s[:, j, H + 1], "s_next": w_s[:, j, H + 2], "a_prev": w_a[:, j, H]}
        for k in range(2, H + 2):
            want[f"s_prev{k}"], want[f"a_prev{k}"] = w_s[:, j, H + 1 - k], w_a[:, j, H + 1 - k]
        for c, v in want.items():
            np.testing.assert_allclose(win[:, names.index(c)], v, rtol=1e-5, atol=1e-6, err_msg=f"t={t} {c}")
    assert not w_a[:, 0, :H].any() and (w_s[:, 0, :H + 1] == w_s[:, 0, H:H + 1]).all()  # padding at t = 1


def test_render_random_family_validation_reads_the_committed_json():
    from eval.random_family import render_random_family_validation

    data = json.loads((ROOT / "data/results/random_family_validation.json").read_text())
    md = render_random_family_validation(data)
    assert data["split"]["name"] == "validation" and "not test results" in md
    for r in data["rows"]:
        assert f"| {r['variant']} |" in md
        assert " | ".join(f"{v:.2f}" for v in r["ratio_to_oracle"].values()) in md
    assert f"Chosen: {data['chosen']['variant']}" in md


def test_validation_line_gives_both_means_when_the_chosen_variant_is_not_the_best():
    """A choice the rule makes against the best line (a tuned constant left out) shows both means, to 4 places."""
    from eval.random_family import render_random_family_validation

    row = lambda v, r, what="GainEstimator (plant-blind)": {"variant": v, "what": what, "size": "4 x 8",  # noqa: E731
                                                             "ratio_to_oracle": {"zero": r, "constant": r}}
    data = {"split": {"name": "validation", "plant_seed": 1, "episode_seed": 1},
            "rows": [row("k5", 0.939), row("amp", 0.9393)], "chosen": {"variant": "k5", "why": "no tuned constant"}}
    md = render_random_family_validation(data)
    assert "Best plant-blind DDPM variant: amp" in md
    assert "Chosen: k5 (mean ratio 0.9390, against 0.9393 for amp) (no tuned constant)." in md
    data["chosen"]["variant"] = "amp"
    assert "Chosen: amp (no tuned constant)." in render_random_family_validation(data)


# --- sign-aware wrapper (issue 16: a DDPM that follows a gain flip) ------------------------------------


class _Inverse:
    """Toy plant-blind positive-gain controller: the one-step inverse of ``s' = 0.8 s + 0.4 u``."""

    history = 0

    def act(self, s_prev, a_prev, s, sp):
        return np.clip((sp - 0.8 * s) / 0.4, -1, 1).astype(np.float32)


def _toy_loop(ctl, T=40, K=15, seed=0, flip_share=0.5):
    """Closed loop on cells ``s' = 0.8 s + 0.4 g u`` (g in [0.5, 2]); a share of the cells' g -> -g at step K."""
    rng = np.random.default_rng(seed)
    g = rng.uniform(0.5, 2, (2, 8, 8))
    flip = rng.random((2, 8, 8)) < flip_share
    sp = rng.uniform(-0.5, 0.5, (2, 8, 8)).astype(np.float32)
    s_prev = a_prev = s = np.zeros_like(sp)
    ctl.reset(2)
    S, A, signs = [], [], []
    for t in range(T):
        a = ctl.act(s_prev, a_prev, s, sp)
        s_next = (0.8 * s + 0.4 * np.where(flip & (t >= K), -g, g) * a).astype(np.float32)
        S.append(s), A.append(a)
        if hasattr(ctl, "estimator"):
            signs.append(ctl.estimator.sign())
        s_prev, a_prev, s = s, a, s_next
    return np.array(S), np.array(A), np.array(signs), flip, sp


def test_sign_mirror_on_a_positive_plant_gives_the_ddpm_own_actions_exactly(tmp_path):
    """Positive cells (no flip): the wrapped DDPM (history 2, buffer refilled by the wrapper) acts exactly
    as the DDPM alone on the same closed-loop observations, and the sign estimate never leaves +1."""
    from diffusion import DiffusionController
    from eval.sign import SignMirrorController

    run = _random_ddpm_run(tmp_path / "h2")
    plain = DiffusionController.from_pretrained(run, steps=3, seed=4)
    wrapped = SignMirrorController(DiffusionController.from_pretrained(run, steps=3, seed=4))
    S, A, _, _, sp = _toy_loop(plain, T=8, flip_share=0.0)  # the DDPM's own closed loop
    wrapped.reset(2)
    zero = np.zeros_like(sp)
    for t in range(8):
        a2 = wrapped.act(S[t - 1] if t else zero, A[t - 1] if t else zero, S[t], sp)
        np.testing.assert_array_equal(a2, A[t])
        assert np.all(wrapped.estimator.sign() == 1)
    assert np.abs(A).max() > 0.05


def test_sign_mirror_follows_a_gain_flip_within_three_steps():
    """Half the cells flip sign at K = 15: their sign estimate is -1 from K + 2 on (the others stay +1), the
    wrapper's actions there are the negatives of the inner's on mirrored inputs, and they are back at the
    setpoint, where the inner alone runs away."""
    from eval.sign import SignMirrorController

    K = 15
    S, A, sg, flip, sp = _toy_loop(SignMirrorController(_Inverse()), K=K)
    assert np.all(sg[:K + 1] == 1)
    assert np.all(sg[K + 2:][:, flip] == -1) and np.all(sg[:, ~flip] == 1)
    inner = _Inverse()
    for t in range(K + 3, 40):
        np.testing.assert_allclose(A[t][flip], -inner.act(S[t - 1], -A[t - 1], S[t], sp)[flip], atol=1e-6)
    err = np.abs(S - sp)
    assert err[-5:][:, flip].max() < 0.1  # recovered
    S0, _, _, _, _ = _toy_loop(_Inverse_reset(), K=K)
    assert np.abs(S0[-1] - sp)[flip].min() > 0.5  # the plain inner does not


def test_flip_test_decides_a_gain_flip_from_the_first_output_after_it():
    """With the one-step flip test the flipped cells' sign is -1 from K + 1 (one step before the forgetting
    alone, K + 2), no other cell ever leaves +1, and the flipped cells are back at the setpoint one step sooner."""
    from eval.sign import SignEstimator, SignMirrorController

    K = 15
    S, A, sg, flip, sp = _toy_loop(SignMirrorController(_Inverse(), SignEstimator(flip_test=0.5)), K=K)
    S0, _, sg0, _, _ = _toy_loop(SignMirrorController(_Inverse()), K=K)
    moved = flip & (np.abs(A[K]) >= 0.05)  # flipped cells whose action at K carries sign information
    assert np.all(sg[:K + 1] == 1) and np.all(sg[K + 2:][:, flip] == -1) and np.all(sg[:, ~flip] == 1)
    assert moved.sum() > 10 and np.all(sg[K + 1][moved] == -1)
    assert np.all(sg0[K + 1][flip] == 1)  # without the test: one step later
    err, err0 = np.abs(S - sp)[:, flip], np.abs(S0 - sp)[:, flip]
    assert err[K + 2].mean() < 0.5 * err0[K + 2].mean()  # s_{K+2}: the test's cells are already heading back
    assert err[-5:].max() < 0.1


def test_flip_test_fires_rarely_on_noisy_positive_cells():
    """Positive cells under an output disturbance of 1% of the setpoint range, 40 steps x 128 cells x 5 seeds:
    the sign estimate is wrong in under 1% of the cell-steps, and the flip test adds under a fifth to the
    forgetting estimator's own wrong share."""
    from eval.sign import SignEstimator

    share = {}
    for ft in (None, 0.5):
        wrong = []
        for seed in range(5):
            rng = np.random.default_rng(seed)
            g = rng.uniform(0.5, 2, (2, 8, 8))
            sp = rng.uniform(-0.5, 0.5, (2, 8, 8))
            est, inner = SignEstimator(flip_test=ft), _Inverse()
            s_prev = a_prev = s = np.zeros_like(sp)
            for t in range(40):
                est.update(s_prev, a_prev, s)
                wrong.append(est.sign() != 1)
                a = inner.act(s_prev, a_prev, s, sp) if t else np.full_like(sp, 0.5)
                s_prev, a_prev, s = s, a, 0.8 * s + 0.4 * g * a + 0.01 * rng.standard_normal(sp.shape)
        share[ft] = float(np.mean(wrong))
    assert share[0.5] < 0.01 and share[0.5] < 1.2 * share[None]
    with pytest.raises(ValueError, match="flip test"):
        SignEstimator(flip_test=0)


def _Inverse_reset():
    c = _Inverse()
    c.reset = lambda batch=None: None
    return c


def test_sign_estimator_is_scale_invariant_and_checks_its_arguments():
    from eval.sign import SignEstimator, SignMirrorController

    S, A, sg, flip, sp = _toy_loop(SignMirrorController(_Inverse()), K=15)
    for k in (1e-3, 1e3):
        est = SignEstimator()
        out = []
        for t in range(1, 40):
            est.update(k * S[t - 1], A[t - 1], k * S[t])
            out.append(est.sign())
        ref = SignEstimator()
        ref_out = []
        for t in range(1, 40):
            ref.update(S[t - 1], A[t - 1], S[t])
            ref_out.append(ref.sign())
        np.testing.assert_array_equal(np.array(out), np.array(ref_out))
    with pytest.raises(ValueError, match="forgetting"):
        SignEstimator(lam=0)
    with pytest.raises(RuntimeError):
        SignEstimator().sign()


def _random_family_script():
    """``scripts/random_family.py`` as a module (it is a script, not part of a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("_rf", ROOT / "scripts" / "random_family.py")
    rf = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rf)
    return rf


def test_normalised_training_file_of_two_sources_is_their_runs_in_order(tmp_path):
    """scripts/random_family.py --mix-constant: the training file holds each source's normalised runs, in order."""
    import h5py

    from datagen.generate import GenerateConfig, generate

    rf = _random_family_script()
    srcs = []
    for seed, scenario in ((0, "varying"), (1, "constant")):
        srcs.append(tmp_path / f"{scenario}.h5")
        generate(GenerateConfig(out=str(srcs[-1]), seed=seed, single_file=True,
                                **(rf.DATA | {"grid": 4, "runs": 3, "plants": 2, "steps": 12, "scenario": scenario})))
    one = [tmp_path / "a.h5", tmp_path / "b.h5"]
    for src, dst in zip(srcs, one):
        rf.write_normalised([src], dst, "true", 2)
    rf.write_normalised(srcs, tmp_path / "mix.h5", "true", 2)
    with h5py.File(tmp_path / "mix.h5") as m, h5py.File(one[0]) as a, h5py.File(one[1]) as b:
        for key in ("states", "actions", "windows"):
            assert np.array_equal(m[key][...], np.concatenate([a[key][...], b[key][...]]))
        assert m["windows"].shape[0] == 2 * a["windows"].shape[0] > 0
        assert json.loads(m.attrs["normalised"])["source"] == ["varying.h5", "constant.h5"]


def test_random_family_refuses_options_raw_windows_cannot_take_before_any_work(tmp_path, capsys):
    """scripts/random_family.py: --opening or --mix-constant with --norm none is exit 2 and one line, no work folder."""
    rf = _random_family_script()
    for flag in (["--opening"], ["--mix-constant", "8"], ["--saturate"]):
        with pytest.raises(SystemExit) as e:
            rf.main(["--norm", "none", *flag, "--work", str(tmp_path / "w"), "--out", str(tmp_path / "o.json")])
        assert e.value.code == 2
        last = capsys.readouterr().err.strip().splitlines()[-1]
        assert flag[0] in last and "--norm" in last
        assert not (tmp_path / "w").exists() and not (tmp_path / "o.json").exists()


def test_saturated_windows_ask_beyond_one_step_reach_and_carry_the_clipped_oracle_action():
    """``saturated_windows`` on real runs of mixed-sign cells with feedthrough: each copy's target, back in the
    cell's units, is one the clipped one-step oracle (``oracle_action`` at the run's true state) answers with
    exactly the copy's action ±1, and unclipped with |a| >= 1; everything else in the window is the original's."""
    from datagen import make_plant
    from datagen.policies import oracle_action
    from datagen.random_cells import RandomCellOptions
    from datagen.setpoints import dc_gain
    from eval.adaptive import normalised_windows, saturated_windows

    N, H, T, R = 4, 2, 9, 3
    plant = make_plant("independent", N, "random", rng=7,
                       cell_options=RandomCellOptions(feedthrough=0.5, gain_range=(0.1, 10.0)))
    gain = np.diag(dc_gain(plant)).reshape(N, N)
    assert np.any(gain < 0) and np.any(np.abs(plant.cell_C[:, 0, -1]) > 0)  # both signs, feedthrough present
    rng = np.random.default_rng(3)
    x = plant.reset(R, rng)
    X, S, A = [x], [plant.output(x)], rng.uniform(-1, 1, (T, R, N, N))
    for t in range(T):
        x, s = plant.step(x, A[t])
        X.append(x), S.append(s)
    S = np.stack(S, axis=1).reshape(R, T + 1, N, N)
    ws, wa = normalised_windows(S, A.transpose(1, 0, 2, 3), H, gain=np.broadcast_to(gain, (R, N, N)))
    per_run = T - 1 - H
    h = (plant.cell_C @ plant.cell_B).reshape(N, N) / gain  # C B: s_{t+1} per unit of a_t
    h = np.broadcast_to(h, ws.shape[:1] + (N, N))
    cs, ca = saturated_windows(ws, wa, h, np.random.default_rng(0), share=1.0)
    assert cs.shape == ws.shape and ca.shape == wa.shape
    np.testing.assert_array_equal(cs[:, :-1], ws[:, :-1])
    np.testing.assert_array_equal(ca[:, :-1], wa[:, :-1])
    assert set(np.unique(ca[:, -1])) == {-1.0, 1.0}
    for j in range(ws.shape[0]):
        r, t = divmod(j, per_run)
        t += 1 + H  # the window's step: it holds s_{t+1} as its last state and a_t as its last action
        target = (cs[j, -1].astype(np.float64) * gain)[None]
        np.testing.assert_array_equal(oracle_action(plant, X[t][r:r + 1], target)[0], ca[j, -1])
        assert np.all(np.abs(oracle_action(plant, X[t][r:r + 1], target, clip=False)) >= 1 - 1e-5)
    # the same windows asked for their own s_{t+1}: the oracle gives back their own actions (the window is the run)
    t0 = 1 + H
    np.testing.assert_allclose(oracle_action(plant, X[t0][:1], (ws[0, -1] * gain)[None], clip=False)[0], wa[0, -1],
                               atol=1e-5)


def test_saturated_training_file_is_the_plain_one_then_its_relabelled_copies(tmp_path):
    """scripts/random_family.py --saturate: the plain file's runs, bit for bit, then copies of about half of them
    whose last action is ±1; the file says so; estimator units are refused."""
    import h5py

    from datagen.generate import GenerateConfig, generate

    rf = _random_family_script()
    src = tmp_path / "varying.h5"
    generate(GenerateConfig(out=str(src), seed=0, single_file=True,
                            **(rf.DATA | {"grid": 4, "runs": 4, "plants": 2, "steps": 12})))
    rf.write_normalised([src], tmp_path / "plain.h5", "true", 2)
    rf.write_normalised([src], tmp_path / "sat.h5", "true", 2, saturate=True)
    with h5py.File(tmp_path / "plain.h5") as p, h5py.File(tmp_path / "sat.h5") as s:
        n = p["states"].shape[0]
        assert 0.3 * n < s["states"].shape[0] - n < 0.7 * n
        for key in ("states", "actions"):
            assert np.array_equal(s[key][:n], p[key][...])
        assert set(np.unique(s["actions"][n:, -1])) == {-1.0, 1.0}
        assert s["windows"].shape[0] == s["states"].shape[0] * (s["states"].shape[1] - 2)
        assert "saturated_windows" in json.loads(s.attrs["normalised"])["saturated"]
    with pytest.raises(ValueError, match="norm='true'"):
        rf.write_normalised([src], tmp_path / "e.h5", "estimator", 2, saturate=True)
    assert not (tmp_path / "e.h5").exists()
