"""A tiny schema-1 dataset file for the diffusion tests, independent of ``datagen``.

Independent first-order grid, cell by cell ``s_{t+1} = alpha * s_t + beta * a_t`` (DESIGN §8), ``gain``
style: one pole for every cell (``alpha = exp(-dt)``) and a smooth random gain field, so ``a_t`` is
determined by the five channels. Actions are uniform in [-1, 1] except the probe ``a_0 = 0`` of the
episode-start convention. Layout as DESIGN §3 (``states``, ``actions``, optional ``setpoints``,
``windows``, ``run_plant``, ``x0`` and the root attributes); no ``plants/`` group, which the diffusion
stage does not read.
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from datagen.schema import CHANNELS, SINGLE_FILE_SCHEMA

__all__ = ["write_tiny_dataset", "simulate"]


def simulate(runs: int, steps: int, grid: int, *, dt: float = 0.1, seed: int = 0,
             setpoints: bool = False) -> dict[str, np.ndarray]:
    """Simulate ``runs`` runs of ``steps`` steps; arrays float32 as in DESIGN §3."""
    rng = np.random.default_rng(seed)
    alpha = np.float64(np.exp(-dt))
    # smooth gain field in [0.5, 2]: a low-order cosine mix over the grid
    rows, cols = np.meshgrid(np.arange(grid), np.arange(grid), indexing="ij")
    phase = rng.uniform(0, 2 * np.pi, 2)
    gain = 1.25 + 0.75 * np.cos(2 * np.pi * rows / grid + phase[0]) * np.cos(2 * np.pi * cols / grid + phase[1])
    beta = gain * (1 - alpha)
    actions = rng.uniform(-1, 1, (runs, steps, grid, grid))
    actions[:, 0] = 0.0
    states = np.empty((runs, steps + 1, grid, grid))
    states[:, 0] = rng.uniform(-0.5, 0.5, (runs, 1, 1)) * gain
    for t in range(steps):
        states[:, t + 1] = alpha * states[:, t] + beta * actions[:, t]
    out = {"states": states.astype(np.float32), "actions": actions.astype(np.float32)}
    if setpoints:
        level = rng.uniform(-0.9, 0.9, (runs, 1, 1, 1)) * gain
        out["setpoints"] = np.broadcast_to(level, states.shape).astype(np.float32)
    return out


def _windows(states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """(R*(T-1), 5, N, N): [s_{t-1}, a_{t-1}, s_t, a_t, s_{t+1}] for t = 1..T-1, run-major."""
    R, T = actions.shape[:2]
    w = np.stack([states[:, :T - 1], actions[:, :T - 1], states[:, 1:T], actions[:, 1:T], states[:, 2:T + 1]], axis=2)
    return w.reshape(R * (T - 1), 5, *states.shape[2:])


def write_tiny_dataset(path: str | Path, *, runs: int = 8, steps: int = 12, grid: int = 8, seed: int = 0,
                       setpoints: bool = False, dt: float = 0.1) -> Path:
    """Write a schema-1 file at ``path`` and return the path."""
    path = Path(path)
    arr = simulate(runs, steps, grid, dt=dt, seed=seed, setpoints=setpoints)
    with h5py.File(path, "w") as f:
        f.create_dataset("states", data=arr["states"])
        f.create_dataset("actions", data=arr["actions"])
        if setpoints:
            f.create_dataset("setpoints", data=arr["setpoints"])
        f.create_dataset("windows", data=_windows(arr["states"], arr["actions"]))
        f.create_dataset("run_plant", data=np.zeros(runs, np.int32))
        f.create_dataset("x0", data=arr["states"][:, 0].reshape(runs, -1))
        f.attrs.update({
            "schema_version": SINGLE_FILE_SCHEMA, "channels": list(CHANNELS), "N": grid, "T": steps, "dt": dt,
            "topology": "independent", "family": "gain", "seed": seed,
            "config": json.dumps({"tiny": True, "runs": runs, "steps": steps, "grid": grid}),
            "versions": json.dumps({}),
        })
    return path
