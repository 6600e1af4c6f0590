"""The README block of an issue-12 experiment is computed from its JSON."""

from eval.render_issue12 import render_issue12


def test_render_table_and_readings_from_the_numbers():
    cell = lambda b, r: {"median_band_reward": b, "ratio_to_oracle": r}  # noqa: E731
    data = {"results": {"zero": {"ddpm": cell(0.9, 0.95), "pid": cell(0.8, 0.84), "oracle": cell(0.95, 1.0)},
                        "constant": {"ddpm": cell(0.5, 0.55), "pid": cell(0.85, 0.93), "oracle": cell(0.91, 1.0)}},
            "models": {"ddpm": {"options": {"grid": None}, "model": {"mode": "fixed-target", "grid": 8,
                                                                   "config": {"steps": 600}}}},
            "topology": "independent", "family": "gain", "N": 32, "split": "test", "plant_seed": 2, "plants": 1,
            "episodes_per_plant": 4, "T": 50}
    md = render_issue12(data)
    assert "| zero | 0.900 (0.95) | 0.800 (0.84) | 0.950 (1.00) |" in md
    assert "`ddpm` at or above pid (within 0.005) in 1 of 2 scenarios; ratio to the oracle 0.55-0.95." in md
    assert "trained at N = 8, 600 steps, whole grid" in md and "test split" in md
