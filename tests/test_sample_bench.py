"""diffusion.bench_control: the latency table has the rows DESIGN §7 asks for (tiny, B=1, reduced DDPM)."""

from __future__ import annotations

from diffusion.bench_control import TARGET_MS, run_bench


def test_bench_control_rows():
    res = run_bench(quick=True, presets=("tiny",), batches=(1,), repeats=1, ddpm_measured_steps=2, student=False)
    rows = {(r["sampler"], r["dtype"]): r for r in res["rows"]}
    assert set(rows) == {("ddim", "float32"), ("ddpm", "float32")}  # --quick: no bf16 row (full bench only)
    assert all(r["N"] == 32 and r["B"] == 1 and r["ms_per_control_step"] > 0 for r in rows.values())
    assert rows[("ddpm", "float32")]["extrapolated"] and rows[("ddpm", "float32")]["steps"] == 1000
    assert not rows[("ddim", "float32")]["extrapolated"]
    # 1000 DDPM steps cost about 100x the 10 DDIM steps (same UNet per step); wide margin for a noisy machine
    ratio = rows[("ddpm", "float32")]["ms_per_control_step"] / rows[("ddim", "float32")]["ms_per_control_step"]
    assert 20 < ratio < 500
    assert any(f"target <= {TARGET_MS:.0f} ms" in n for n in res["notes"])
