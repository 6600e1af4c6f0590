"""Closed-loop throughput: control steps per second of the runner with each kind of controller (issue 7).

    python -m eval bench --only closedloop [--quick]

One row per controller: control steps/s (one step = every episode of the batch advancing once) and
cell-steps/s (× B × N²), the plant simulation included, on an independent `gain` grid. The DDPM controller
is the ``tiny`` preset with random weights (speed does not depend on training), DDIM with 10 steps.
The oracle row is the floor: what the runner and the plant cost with the cheapest sensible controller.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

__all__ = ["run_bench"]


def run_bench(quick: bool = False) -> dict:
    """Returns ``{"rows": [...], "notes": [...]}`` for ``eval.bench``."""
    import torch

    from datagen.threads import torch_threads_for
    from diffusion import DiffusionController
    from diffusion.bench_control import random_run

    from .baselines import OracleController, PIDController
    from .closedloop import heldout_plants, run_closed_loop

    N, B, T = (8, 8, 6) if quick else (16, 32, 20)
    plants = heldout_plants("independent", N, "gain", n=1, seed=0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = random_run(Path(tmp) / "tiny", "tiny", N)
        controllers = {
            "oracle": OracleController(),
            "pid": PIDController(kp=16.0, ki=8.0),
            "ddpm tiny ddim-10": DiffusionController.from_pretrained(run_dir, sampler="ddim", steps=10),
        }
        default = torch.get_num_threads()
        threads = {"ddpm tiny ddim-10": torch_threads_for(B * N * N)}
        if threads["ddpm tiny ddim-10"] != default:  # what a user got before the toolkit chose its threads
            controllers["ddpm tiny ddim-10 (torch default threads)"] = DiffusionController.from_pretrained(
                run_dir, sampler="ddim", steps=10, threads=default)
            threads["ddpm tiny ddim-10 (torch default threads)"] = default
        for name, ctl in controllers.items():
            res = run_closed_loop(ctl, plants, "varying", episodes=B, T=T, seed=0, name=name)
            steps = T - 1  # a_0 is the shared probe step
            rows.append({"controller": name, "N": N, "B": B, "T": T, "torch_threads": threads.get(name),
                         "seconds": res.seconds,
                         "control_steps_per_s": steps / res.seconds,
                         "cell_steps_per_s": steps * B * N * N / res.seconds})
    oracle = rows[0]["control_steps_per_s"]
    for r in rows:
        r["ratio_to_oracle_speed"] = r["control_steps_per_s"] / oracle
    return {"rows": rows, "notes": ["one control step = all B episodes advance once, plant simulation included"]}
