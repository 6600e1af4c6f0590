"""The results protocol (DESIGN §6 "Protocol", issue 11): splits, sizes, and the summary of one table cell.

Recipes and hyperparameters are chosen on the VALIDATION split and reported on the TEST split, which no
choice ever looks at. Seed 0 (plants and episodes) was used for tuning before this protocol existed and is
neither split.

    from eval.protocol import VALIDATION, TEST, Protocol, summarise_cell, stack_results
    proto = Protocol(split="test")                  # >= 8 plants x 16 episodes, >= 3 training seeds, T = 50
    plants = proto.plants("independent", 8, "gain")  # heldout_plants(..., n=8, seed=TEST.plant_seed)
    cfg = proto.closed_loop_config()                 # ClosedLoopConfig(seed=TEST.episode_seed, ...)
    band, nrmse = stack_results([res_seed0, res_seed1, res_seed2])           # (S, P, E) each
    cell = summarise_cell(band, nrmse, oracle_band, oracle_nrmse, np.random.default_rng(proto.bootstrap_seed))
    cell["median_band_reward"], cell["ratio_to_oracle"], cell["ci"], cell["median_nrmse"], cell["nrmse_ratio"]

The cell value is the mean over training seeds of the median band reward over all episodes of all plants;
``ci`` is a 95% percentile bootstrap interval that resamples plants and training seeds (crossed, with
replacement; the episodes of a resampled plant go with it) and the oracle on the same resampled plants, so
the ratio's interval is paired.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from datagen.errors import InputError
from datagen.setpoints import ALL_SCENARIOS

from .metrics import median_band_reward

__all__ = [
    "Split",
    "VALIDATION",
    "VALIDATION2",
    "VALIDATION3",
    "VALIDATION4",
    "is_validation",
    "TEST",
    "SPLITS",
    "TUNING_SEED",
    "MIN_PLANTS",
    "MIN_EPISODES",
    "MIN_TRAINING_SEEDS",
    "PROTOCOL_T",
    "Protocol",
    "bootstrap_interval",
    "paired_ratio",
    "stack_results",
    "summarise_cell",
]


@dataclass(frozen=True)
class Split:
    """Which held-out plants and episodes a split uses."""

    name: str
    """``"validation"``, ``"validation2"``, ``"validation3"``, ``"validation4"`` or ``"test"``."""
    plant_seed: int
    """``seed`` of ``eval.closedloop.heldout_plants``."""
    episode_seed: int
    """``seed`` of ``eval.closedloop.ClosedLoopConfig`` (initial states and setpoints)."""


VALIDATION = Split("validation", plant_seed=1, episode_seed=1)
"""Where recipes and hyperparameters are chosen."""
VALIDATION2 = Split("validation2", plant_seed=3, episode_seed=3)
"""A second, fresh validation split, for choices made after many rounds on ``VALIDATION``'s episodes."""
VALIDATION3 = Split("validation3", plant_seed=4, episode_seed=4)
"""A third, for rounds after ``VALIDATION2`` had scored many candidates."""
VALIDATION4 = Split("validation4", plant_seed=5, episode_seed=5)
"""A fourth, for a round whose candidates follow from ``VALIDATION3``'s rounds."""
TEST = Split("test", plant_seed=2, episode_seed=2)
"""What is reported; no choice looks at it."""
SPLITS: dict[str, Split] = {s.name: s for s in (VALIDATION, VALIDATION2, VALIDATION3, VALIDATION4, TEST)}
TUNING_SEED = 0
"""Plant and episode seed used for tuning before the protocol; neither a validation nor a test split."""

MIN_PLANTS = 8
MIN_EPISODES = 16
MIN_TRAINING_SEEDS = 3
PROTOCOL_T = 50


def is_validation(split: str) -> bool:
    """Whether ``split`` names one of the validation splits (where choices are made), not the test split."""
    return split in SPLITS and split != TEST.name


