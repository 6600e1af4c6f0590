"""How well a trained mimo-grid DDPM fits the windows it was trained on, beside the five-channel limit (issue 12).

    python scripts/mimo_fit.py runs/mimo_work/models/RUN ... --out data/results/mimo_fit.json
    python -m eval render             # README block ``mimo_fit`` (eval.info_limit.render_mimo_fit)

A diagnosis of the validation rows that fell to the zero action or below it: does the model fail in closed loop
because it cannot compute the limit's multiple of the last action, or only because closed loop takes it where
training did not? Each model's own training file (run.json ``data``) gives ``--windows`` windows (a seeded draw,
the same for every model trained on one file). On each the model is asked for ``a_t`` given
``(s_{t-1}, a_{t-1}, s_t)`` and the target ``s_{t+1}`` the window holds (the hindsight target it was trained for),
with one deterministic DDIM-10 pass (``init_noise=0``), and ``FiveChannelLimit`` (no probe) is asked the same.
Reported: the RMS error of each against the window's true ``a_t``, relative to the RMS of ``a_t`` (1 = no better
than the zero action), and on ``rescale`` data the rank correlation of the grid factor ``<â, a_{t-1}> /
<a_{t-1}, a_{t-1}>`` with the true one. The limit answers from the same five channels, so where its error is small the
information is in the window and the model's larger error is the model's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def fit(run: Path, windows: int, seed: int = 0) -> dict:
    """One model's row (module docstring)."""
    import h5py

    from diffusion import DiffusionController
    from diffusion.run import read_run_json
    from eval.info_limit import FiveChannelLimit

    tc = read_run_json(run)["config"]
    data = Path(tc["data"])
    data = data if data.is_absolute() else ROOT / data
    with h5py.File(data, "r") as f:
        dc = json.loads(f.attrs["config"])
        W = f["windows"]
        idx = np.sort(np.random.default_rng(seed).choice(W.shape[0], min(windows, W.shape[0]), replace=False))
        w = W[idx].astype(np.float64)
    s_prev, a_prev, s, a, s_next = (w[:, i] for i in range(5))
    ctl = DiffusionController.from_pretrained(run, init_noise=0.0, seed=seed)
    a_model = ctl.act(s_prev, a_prev, s, s_next).astype(np.float64)
    limit = FiveChannelLimit.for_family(dc["family"], dc["dt"], amplitude=0.0)
    limit.reset()  # amplitude 0: no probe at the first call, every window is answered as a mid-episode step
    a_limit = limit.act(s_prev, a_prev, s, s_next).astype(np.float64)
    rms = float(np.sqrt(np.mean(a ** 2)))
    rel = lambda x: float(np.sqrt(np.mean((x - a) ** 2)) / rms)  # noqa: E731
    factor = lambda x: np.einsum("bij,bij->b", x, a_prev) / np.maximum(np.einsum("bij,bij->b", a_prev, a_prev), 1e-12)  # noqa: E731
    row = {"model": str(run.relative_to(ROOT) if run.is_relative_to(ROOT) else run), "preset": tc["preset"],
           "policy": dc["policy"], "data_plants": dc["plants"], "steps": tc["steps"], "windows": int(idx.size),
           "rms_action": rms, "relative_rmse": {"ddpm": rel(a_model), "five-channel-limit": rel(a_limit), "zero": 1.0}}
    if dc["policy"] == "rescale":  # rank correlation: a fresh action after a near-zero one makes a huge factor
        from scipy.stats import spearmanr

        c = factor(a)
        row["factor_rank_correlation"] = {"ddpm": float(spearmanr(factor(a_model), c)[0]),
                                          "five-channel-limit": float(spearmanr(factor(a_limit), c)[0])}
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="trained model folders (mimo gain, history 0)")
    p.add_argument("--windows", type=int, default=1024)
    p.add_argument("--out", default=str(ROOT / "data/results/mimo_fit.json"))
    args = p.parse_args(argv)

    import torch

    from datagen.outputs import write_json
    from datagen.provenance import package_versions, source_state
    from eval.info_limit import render_mimo_fit

    torch.set_num_threads(1)
    t, c = time.perf_counter(), time.process_time()
    rows = [fit(Path(r).resolve(), args.windows) for r in args.runs]
    doc = {"section": "mimo_fit", "what": __doc__.split("\n\n")[2].replace("\n", " "), "rows": rows,
           "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c,
           "versions": package_versions(), **source_state()}
    write_json(args.out, doc)
    print(render_mimo_fit(doc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
