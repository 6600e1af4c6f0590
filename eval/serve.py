"""``python -m eval serve``: a controller over JSON lines on stdin/stdout, for clients in other environments.

    python -m eval serve --controller rls
    python -m eval serve --controller ddpm --model runs/x [--samples 1 --steps 10]
    python -m eval serve --controller ddpm --model runs/x --estimator exact      # a gain-normalised model
    python -m eval serve --controller pid --gain -3.2 [--kp 0.5 --ki 0.1]        # informed: the DC gain's sign/size

Protocol: one JSON object per line in, one per line out (flushed), in order.

- ``{"obs": [a_prev, s_prev, s, sp]}`` or ``{"obs": [[...], ...]}`` (B observations, draft eq. 4)
  -> ``{"action": [a]}`` or ``{"action": [[a], ...]}``.
- ``{"reset": true}`` (start of an episode; clears the controller's history) -> ``{"ok": true}``.
- anything else -> ``{"error": "<one line>"}``; the server keeps serving. End of input ends it (exit 0).

A client needs only ``json`` and a pipe, so it may run an older Python, python-control or gym::

    p = subprocess.Popen(["python", "-m", "eval", "serve", "--controller", "rls"], stdin=PIPE, stdout=PIPE, text=True)
    p.stdin.write(json.dumps({"obs": obs.tolist()}) + "\\n"); p.stdin.flush(); a = json.loads(p.stdout.readline())["action"]
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from datagen.errors import InputError

from .adaptive import ESTIMATORS

__all__ = ["SERVE_CONTROLLERS", "SERVE_ESTIMATORS", "ServeConfig", "build_controller", "serve"]

SERVE_CONTROLLERS: tuple[str, ...] = ("ddpm", "rls", "pid", "bang-bang", "zero")
SERVE_ESTIMATORS: tuple[str, ...] = ("none", *ESTIMATORS)


@dataclass(frozen=True)
class ServeConfig:
    """What ``python -m eval serve`` serves."""

    controller: str = "rls"
    """One of ``SERVE_CONTROLLERS``: ddpm (needs ``model``), rls (model-free), pid / bang-bang (need ``gain``), zero."""
    model: str | None = None
    """Run folder of a trained DDPM (``ddpm``)."""
    gain: float | None = None
    """DC gain of the plant (``pid``, ``bang-bang``): its sign, and for PID its size as the setpoint half-range."""
    kp: float = 0.5
    """PID proportional gain (normalised error units)."""
    ki: float = 0.1
    """PID integral gain per step."""
    kd: float = 0.0
    """PID derivative gain per step."""
    samples: int = 1
    """DDPM: samples per action (median)."""
    steps: int = 10
    """DDPM: DDIM steps."""
    probe: float = 0.5
    """ddpm / rls: the episode-start probe action (``eval.adaptive``)."""
    seed: int = 0
    """DDPM sampling seed."""
    estimator: str = "none"
    """ddpm: ``none`` (a model trained on raw windows, behind the episode-start probe), or, for a model trained
    on windows in per-cell DC-gain units (``scripts/random_family.py --norm``), the plant-blind estimator of
    ``NormalisedController``: ``arx22`` (``GainEstimator()``) or ``exact`` (``exact_estimator(3)``)."""


def build_controller(cfg: ServeConfig):
    """The controller ``cfg`` names, ready for ``eval.adapters.as_gym_policy``; ``InputError`` on bad input."""
    from .adaptive import NormalisedController, ProbeController, RLSController, make_estimator
    from .baselines import BangBangController, PIDController, ZeroController

    if cfg.controller not in SERVE_CONTROLLERS:
        raise InputError(f"unknown controller {cfg.controller!r}; choose one of {', '.join(SERVE_CONTROLLERS)}")
    if cfg.controller == "ddpm":
        if not cfg.model:
            raise InputError("--controller ddpm needs --model RUN (a trained run folder)")
        from diffusion import DiffusionController

        if cfg.estimator not in SERVE_ESTIMATORS:
            raise InputError(f"unknown estimator {cfg.estimator!r}; choose one of {', '.join(SERVE_ESTIMATORS)}")
        inner = DiffusionController.from_pretrained(cfg.model, sampler="ddim", steps=cfg.steps, samples=cfg.samples,
                                                    seed=cfg.seed)
        if cfg.estimator == "none":
            return ProbeController(inner, amplitude=cfg.probe, name="ddpm")
        return NormalisedController(inner, make_estimator(cfg.estimator), probe_steps=1, amplitude=cfg.probe,
                                    name="ddpm")
    if cfg.model:
        raise InputError(f"--model applies to --controller ddpm, not {cfg.controller}")
    if cfg.estimator != "none":
        raise InputError(f"--estimator applies to --controller ddpm, not {cfg.controller}")
    if cfg.controller == "rls":
        return RLSController(probe=cfg.probe)
    if cfg.controller == "zero":
        return ZeroController()
    if cfg.gain is None or cfg.gain == 0:
        raise InputError(f"--controller {cfg.controller} needs --gain G, the plant's non-zero DC gain")
    import numpy as np

    sign = np.asarray(np.sign(cfg.gain))
    if cfg.controller == "bang-bang":
        return BangBangController(gain_sign=sign)
    try:
        return PIDController(cfg.kp, cfg.ki, cfg.kd, gain_sign=sign, reach=np.asarray(abs(cfg.gain)))
    except ValueError as e:
        raise InputError(str(e)) from None


def serve(cfg: ServeConfig, stdin=None, stdout=None) -> int:
    """Answer JSON lines from ``stdin`` on ``stdout`` until end of input; returns 0."""
    import numpy as np

    from .adapters import as_gym_policy

    stdin = stdin or sys.stdin
    stdout = stdout or sys.stdout
    policy = as_gym_policy(build_controller(cfg))
    for line in stdin:
        line = line.strip()
        if not line:
            continue
        try:
            msg = json.loads(line)
            if not isinstance(msg, dict):
                raise ValueError("each line must be a JSON object")
            if msg.get("reset"):
                policy.reset()
                reply = {"ok": True}
            elif "obs" in msg:
                obs = np.asarray(msg["obs"], dtype=np.float64)
                if not np.all(np.isfinite(obs)):
                    raise ValueError("obs contains NaN or inf")
                reply = {"action": np.asarray(policy(obs), dtype=np.float64).tolist()}
            else:
                raise ValueError('expected {"obs": [...]} or {"reset": true}')
        except (ValueError, TypeError, InputError) as e:
            reply = {"error": str(e).splitlines()[0] if str(e) else type(e).__name__}
        stdout.write(json.dumps(reply) + "\n")
        stdout.flush()
    return 0
