"""A schema-1 dataset from ``datagen``'s own plants: an ``independent`` grid of ``gain`` cells (DESIGN §8).

``gain`` cells are g/(s+1) with the pole fixed, so one free parameter per cell and ``a_t`` is determined
by the four other channels. Actions are uniform in [-1, 1] after the a_0 = 0 probe of the episode-start
convention; each plant is a fresh ``make_plant`` draw (a new gain field).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from datagen import make_plant
from datagen.policies import random_actions, rollout
from datagen.schema import CHANNELS, SINGLE_FILE_SCHEMA

__all__ = ["write_gain_dataset"]


def write_gain_dataset(path, *, plants: int, runs: int, steps: int, grid: int, seed: int) -> Path:
    """Write ``plants * runs`` runs of ``steps`` steps (DESIGN §3 layout, no ``plants/`` group); return the path."""
    rng = np.random.default_rng(seed)
    S, A, X0, RP = [], [], [], []
    for p in range(plants):
        plant = make_plant("independent", grid, family="gain", rng=rng)
        x0 = plant.reset(runs, rng)
        acts = np.stack([random_actions(rng, steps, grid) for _ in range(runs)])
        acts[:, 0] = 0.0
        s, a = rollout(plant, x0, steps, actions=acts)
        S.append(s)
        A.append(a)
        X0.append(x0)
        RP += [p] * runs
    s, a = np.concatenate(S).astype(np.float32), np.concatenate(A).astype(np.float32)
    R, T = a.shape[:2]
    w = np.stack([s[:, :T - 1], a[:, :T - 1], s[:, 1:T], a[:, 1:T], s[:, 2:T + 1]], axis=2)
    with h5py.File(path, "w") as f:
        f["states"], f["actions"] = s, a
        f["windows"] = w.reshape(R * (T - 1), len(CHANNELS), grid, grid)
        f["run_plant"] = np.array(RP, np.int32)
        f["x0"] = np.concatenate(X0).astype(np.float32)
        f.attrs.update({
            "schema_version": SINGLE_FILE_SCHEMA, "channels": list(CHANNELS), "N": grid, "T": steps, "dt": 0.1,
            "topology": "independent", "family": "gain", "seed": seed,
            "config": json.dumps({"plants": plants, "runs": runs, "steps": steps, "grid": grid}),
            "versions": json.dumps({}),
        })
    return Path(path)
