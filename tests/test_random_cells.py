"""The ``random`` cell family (issue 18): distribution, the feedthrough convention against python-control, and
the code that once assumed positive gains and D = 0 (oracle, DC gain, reach, setpoints, bang-bang, PID)."""

import json
import subprocess
import sys

import control
import h5py
import numpy as np
import pytest

from datagen import InputError, make_plant
from datagen.policies import oracle_action
from datagen.random_cells import RandomCellOptions, discretise, random_continuous
from datagen.setpoints import dc_gain, make_setpoints, reachable_range


def _sim(plant, x0, a):
    """Outputs s_0 … s_{T-1} (T, N²) of the batched simulator for one run applying a[t] at step t."""
    S, x = [plant.output(x0)], x0
    for t in range(a.shape[0] - 1):
        x, s = plant.step(x, a[t][None])
        S.append(s)
    return np.concatenate(S).reshape(a.shape[0], -1)


class _Fixed:
    """A bound controller the runner must not rebind (its for_plant would undo the sign-blind gains)."""

    def __init__(self, ctl):
        self.ctl, self.name = ctl, ctl.name if hasattr(ctl, "name") else "c"

    def reset(self, batch):
        self.ctl.reset(batch)

    def act(self, *args):
        return self.ctl.act(*args)


def test_distribution_orders_poles_signs_gains_feedthrough():
    opts = RandomCellOptions(max_order=3, gain_range=(0.07, 20.0), sign="mixed", feedthrough=1 / 6)
    c = random_continuous(600, np.random.default_rng(0), opts)
    assert set(c.order.tolist()) == {1, 2, 3}
    eig = np.linalg.eigvals(c.A)
    assert eig.real.max() < 0  # stable
    complex_cells = np.mean(np.abs(eig.imag).max(axis=1) > 1e-9)
    assert 0.2 < complex_cells < 0.6
    # DC gain D - C A^-1 B equals the drawn gain, either sign, spread log-uniformly over the range
    dc = (c.D - c.C @ np.linalg.solve(c.A, c.B))[:, 0, 0]
    np.testing.assert_allclose(dc, c.gain, rtol=1e-9)
    assert 0.4 < np.mean(c.gain < 0) < 0.6
    assert 0.07 <= np.abs(c.gain).min() and np.abs(c.gain).max() <= 20.0
    assert abs(np.median(np.log(np.abs(c.gain))) - np.log(np.sqrt(0.07 * 20))) < 0.4
    assert 0.11 < np.mean(c.D[:, 0, 0] != 0) < 0.23
    pos = random_continuous(200, np.random.default_rng(1), RandomCellOptions(sign="positive", gain_range=(0.5, 2)))
    assert np.all(pos.gain > 0) and np.all((pos.gain >= 0.5) & (pos.gain <= 2.0))


@pytest.mark.parametrize("feedthrough", [0.0, 0.5])
def test_cells_equal_python_control_forced_response(feedthrough):
    """Each grid cell, simulated by the plant, against python-control on c2d(ss(A, B, C, D)) (1e-9).

    Convention (datagen.random_cells): s_t = C x_t + D a_{t-1}; python-control's y_t = C x_t + D a_t. So
    s_t = y_t - D (a_t - a_{t-1}), and s equals the parallel connection of ss(Ad, Bd, C, 0) and D z^-1.
    """
    N, T, dt, seed = 4, 30, 0.1, 7
    opts = {"feedthrough": feedthrough}
    plant = make_plant("independent", N, "random", dt=dt, rng=seed, cell_options=opts)
    cells = random_continuous(N * N, np.random.default_rng(seed), RandomCellOptions(**opts))
    assert feedthrough == 0 or np.any(cells.D != 0)
    rng = np.random.default_rng(3)
    a = rng.uniform(-1, 1, (T, N, N))
    S = _sim(plant, np.zeros((1, plant.n_x)), a)
    t = np.arange(T) * dt
    for k in range(N * N):
        u = a.reshape(T, -1)[:, k]
        cont = control.ss(cells.A[k], cells.B[k], cells.C[k], cells.D[k])
        disc = control.c2d(cont, dt, method="zoh")
        y = control.forced_response(disc, t, u).outputs
        D = float(cells.D[k, 0, 0])
        held = np.concatenate([[0.0], u[:-1]])
        np.testing.assert_allclose(S[:, k], y - D * (u - held), rtol=1e-9, atol=1e-9 * max(1.0, np.abs(y).max()))
        strict = control.ss(disc.A, disc.B, disc.C, 0, dt)
        delay = control.ss([[0.0]], [[1.0]], [[D]], [[0.0]], dt)
        ref = control.forced_response(control.parallel(strict, delay), t, u).outputs
        np.testing.assert_allclose(S[:, k], ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref).max()))
    assert np.abs(S).max() > 0.05


def test_grid_with_feedthrough_equals_interconnect():
    """A coupled grid of random cells (with feedthrough) against Plant.to_control (python-control interconnect)."""
    N, T = 4, 20
    plant = make_plant("diffusion", N, "random", rng=5, coupling=0.02, rescale_coupling=True,
                       cell_options={"feedthrough": 0.5, "gain_range": (0.2, 2.0)})
    rng = np.random.default_rng(1)
    x0 = plant.reset(1, rng)
    a = rng.uniform(-1, 1, (T, N, N))
    S = _sim(plant, x0, a)
    ref = control.forced_response(plant.to_control(), np.arange(T) * plant.dt, a.reshape(T, -1).T, x0[0]).outputs.T
    np.testing.assert_allclose(S, ref, rtol=1e-9, atol=1e-9 * np.abs(S).max())