@dataclass(frozen=True)
class Protocol:
    """A declared evaluation protocol: split, sizes, training seeds, bootstrap. Stored in results JSON."""

    split: str = "test"
    """A validation split (``"validation"``, ``"validation2"`` to ``"validation4"``: choose recipes), or ``"test"``
    (report)."""
    n_plants: int = MIN_PLANTS
    """Held-out plants per cell (protocol: >= 8)."""
    episodes: int = MIN_EPISODES
    """Episodes per plant (protocol: 16)."""
    training_seeds: tuple[int, ...] = (0, 1, 2)
    """Seeds of the training runs (data and model); protocol: >= 3 of them."""
    T: int = PROTOCOL_T
    """Steps per episode (protocol: 50)."""
    scenarios: tuple[str, ...] = ALL_SCENARIOS
    """Setpoint scenarios, each of ``datagen.setpoints.ALL_SCENARIOS``."""
    n_boot: int = 2000
    """Bootstrap replicates of ``ci``."""
    confidence: float = 0.95
    """Coverage of ``ci``."""
    bootstrap_seed: int = 0
    """Seed of the bootstrap's ``numpy.random.Generator``."""

    def __post_init__(self):
        if self.split not in SPLITS:
            raise InputError(f"unknown split {self.split!r}; choose one of {', '.join(SPLITS)}")
        object.__setattr__(self, "training_seeds", tuple(int(s) for s in self.training_seeds))
        object.__setattr__(self, "scenarios", tuple(self.scenarios))
        if len(set(self.training_seeds)) != len(self.training_seeds) or not self.training_seeds:
            raise InputError(f"training seeds must be distinct and at least one, got {list(self.training_seeds)}")
        bad = [s for s in self.scenarios if s not in ALL_SCENARIOS]
        if bad:
            raise InputError(f"unknown scenario {bad[0]!r}; scenarios are {','.join(ALL_SCENARIOS)}")
        for name in ("n_plants", "episodes", "n_boot"):
            if getattr(self, name) < 1:
                raise InputError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.T < 2:
            raise InputError(f"T must be >= 2, got {self.T}")
        if not 0.0 < self.confidence < 1.0:
            raise InputError(f"confidence must lie in (0, 1), got {self.confidence}")

    @property
    def seeds(self) -> Split:
        """The plant and episode seeds of ``split``."""
        return SPLITS[self.split]

    @property
    def shortfalls(self) -> list[str]:
        """Where this protocol is smaller than a published cell needs (empty: it meets the protocol)."""
        out = []
        if self.n_plants < MIN_PLANTS:
            out.append(f"{self.n_plants} plants < {MIN_PLANTS}")
        if self.episodes < MIN_EPISODES:
            out.append(f"{self.episodes} episodes < {MIN_EPISODES}")
        if len(self.training_seeds) < MIN_TRAINING_SEEDS:
            out.append(f"{len(self.training_seeds)} training seeds < {MIN_TRAINING_SEEDS}")
        if self.T != PROTOCOL_T:
            out.append(f"T = {self.T}, not {PROTOCOL_T}")
        return out

    @property
    def publishable(self) -> bool:
        """True when these are test numbers at the protocol's sizes."""
        return self.split == "test" and not self.shortfalls

    def plants(self, topology: str, N: int, family: str, **plant_kwargs) -> list:
        """The split's ``n_plants`` held-out plants (``heldout_plants(..., seed=split.plant_seed)``)."""
        from .closedloop import heldout_plants

        return heldout_plants(topology, N, family, n=self.n_plants, seed=self.seeds.plant_seed, **plant_kwargs)

    def closed_loop_config(self, **over):
        """``ClosedLoopConfig`` of the split's episodes (``seed=split.episode_seed``)."""
        from .closedloop import ClosedLoopConfig

        kw = dict(scenarios=self.scenarios, episodes=self.episodes, T=self.T, seed=self.seeds.episode_seed)
        kw.update(over)
        return ClosedLoopConfig(**kw)

    def to_dict(self) -> dict:
        """JSON-ready: every field, the split's seeds, the shortfalls and whether it is publishable."""
        d = asdict(self)
        d["training_seeds"] = list(self.training_seeds)
        d["scenarios"] = list(self.scenarios)
        d["plant_seed"] = self.seeds.plant_seed
        d["episode_seed"] = self.seeds.episode_seed
        d.update({name: asdict(split) for name, split in SPLITS.items()})
        d["shortfalls"] = self.shortfalls
        d["publishable"] = self.publishable
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Protocol":
        names = {f for f in cls.__dataclass_fields__}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})


