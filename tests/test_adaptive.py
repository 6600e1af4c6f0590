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
