"""Offline evaluation of a trained model on held-out windows: the draft's three generation methods.

    from eval.offline import offline_evaluation
    res = offline_evaluation("runs/x", "data/heldout.h5", windows=256, seed=0)
    res["pure-setpoint"]["action_precision"], res["partial"]["corr"]

Methods (DESIGN §6, draft §6.2):

- ``complete``: Complete Generation, nothing known. Samples are not paired with held-out windows, so the
  paired matrix is ~0 by construction; ``corr_structure`` (generated channel i against generated channel j)
  is the informative one, beside ``data_structure`` (the same for the held-out windows). No precision.
- ``partial``: Partial Channel Generation, every channel known but one, each in turn: row i of ``corr`` is
  channel i generated with all the others known, against every true channel.
- ``pure-setpoint``: only ``a`` generated; the other channels are the held-out window's (``s_next`` the
  achieved next state); known channels show their conditioning (r = 1 on the diagonal).

Action precision@5%, sign precision and corr(â, a) use ``eval.metrics``; the ``partial`` method's action
row is the same conditioning as ``pure-setpoint``, run with its own noise.
"""

from __future__ import annotations

import numpy as np

from .metrics import action_corr, action_precision, correlation_matrix, sign_precision

__all__ = ["METHODS", "heldout_windows", "offline_evaluation"]

METHODS: tuple[str, ...] = ("complete", "partial", "pure-setpoint")


def heldout_windows(data_path, history: int, windows: int, seed: int) -> np.ndarray:
    """(M, C, N, N) float32 raw held-out windows (``s_next`` = achieved next state), a seeded subset."""
    from diffusion.data import load_data

    data = load_data(data_path, history=history, target="s_next", val_fraction=0.0, seed=seed)
    ds = data.train
    M = min(windows, len(ds))
    pick = np.sort(np.random.default_rng([seed, 0x0FF]).choice(len(ds), size=M, replace=False))
    r, t = ds.index(pick)
    return ds.gather(r, t).astype(np.float32)


def _generate(run, true: np.ndarray, known: tuple[str, ...], *, sampler: str, steps: int | None, seed: int) -> np.ndarray:
    """Raw generated windows (M, C, N, N) for ``true`` with ``known`` channels (conditioning as trained, else
    by replacement), actions clipped to [-1, 1]."""
    from datagen.threads import torch_threads, torch_threads_for
    from diffusion.sample import SamplerConfig, generate_windows

    batch = min(len(true), 256)  # generate_windows' batch size
    with torch_threads(torch_threads_for(batch * true.shape[-1] * true.shape[-2])):  # the toolkit's thread choice
        return generate_windows(run, true if known else None, known, config=SamplerConfig(sampler=sampler, steps=steps),
                                seed=seed, count=len(true))


def _action_scores(a_hat: np.ndarray, a: np.ndarray) -> dict:
    return {
        "action_precision": action_precision(a_hat, a),
        "sign_precision": sign_precision(a_hat, a),
        "action_corr": action_corr(a_hat, a),
    }


def offline_evaluation(model, data_path, *, windows: int = 256, sampler: str = "ddim", steps: int | None = 10,
                       seed: int = 0, methods: tuple[str, ...] = METHODS) -> dict:
    """Score ``model`` (run directory or loaded run) on held-out windows of ``data_path`` by each method.

    Returns
    -------
    dict
        ``{method: {"corr": C×C list, "action_precision", "sign_precision", "action_corr", ...}}`` plus
        ``"channels"`` and ``"windows"`` (how many held-out windows were used). JSON-ready.
    """
    from diffusion.run import load_run

    run = load_run(model) if not hasattr(model, "unet") else model
    channels = run.channels
    true = heldout_windows(data_path, int(run.config.get("history", 0)), windows, seed)
    ia = channels.index("a")
    out: dict = {"channels": list(channels), "windows": int(len(true)), "sampler": sampler, "steps": steps}
    kw = {"sampler": sampler, "steps": steps}
    if "complete" in methods:
        gen = _generate(run, true, (), seed=seed, **kw)
        out["complete"] = {
            "corr": correlation_matrix(gen, true).tolist(),
            "corr_structure": correlation_matrix(gen, gen).tolist(),
            "data_structure": correlation_matrix(true, true).tolist(),
            "action_precision": float("nan"), "sign_precision": float("nan"), "action_corr": float("nan"),
        }
    if "partial" in methods:
        rows = np.empty((len(channels), len(channels)))
        a_hat = None
        for i, c in enumerate(channels):
            gen = _generate(run, true, tuple(k for k in channels if k != c), seed=seed + 1 + i, **kw)
            rows[i] = correlation_matrix(gen, true)[i]
            if c == "a":
                a_hat = gen[:, ia]
        out["partial"] = {"corr": rows.tolist(), **_action_scores(a_hat, true[:, ia])}
    if "pure-setpoint" in methods:
        gen = _generate(run, true, tuple(k for k in channels if k != "a"), seed=seed, **kw)
        out["pure-setpoint"] = {"corr": correlation_matrix(gen, true).tolist(), **_action_scores(gen[:, ia], true[:, ia])}
    return out
