"""diffusion.bench_train: both loops are timed on the same model and batch (slow: tens of seconds)."""

import pytest

from diffusion.bench_train import run_bench


@pytest.mark.slow
def test_quick_bench_reports_overhead_and_data_wait():
    res = run_bench(quick=True, steps=4, batch_size=16)
    tiny = res["presets"]["tiny"]
    assert tiny["grid"] == 8 and res["batch_size"] == 16
    assert tiny["project_steps_per_s"] > 0 and tiny["bare_steps_per_s"] > 0
    assert -0.5 < tiny["overhead"] < 0.5  # same model and batch: within noise of each other
    assert 0 <= tiny["data_wait_share"] < 0.2  # an in-memory batch is never the bottleneck
    assert res["rows"][0]["preset"] == "tiny" and res["rows"][0]["overhead_pct"] == 100 * tiny["overhead"]