def test_discretise_is_c2d():
    cells = random_continuous(5, np.random.default_rng(2), RandomCellOptions(feedthrough=0.0))
    Ad, Bd, Cd, Dd = discretise(cells, 0.04)
    for k in range(5):
        ref = control.c2d(control.ss(cells.A[k], cells.B[k], cells.C[k], cells.D[k]), 0.04, method="zoh")
        np.testing.assert_allclose(Ad[k], ref.A, atol=1e-12)
        np.testing.assert_allclose(Bd[k], ref.B, atol=1e-12)


def test_gain_aware_code_handles_negative_gains_and_feedthrough():
    """dc_gain, reach, setpoints, the oracle, bang-bang and PID on mixed-sign cells with feedthrough."""
    from eval.baselines import BangBangController, PIDController, ZeroController
    from eval.closedloop import run_closed_loop

    N, seed = 6, 11
    opts = RandomCellOptions(feedthrough=0.5, gain_range=(0.1, 10.0))
    plant = make_plant("independent", N, "random", rng=seed, cell_options=opts)
    gain = random_continuous(N * N, np.random.default_rng(seed), opts).gain
    assert np.any(gain < 0) and np.any(gain > 0)
    np.testing.assert_allclose(np.diag(dc_gain(plant)), gain, rtol=1e-8)
    np.testing.assert_allclose(reachable_range(plant).ravel(), np.abs(gain), rtol=1e-8)
    sp = make_setpoints("constant", plant, 4, 10, np.random.default_rng(0))
    assert np.all(np.abs(sp) <= 0.9 * reachable_range(plant) + 1e-12)
    # the oracle's unclipped action puts s_{t+1} exactly on the setpoint, whatever the sign and D
    x = plant.reset(4, np.random.default_rng(1))
    target = sp[:, 1]
    a = oracle_action(plant, x, target, clip=False)
    np.testing.assert_allclose(plant.step(x, a)[1], target, atol=1e-9 * np.abs(target).max())
    # gain-signed baselines on negative-gain cells: PID beats doing nothing, and both beat their sign-blind
    # selves (gain sign +1 everywhere, what the code did before it read the sign off the plant)
    blind = np.ones((N, N))
    ctls = {"zero": ZeroController(), "bang-bang": BangBangController(), "pid": PIDController(kp=0.5, ki=0.2),
            "bang-bang-blind": BangBangController(gain_sign=blind),
            "pid-blind": PIDController(kp=0.5, ki=0.2, gain_sign=blind, reach=reachable_range(plant))}
    neg = (gain < 0).reshape(N, N)
    err = {}
    for name, c in ctls.items():
        bound = c.for_plant(plant) if name in ("bang-bang", "pid") else c
        tr = run_closed_loop(_Fixed(bound), plant, "constant", episodes=8, T=60, seed=0, keep_traces=True).traces
        in_band = np.abs(tr["s"][:, 2:] - tr["sp"][:, 2:]) <= 0.1 * reachable_range(plant)  # eq. 8's band
        err[name] = float(in_band[..., neg].mean())
    assert err["pid"] > 2 * err["zero"] and err["pid"] > 2 * err["pid-blind"], err
    assert err["bang-bang"] > 2 * err["bang-bang-blind"], err


def test_mimo_and_options_refused():
    with pytest.raises(InputError, match="SISO"):
        make_plant("mimo", 4, "random", rng=0)
    with pytest.raises(InputError, match="random family only"):
        make_plant("independent", 4, "gain", rng=0, cell_options={"sign": "mixed"})
    with pytest.raises(InputError, match="sign"):
        RandomCellOptions(sign="negative")
    with pytest.raises(InputError, match="gain range"):
        RandomCellOptions(gain_range=(0.0, 1.0))


def test_cli_random_family(tmp_path):
    out = tmp_path / "r.h5"
    cmd = [sys.executable, "-m", "datagen", "--topology", "independent", "--family", "random", "--grid", "4",
           "--runs", "4", "--steps", "5", "--plants", "2", "--seed", "3", "--sign", "positive",
           "--gain-range", "0.5", "2", "--max-order", "2", "--feedthrough", "0.5", "--out", str(out), "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with h5py.File(out) as f:
        cfg = json.loads(f.attrs["config"])
        assert cfg["family"] == "random" and cfg["sign"] == "positive" and cfg["gain_range"] == [0.5, 2.0]
        A, B, C = (f["plants/0"][k][()] for k in ("cell_A", "cell_B", "cell_C"))
        assert A.shape == (16, 3, 3)  # order 2 + the held-input state
        g = (C @ np.linalg.solve(np.eye(3) - A, B))[:, 0, 0]
        assert np.all((g >= 0.5 - 1e-9) & (g <= 2.0 + 1e-9))
    bad = subprocess.run(cmd[:-3] + ["--sign", "negative", "--out", str(tmp_path / "b.h5")], capture_output=True,
                         text=True)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "error:" in bad.stderr