def _as_spe(x, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 2:
        arr = arr[None]
    if arr.ndim != 3 or arr.size == 0:
        raise ValueError(f"{name} must be (seeds, plants, episodes) or (plants, episodes), got shape {arr.shape}")
    return arr


def _cell_stat(x: np.ndarray) -> np.ndarray:
    """(..., S, P, E) -> (...): mean over seeds of the median over all plants' episodes."""
    flat = x.reshape(x.shape[:-2] + (-1,))
    return np.median(flat, axis=-1).mean(axis=-1)


def bootstrap_interval(
    values,
    rng: np.random.Generator,
    *,
    reference=None,
    n_boot: int = 2000,
    confidence: float = 0.95,
) -> tuple[tuple[float, float], tuple[float, float] | None]:
    """Percentile bootstrap interval of the cell statistic, resampling training seeds and plants.

    Parameters
    ----------
    values : array_like, (S, P, E) or (P, E)
        Per-episode scores: S training seeds, P plants, E episodes (the same plants for every seed).
    rng : numpy.random.Generator
    reference : array_like, (P, E) or (S_ref, P, E), optional
        The oracle's scores on the same plants and episodes; when given, the ratio statistic
        ``stat(values) / stat(reference)`` is bootstrapped too, with the same plant draws (paired).
    n_boot, confidence : int, float

    Returns
    -------
    ci : (lo, hi) of ``mean over seeds of median over episodes``.
    ratio_ci : (lo, hi) of the ratio to the reference, or None without a reference.
    """
    v = _as_spe(values, "values")
    S, P, _ = v.shape
    si = rng.integers(0, S, size=(n_boot, S))
    pi = rng.integers(0, P, size=(n_boot, P))
    boot = _cell_stat(v[si[:, :, None], pi[:, None, :]])  # (n_boot,)
    q = (0.5 * (1 - confidence), 0.5 * (1 + confidence))
    ci = tuple(float(x) for x in np.quantile(boot, q))
    if reference is None:
        return ci, None
    r = _as_spe(reference, "reference")
    if r.shape[1:] != v.shape[1:]:
        raise ValueError(f"reference has plants x episodes {r.shape[1:]}, values {v.shape[1:]}; they must match")
    every = np.arange(r.shape[0])[None, :, None]
    ref = _cell_stat(r[every, pi[:, None, :]])  # (n_boot,), every reference seed on the same plant draw
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(ref > 0, boot / ref, np.nan)
    ratio_ci = tuple(float(x) for x in np.nanquantile(ratio, q)) if np.isfinite(ratio).any() else (np.nan, np.nan)
    return ci, ratio_ci


def paired_ratio(values, reference, rng: np.random.Generator, *, n_boot: int = 2000,
                 confidence: float = 0.95) -> dict:
    """``values``' cell statistic over ``reference``'s on the same plants and episodes, with its paired interval.

    Parameters
    ----------
    values, reference : array_like, (S, P, E) or (P, E)
        Per-episode scores of two controllers on the same P plants and E episodes (e.g. the DDPM's S training
        seeds and PID's one run).
    rng : numpy.random.Generator
    n_boot, confidence : int, float

    Returns
    -------
    dict with ``ratio`` (``stat(values) / stat(reference)``, NaN when the reference's is 0) and ``ratio_ci``
    (the percentile bootstrap interval of that ratio, both resampled with the same plant draws, so the spread
    between plants that both controllers see cancels).
    """
    v, r = _as_spe(values, "values"), _as_spe(reference, "reference")
    ref = float(_cell_stat(r))
    _, ci = bootstrap_interval(v, rng, reference=r, n_boot=n_boot, confidence=confidence)
    return {"ratio": float(_cell_stat(v)) / ref if ref > 0 else float("nan"), "ratio_ci": list(ci)}


def stack_results(results: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed ``ClosedLoopResult``s of one controller and scenario -> band, nrmse arrays (S, P, E).

    Every result must cover the same plants with the same number of episodes each (``plant_index``).
    """
    bands, errs = [], []
    for r in results:
        idx = np.asarray(r.plant_index)
        plants = np.unique(idx)
        counts = {int((idx == p).sum()) for p in plants}
        if len(counts) != 1:
            raise ValueError("every plant must have the same number of episodes")
        order = np.argsort(idx, kind="stable")
        shape = (plants.size, counts.pop())
        bands.append(np.asarray(r.band)[order].reshape(shape))
        errs.append(np.asarray(r.nrmse)[order].reshape(shape))
    if len({b.shape for b in bands}) != 1:
        raise ValueError("every seed must cover the same plants and episodes")
    return np.stack(bands), np.stack(errs)


def summarise_cell(
    band,
    nrmse,
    oracle_band,
    oracle_nrmse,
    rng: np.random.Generator,
    *,
    n_boot: int = 2000,
    confidence: float = 0.95,
) -> dict:
    """The published entry of one (controller, scenario) cell.

    Parameters
    ----------
    band, nrmse : array_like, (S, P, E) or (P, E)
        Per-episode band reward and normalised RMSE for S training seeds (baselines: S = 1), P plants,
        E episodes.
    oracle_band, oracle_nrmse : array_like, (P, E) or (S_o, P, E)
        The oracle on the same plants and episodes.
    rng : numpy.random.Generator
        Drives the bootstrap.
    n_boot, confidence : int, float

    Returns
    -------
    dict with ``median_band_reward`` (mean over seeds of the median band reward), ``per_seed`` (the S
    medians), ``ratio_to_oracle``, ``ci`` and ``ratio_ci`` (bootstrap intervals over plants x seeds),
    ``median_nrmse`` (mean over seeds of the median NRMSE), ``nrmse_ratio`` (over the oracle's; > 1 is
    worse), ``nrmse_ci``, ``oracle_median_band_reward``, ``oracle_median_nrmse``, ``seeds``, ``plants``,
    ``episodes``.
    """
    b, e = _as_spe(band, "band"), _as_spe(nrmse, "nrmse")
    ob, oe = _as_spe(oracle_band, "oracle_band"), _as_spe(oracle_nrmse, "oracle_nrmse")
    if b.shape != e.shape:
        raise ValueError(f"band has shape {b.shape} but nrmse has shape {e.shape}; they must match")
    per_seed = [median_band_reward(b[s].ravel()) for s in range(b.shape[0])]
    value = float(np.mean(per_seed))
    err = float(_cell_stat(e))
    o_val, o_err = float(_cell_stat(ob)), float(_cell_stat(oe))
    ci, ratio_ci = bootstrap_interval(b, rng, reference=ob, n_boot=n_boot, confidence=confidence)
    nrmse_ci, _ = bootstrap_interval(e, rng, n_boot=n_boot, confidence=confidence)
    return {
        "median_band_reward": value,
        "per_seed": [float(x) for x in per_seed],
        "ratio_to_oracle": value / o_val if o_val > 0 else float("nan"),
        "ci": list(ci),
        "ratio_ci": list(ratio_ci),
        "median_nrmse": err,
        "nrmse_ratio": err / o_err if o_err > 0 else float("nan"),
        "nrmse_ci": list(nrmse_ci),
        "oracle_median_band_reward": o_val,
        "oracle_median_nrmse": o_err,
        "seeds": int(b.shape[0]),
        "plants": int(b.shape[1]),
        "episodes": int(b.shape[2]),
    }
