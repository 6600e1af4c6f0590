"""Issue 12, item 5: why replacement conditioning fails for a ``full``-mode model, in numbers.

Offline on held-out windows (the last runs of the training file are not used: windows come from a file of
fresh plants): corr(a_hat, a) and precision@5% of the ``a`` channel generated with the other four known, by
replacement with RePaint resampling r = 1, 2, 5 (DDIM-10), beside the fixed-target model of the same data and
budget; plus the signal-to-noise ratio abar_t / (1 - abar_t) of the replaced known channels at each DDIM
step, which says how much of the reverse process sees informative conditioning.

    python scripts/issue12_full_mode.py --full runs/full --fixed runs/ft --data heldout.h5 --windows 64
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import h5py
import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def main(argv=None) -> int:
    from datagen.metrics import action_corr, action_precision, sign_precision
    from datagen.provenance import provenance
    from diffusion.run import load_run
    from diffusion.sample import SamplerConfig, generate_windows, make_scheduler

    p = argparse.ArgumentParser()
    p.add_argument("--full", required=True)
    p.add_argument("--fixed", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--windows", type=int, default=64)
    p.add_argument("--resample", default="1,2,5")
    args = p.parse_args(argv)
    with h5py.File(args.data, "r") as f:
        w = f["windows"]
        idx = np.linspace(0, len(w) - 1, args.windows).round().astype(int)
        true = np.stack([w[i] for i in idx]).astype(np.float32)
    known = ("s_prev", "a_prev", "s", "s_next")
    out = {"windows": int(len(true)), "data": args.data, "rows": []}
    t0 = time.process_time()
    for label, path, rs in (("fixed-target", args.fixed, [1]), ("full", args.full,
                                                                 [int(r) for r in args.resample.split(",")])):
        run = load_run(path)
        for r in rs:
            cfg = SamplerConfig(sampler="ddim", steps=10, resample=r, jump_length=1)
            gen = generate_windows(run, true, known, config=cfg, seed=0)
            a_hat, a = gen[:, 3].ravel(), true[:, 3].ravel()
            out["rows"].append({"model": label, "step": run.config["step"], "conditioning": "trained" if label != "full"
                                else "replacement", "resample": r, "corr": action_corr(a_hat, a),
                                "precision5": action_precision(a_hat, a), "sign": sign_precision(a_hat, a)})
            print(out["rows"][-1], flush=True)
    sched = make_scheduler(dict(run.scheduler.config), SamplerConfig(sampler="ddim", steps=10))
    ab = run.scheduler.alphas_cumprod
    out["ddim_steps"] = [{"t": int(t), "snr_known": float(ab[t] / (1 - ab[t]))} for t in sched.timesteps]
    out["cpu_seconds"] = time.process_time() - t0
    out["provenance"] = provenance(0, vars(args))
    path = ROOT / "data" / "results" / "issue12_full_mode.json"
    path.write_text(json.dumps(out, indent=1) + "\n")
    print(path)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
