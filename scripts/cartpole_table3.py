"""Reproduce the protocol of the draft's Table 3 on CartPole with DQN (stable-baselines3; the `rl` extra).

Six training models (draft Table 2): observation classical S (eq. 5) or SPRL S~ (eq. 7) × reward R (eq. 6)
or R_theta_sp (eq. 8) × setpoint zero / random constant X / random time-varying f(X), exactly the six the
draft lists. Each is trained with DQN, then tested on three setpoint tests (zero, constant, varying; reward
eq. 8, observation of the model's own kind): the reward per step of each episode (mean over its steps),
median over ``episodes`` episodes. The table is written beside the draft's numbers.

Command (about an hour on one core at the default 100k steps per model)::

    nice -n 10 python scripts/cartpole_table3.py --timesteps 100000 --out reports/cartpole_table3

Writes ``<out>/table3.json`` (config, versions, per-model results, rewritten after every model) and
``<out>/table3.md``. Differences from the draft: SB3's DQN (double-Q target off, no dueling head) with the
rl-zoo CartPole-v1 hyper-parameters instead of RLlib's dueling double DQN over 1000 episodes; as in the
draft, the policy kept is the one at the best moving average of the last 100 training episode scores.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from importlib import metadata
from pathlib import Path

import numpy as np

from datagen.cli_errors import run_cli
from datagen.errors import InputError
from datagen.outputs import atomic_path
from datagen.provenance import provenance

MODELS: dict[str, dict[str, str]] = {
    # id: observation (setpoint = S~ eq. 7, original = S eq. 5), reward (setpoint = eq. 8, original = eq. 6), setpoint
    "S-R": dict(label="T_S,R", observation="original", reward="original", mode="zero"),
    "S-R0": dict(label="T_S,R_θ0", observation="original", reward="setpoint", mode="zero"),
    "St-R": dict(label="T_S~,R", observation="setpoint", reward="original", mode="zero"),
    "St-R0": dict(label="T_S~,R_θ0", observation="setpoint", reward="setpoint", mode="zero"),
    "St-RX": dict(label="T_S~,R_θX", observation="setpoint", reward="setpoint", mode="constant"),
    "St-RfX": dict(label="T_S~,R_θf(X)", observation="setpoint", reward="setpoint", mode="varying"),
}
TESTS: dict[str, str] = {"R_θ0": "zero", "R_θX": "constant", "R_θf(X)": "varying"}
DRAFT_TABLE3: dict[str, dict[str, float]] = {  # draft Table 3: test -> model -> median reward per step
    "R_θ0": dict(zip(MODELS, [0.910542, 0.994389, 0.993675, 0.997996, 0.758116, 0.894289])),
    "R_θX": dict(zip(MODELS, [0.151506, 0.100000, 0.109036, 0.100000, 0.737048, 0.869880])),
    "R_θf(X)": dict(zip(MODELS, [0.134337, 0.100000, 0.403614, 0.437952, 0.682530, 0.859036])),
}
DQN_KWARGS = dict(  # rl-baselines3-zoo hyperparams/dqn.yml, CartPole-v1 (tuned for 5e4 steps)
    learning_rate=2.3e-3, batch_size=64, buffer_size=100_000, learning_starts=1000, gamma=0.99,
    target_update_interval=10, train_freq=256, gradient_steps=128, exploration_fraction=0.16,
    exploration_final_eps=0.04, policy_kwargs=dict(net_arch=[256, 256]),
)


@dataclass(frozen=True)
class Table3Config:
    """Arguments of the Table 3 reproduction."""

    timesteps: int = 100_000
    """DQN environment steps per training model."""
    episodes: int = 100
    """Test episodes per (model, test); the reported number is their median."""
    seed: int = 0
    """Seed of training (model i uses seed + i) and of the test episodes (seed + 10_000 + episode)."""
    select: str = "best"
    """Policy kept: ``best`` (best 100-episode moving average of training scores, as the draft) or ``last``."""
    sp_fraction: float = 0.5
    """Setpoints stay within sp_fraction × 0.2095 rad (the pole-angle termination bound)."""
    models: tuple[str, ...] = field(default_factory=lambda: tuple(MODELS))
    """Training models to run (names of ``MODELS``)."""
    out: str = "reports/cartpole_table3"
    """Output folder (must exist or be creatable)."""


def make_env(observation: str, reward: str, mode: str, sp_fraction: float):
    """CartPole-v1 on the pole angle through ``SetpointWrapper`` (cart-position termination removed)."""
    from datagen.setpoint_wrapper import make_setpoint_cartpole

    return make_setpoint_cartpole(mode, observation, reward, sp_fraction=sp_fraction)


def train(name: str, cfg: Table3Config, seed: int):
    """Train one Table 2 model with DQN; return (model, training summary)."""
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    class KeepBest(BaseCallback):
        """Keep the policy weights at the best moving average of the last 100 episode scores (draft §5.1.2)."""

        def __init__(self):
            super().__init__()
            self.scores: deque = deque(maxlen=100)
            self.best, self.best_state, self.n_episodes = -np.inf, None, 0

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.scores.append(info["episode"]["r"])
                    self.n_episodes += 1
                    if len(self.scores) >= 20 and np.mean(self.scores) > self.best:
                        self.best = float(np.mean(self.scores))
                        self.best_state = {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}
            return True

    spec = MODELS[name]
    env = make_env(spec["observation"], spec["reward"], spec["mode"], cfg.sp_fraction)
    env.reset(seed=seed)
    model = DQN("MlpPolicy", env, seed=seed, verbose=0, device="cpu", **DQN_KWARGS)
    keep = KeepBest()
    t0 = time.perf_counter()
    model.learn(total_timesteps=cfg.timesteps, callback=keep)
    seconds = time.perf_counter() - t0
    if cfg.select == "best" and keep.best_state is not None:
        model.policy.load_state_dict(keep.best_state)
    return model, {"train_seconds": round(seconds, 1), "train_episodes": keep.n_episodes,
                   "best_moving_avg_score": keep.best, "last_moving_avg_score": float(np.mean(keep.scores or [0]))}


def evaluate(model, observation: str, mode: str, cfg: Table3Config) -> dict:
    """Run ``cfg.episodes`` test episodes in lockstep (one batched policy call per step), reward eq. 8."""
    envs = [make_env(observation, "setpoint", mode, cfg.sp_fraction) for _ in range(cfg.episodes)]
    obs = np.stack([e.reset(seed=cfg.seed + 10_000 + i)[0] for i, e in enumerate(envs)])
    total, length = np.zeros(cfg.episodes), np.zeros(cfg.episodes, dtype=int)
    alive = np.ones(cfg.episodes, dtype=bool)
    while alive.any():
        actions, _ = model.predict(obs, deterministic=True)
        for i in np.flatnonzero(alive):
            o, r, term, trunc, _ = envs[i].step(int(actions[i]))
            obs[i], total[i], length[i] = o, total[i] + r, length[i] + 1
            alive[i] = not (term or trunc)
    per_step = total / length
    limit = envs[0].spec.max_episode_steps if envs[0].spec else int(length.max())
    return {"median_reward_per_step": float(np.median(per_step)), "mean_reward_per_step": float(per_step.mean()),
            "median_episode_length": float(np.median(length)),
            # return / time limit: like reward per step, but a pole that falls early scores low
            "median_return_over_limit": float(np.median(total / limit)),
            "reward_per_step": per_step.round(6).tolist(), "episode_length": length.tolist()}


def markdown(results: dict, cfg: Table3Config) -> str:
    """Table 3 layout: rows = tests, columns = training models; each cell 'ours (draft)'."""
    names = [m for m in MODELS if m in results]
    header = "| test \\ training | " + " | ".join(MODELS[m]["label"] for m in names) + " |"
    lines = [f"Median reward per step over {cfg.episodes} test episodes, ours (draft Table 3); "
             f"DQN {cfg.timesteps} steps per model, policy kept: {cfg.select}.", "",
             header, "|---" * (len(names) + 1) + "|"]
    for test in TESTS:
        cells = [f"{results[m]['tests'][test]['median_reward_per_step']:.3f} ({DRAFT_TABLE3[test][m]:.3f})"
                 for m in names]
        lines.append(f"| {test} | " + " | ".join(cells) + " |")
    for key, title in (("median_episode_length", "Median test episode length (steps, of 500):"),
                       ("median_return_over_limit", "Median episode return / 500 (early falls score low):")):
        lines += ["", title, "", header, "|---" * (len(names) + 1) + "|"]
        for test in TESTS:
            lines.append(f"| {test} | " + " | ".join(f"{results[m]['tests'][test][key]:.3f}".rstrip("0").rstrip(".")
                                                   for m in names) + " |")
    return "\n".join(lines) + "\n"


def _write(path: Path, text: str) -> None:
    tmp = atomic_path(path)
    tmp.write_text(text)
    os.replace(tmp, path)


def run(cfg: Table3Config) -> dict:
    """Train and test every model of ``cfg.models``; write JSON and markdown after each; return the results."""
    import torch

    torch.set_num_threads(1)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {}
    prov = provenance(cfg.seed, asdict(cfg))  # the commit the run started from
    prov["rl_versions"] = json.dumps({p: metadata.version(p) for p in ("gymnasium", "stable-baselines3")})
    for i, name in enumerate(cfg.models):
        model, summary = train(name, cfg, cfg.seed + i)
        t0 = time.perf_counter()
        tests = {test: evaluate(model, MODELS[name]["observation"], mode, cfg) for test, mode in TESTS.items()}
        results[name] = {**MODELS[name], **summary, "test_seconds": round(time.perf_counter() - t0, 1),
                         "tests": tests}
        print(f"{MODELS[name]['label']}: " + ", ".join(f"{t}={v['median_reward_per_step']:.3f}" for t, v in tests.items())
              + f" (train {summary['train_seconds']:.0f} s)", flush=True)
        doc = {"config": asdict(cfg), "dqn": DQN_KWARGS, "draft_table3": DRAFT_TABLE3, "results": results,
               **prov}
        _write(out / "table3.json", json.dumps(doc, indent=1, ensure_ascii=False))
        _write(out / "table3.md", markdown(results, cfg))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    d = Table3Config()
    parser.add_argument("--timesteps", type=int, default=d.timesteps)
    parser.add_argument("--episodes", type=int, default=d.episodes)
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--select", choices=("best", "last"), default=d.select)
    parser.add_argument("--sp-fraction", type=float, default=d.sp_fraction)
    parser.add_argument("--models", default=",".join(d.models), help="comma-separated ids of MODELS")
    parser.add_argument("--out", default=d.out)
    args = parser.parse_args(argv)
    models = tuple(m for m in args.models.split(",") if m)
    unknown = [m for m in models if m not in MODELS]
    if unknown:
        raise InputError(f"unknown model {unknown[0]!r}; models are {', '.join(MODELS)}")
    if args.timesteps < 1 or args.episodes < 1:
        raise InputError("--timesteps and --episodes must be >= 1")
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        raise InputError("stable-baselines3 is missing: pip install 'setpoint-diffusion[rl]'") from None
    cfg = Table3Config(args.timesteps, args.episodes, args.seed, args.select, args.sp_fraction, models, args.out)
    run(cfg)
    print((Path(cfg.out) / "table3.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(run_cli(main))
