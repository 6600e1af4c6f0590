"""Training windows from a dataset file (DESIGN §3, §8): validation, split by run, normalisation.

Both layouts of ``datagen.layout`` read alike: schema 1 (one file) and schema 2 (a root whose virtual
datasets read the runs from ``<root>.shards/``; ``check_file`` refuses a root whose shard files are missing).

    from diffusion.data import load_data
    data = load_data("data/x.h5", history=0, target="auto", val_fraction=0.1, seed=0)
    data.train[0]            # (C, N, N) float32 raw units, channels as data.channels
    data.mean, data.std      # (C,) fitted on data.train only

A window at step t (t = 1 + H ... T-1 of each run, H = ``history``) holds, in this channel order,
``s_{t-1}, a_{t-1}, s_t, a_t, X, s_{t-2}, a_{t-2}, ..., s_{t-1-H}, a_{t-1-H}`` with names
``CHANNELS + ("s_prev2", "a_prev2", ...)``. ``X`` (channel ``s_next``) is ``s_{t+1}`` for
``target="s_next"`` (hindsight relabelling), ``setpoints[t+1]`` for ``target="setpoint"``, and one of the
two per window (a fixed coin flip from the seed) for ``target="mix"``. Windows are built from the file's
``states``/``actions`` (``windows`` is checked against them), so history and targets need no second copy.
"""

from __future__ import annotations

import numbers
import os
from dataclasses import dataclass

import h5py
import numpy as np
import torch

from datagen.layout import missing_shards
from datagen.schema import CHANNELS, SCHEMA_VERSIONS
from datagen.errors import InputError

__all__ = ["TARGETS", "WindowDataset", "WindowData", "StepBatchSampler", "channel_names", "load_data", "check_file",
           "stack_batch", "rank_seed"]

TARGETS = ("auto", "s_next", "setpoint", "mix")
"""What channel ``s_next`` holds in training; ``auto`` = ``setpoint`` when the file has setpoints."""

IN_MEMORY_BYTES = 1 << 30
"""``in_memory="auto"`` loads ``states``/``actions``/``setpoints`` when together they are smaller."""


def channel_names(history: int) -> tuple[str, ...]:
    """Model channels for ``history`` extra steps: ``CHANNELS`` then ``s_prev2, a_prev2, s_prev3, ...``."""
    extra = []
    for k in range(2, history + 2):
        extra += [f"s_prev{k}", f"a_prev{k}"]
    return CHANNELS + tuple(extra)


def _fail(path, what: str) -> InputError:
    return InputError(f"{path}: {what}")


@dataclass(frozen=True)
class FileInfo:
    """Shape of a checked dataset file: R runs of T steps on an N×N grid."""

    path: str
    runs: int
    steps: int
    grid: int
    has_setpoints: bool
    nbytes: int


def check_file(path: str | os.PathLike) -> FileInfo:
    """Check that ``path`` is a whole dataset (schema 1, or a schema-2 root with all its shards) with finite
    float32 data; raise ``InputError`` if not."""
    path = str(path)
    if not os.path.exists(path):
        raise _fail(path, "no such file")
    if os.path.isdir(path) or not h5py.is_hdf5(path):
        raise _fail(path, "not an HDF5 file (expected a dataset from `python -m datagen`)")
    try:
        with h5py.File(path, "r") as f:
            return _check_open(path, f)
    except OSError as exc:
        msg = " ".join(str(exc).split())
        raise _fail(path, f"cannot be read, truncated or corrupt ({msg})") from None


def _as_int(value) -> int | None:
    """An integer attribute's value, or None when it is not one (a string, a list, a float with a fraction)."""
    if isinstance(value, (np.integer, int)) and not isinstance(value, (bool, np.bool_)):
        return int(value)
    if isinstance(value, (np.floating, float)) and float(value).is_integer():
        return int(value)
    return None


def _shown(value) -> str:
    return str(int(value)) if _as_int(value) is not None else repr(value.tolist() if hasattr(value, "tolist") else value)


def _check_open(path: str, f: h5py.File) -> FileInfo:
    version = f.attrs.get("schema_version")
    if version is None:
        raise _fail(path, "no schema_version attribute; not a dataset from `python -m datagen`")
    if _as_int(version) not in SCHEMA_VERSIONS:
        raise _fail(path, f"schema_version {_shown(version)}, this code reads "
                          f"{' and '.join(str(v) for v in SCHEMA_VERSIONS)}")
    for name in ("states", "actions", "windows"):
        if name not in f or not isinstance(f[name], h5py.Dataset):
            raise _fail(path, f"no '{name}' dataset (DESIGN §3)")
    names = ["states", "actions", "windows"] + (["setpoints"] if "setpoints" in f else [])
    missing = missing_shards(f, path)
    if missing:
        raise _fail(path, f"{len(missing)} shard file(s) missing, e.g. {missing[0]!r}; a schema-2 root reads its "
                          f"runs from the .shards folder next to it (move or copy the two together)")
    for name in names:
        if f[name].dtype != np.float32:
            raise _fail(path, f"'{name}' is {f[name].dtype}, expected float32")
    st, ac, wi = f["states"].shape, f["actions"].shape, f["windows"].shape
    if len(st) != 4 or st[2] != st[3]:
        raise _fail(path, f"'states' has shape {st}, expected (R, T+1, N, N)")
    R, T, N = st[0], st[1] - 1, st[2]
    if ac != (R, T, N, N):
        raise _fail(path, f"'actions' has shape {ac}, expected {(R, T, N, N)} to match 'states' {st}")
    if wi != (R * (T - 1), len(CHANNELS), N, N):
        raise _fail(path, f"'windows' has shape {wi}, expected {(R * (T - 1), len(CHANNELS), N, N)}")
    if "setpoints" in f and f["setpoints"].shape != st:
        raise _fail(path, f"'setpoints' has shape {f['setpoints'].shape}, expected {st} like 'states'")
    if T < 2 or R < 1:
        raise _fail(path, f"{R} runs of {T} steps hold no window (need T >= 2)")
    for key, value in (("N", N), ("T", T)):
        if key in f.attrs and _as_int(f.attrs[key]) != value:
            raise _fail(path, f"attribute {key}={_shown(f.attrs[key])} but the arrays say {value}")
    for name in (n for n in names if n != "windows"):  # windows is checked against states/actions below
        ds = f[name]
        chunk = max(1, (64 << 20) // max(1, ds[0].nbytes))
        for i in range(0, R, chunk):
            finite = np.isfinite(ds[i:i + chunk]).reshape(min(chunk, R - i), -1).all(axis=1)
            if not finite.all():
                raise _fail(path, f"'{name}' holds NaN or Inf (run {i + int(np.argmin(finite))})")
    s, a = f["states"], f["actions"]
    for i, (r, t) in ((0, (0, 1)), (len(f["windows"]) - 1, (R - 1, T - 1))):
        expect = np.stack([s[r, t - 1], a[r, t - 1], s[r, t], a[r, t], s[r, t + 1]])
        if not np.array_equal(f["windows"][i], expect):
            raise _fail(path, f"'windows'[{i}] is not [s_(t-1), a_(t-1), s_t, a_t, s_(t+1)] of run {r}, t={t}")
    nbytes = sum(f[n].nbytes for n in names if n != "windows")
    return FileInfo(path, R, T, N, "setpoints" in f, nbytes)


class _Source:
    """The arrays of one file, in memory or read lazily (h5py opened once per process/DataLoader worker)."""

    def __init__(self, info: FileInfo, in_memory: bool, use_setpoints: bool):
        self.path, self.in_memory, self.use_setpoints = info.path, in_memory, use_setpoints
        self._file, self._pid, self.arrays = None, None, None
        if in_memory:
            try:
                with h5py.File(self.path, "r") as f:
                    self.arrays = {n: f[n][...] for n in self._names()}
            except OSError as exc:
                raise _fail(self.path, f"cannot be read ({' '.join(str(exc).split())})") from None

    def _names(self):
        return ("states", "actions") + (("setpoints",) if self.use_setpoints else ())

    def __getstate__(self):  # a DataLoader worker re-opens the file itself
        state = dict(self.__dict__)
        state["_file"], state["_pid"] = None, None
        return state

    def get(self):
        """Dict name -> array-like ((R, T+1, N, N) numpy arrays or h5py datasets)."""
        if self.arrays is not None:
            return self.arrays
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = h5py.File(self.path, "r"), os.getpid()
        return {n: self._file[n] for n in self._names()}


class WindowDataset(torch.utils.data.Dataset):
    """Windows of the runs ``runs`` of a file: items (C, N, N) float32 in raw units, channels as ``channels``.

    ``__getitems__`` returns a whole batch (B, C, N, N) at once (a DataLoader uses it with
    ``collate_fn=stack_batch``).
    """

    def __init__(self, source: _Source, runs: np.ndarray, steps: int, history: int, target: str,
                 mix_choice: np.ndarray | None, opening: bool = False, first_weight: int = 1):
        self.source, self.runs, self.history, self.target = source, np.asarray(runs, np.int64), history, target
        # opening: the windows of t = 1 ... history too, their steps before the run's start filled as
        # DiffusionController.window fills them (the run's s_0 and a zero action)
        self.opening = bool(opening) and history > 0
        self.t0 = 1 if self.opening else 1 + history
        self.per_run = steps - self.t0
        # first_weight: each run's first window (t = t0) is indexed this many times, the others once
        self.first_weight = int(first_weight)
        self.block = self.per_run + self.first_weight - 1
        self.mix_choice = mix_choice  # (R, T+1) bool: True = setpoint in channel s_next (target "mix")
        self.channels = channel_names(history)

    def __len__(self) -> int:
        return len(self.runs) * self.block

    def index(self, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run and step (r, t) of window indices ``i``."""
        i = np.asarray(i, np.int64)
        if i.size and (i.min() < 0 or i.max() >= len(self)):
            raise IndexError(f"window index out of range 0..{len(self) - 1}")
        return self.runs[i // self.block], self.t0 + np.maximum(i % self.block - (self.first_weight - 1), 0)

    def _use_setpoint(self, r, t):
        if self.target == "setpoint":
            return np.ones(len(r), bool)
        if self.target == "mix":
            return self.mix_choice[r, t]
        return np.zeros(len(r), bool)

    def gather(self, r: np.ndarray, t: np.ndarray) -> np.ndarray:
        """(B, C, N, N) float32 windows at runs ``r`` and steps ``t``."""
        arr = self.source.get()
        use_sp = self._use_setpoint(r, t)
        if self.source.in_memory:
            s, a = arr["states"], arr["actions"]
            nxt = s[r, t + 1]
            if use_sp.any():
                nxt = np.where(use_sp[:, None, None], arr["setpoints"][r, t + 1], nxt)
            chans = [s[r, t - 1], a[r, t - 1], s[r, t], a[r, t], nxt]
            for k in range(2, self.history + 2):
                j = t - k
                if self.opening and j.min() < 0:  # before the start: s_0 and a zero action
                    before = (j < 0)[:, None, None]
                    chans += [s[r, np.maximum(j, 0)], np.where(before, 0.0, a[r, np.maximum(j, 0)]).astype(a.dtype)]
                else:
                    chans += [s[r, j], a[r, j]]
            return np.stack(chans, axis=1)
        out = []
        for ri, ti, sp in zip(r, t, use_sp):  # one contiguous read per array and window
            lo = ti - 1 - self.history
            pad = max(0, -lo)  # steps before the run's start (opening windows only)
            s = arr["states"][ri, lo + pad:ti + 2][::-1]  # s_{t+1}, s_t, s_{t-1}, ..., s_lo
            a = arr["actions"][ri, lo + pad:ti + 1][::-1]  # a_t, a_{t-1}, ..., a_lo
            if pad:
                s = np.concatenate([s, np.repeat(s[-1:], pad, axis=0)])
                a = np.concatenate([a, np.zeros((pad,) + a.shape[1:], a.dtype)])
            nxt = arr["setpoints"][ri, ti + 1] if sp else s[0]
            chans = [s[2], a[1], s[1], a[0], nxt]
            for k in range(2, self.history + 2):
                chans += [s[k + 1], a[k]]
            out.append(np.stack(chans))
        return np.stack(out)

    def __getitem__(self, i: int) -> torch.Tensor:
        r, t = self.index(np.array([i]))
        return torch.from_numpy(self.gather(r, t)[0])

    def __getitems__(self, indices) -> torch.Tensor:
        r, t = self.index(np.asarray(indices))
        return torch.from_numpy(self.gather(r, t))

    def run_windows(self, run: int) -> np.ndarray:
        """All windows of one run, (per_run, C, N, N)."""
        t = np.arange(self.t0, self.t0 + self.per_run)
        return self.gather(np.full(len(t), run), t)


def stack_batch(batch):
    """``collate_fn`` for ``WindowDataset.__getitems__`` (already one tensor)."""
    return batch if isinstance(batch, torch.Tensor) else torch.stack(batch)


@dataclass(frozen=True)
class WindowData:
    """Train and validation windows of one file, split by run, with the normalisation of the train split.

    ``mean``/``std``: (C,) float64 per channel of ``channels`` over every cell of every training window.
    ``step_p95``: 95th percentile of |s_{t+1} - s_t| (raw units) over the training windows' cells.
    ``target``: what channel ``s_next`` holds (``auto`` resolved).
    """

    path: str
    train: WindowDataset
    val: WindowDataset | None
    channels: tuple[str, ...]
    grid: int
    mean: np.ndarray
    std: np.ndarray
    step_p95: float
    target: str
    history: int
    train_runs: np.ndarray
    val_runs: np.ndarray
    info: FileInfo


def _resolve_target(target: str, info: FileInfo) -> str:
    if target not in TARGETS:
        raise InputError(f"unknown target {target!r}; targets are {','.join(TARGETS)}")
    if target == "auto":
        return "setpoint" if info.has_setpoints else "s_next"
    if target in ("setpoint", "mix") and not info.has_setpoints:
        raise _fail(info.path, f"target {target!r} needs 'setpoints' in the file (generate with the setpoint policy)")
    return target


def split_runs(runs: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train_runs, val_runs), sorted; a seeded permutation takes round(val_fraction * runs) runs (>= 1)."""
    if not 0.0 <= val_fraction < 1.0:
        raise InputError(f"val fraction {val_fraction} must be in [0, 1)")
    n_val = 0 if val_fraction == 0 or runs < 2 else min(runs - 1, max(1, round(val_fraction * runs)))
    perm = np.random.default_rng([seed, 0x5E]).permutation(runs)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _fit(train: WindowDataset) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-channel mean/std (float64) and step_p95 over the training windows, one run at a time."""
    C = len(train.channels)
    total, sq, count, steps = np.zeros(C), np.zeros(C), 0, []
    for r in train.runs:
        w = train.run_windows(int(r)).astype(np.float64)
        total += w.sum(axis=(0, 2, 3))
        sq += np.square(w).sum(axis=(0, 2, 3))
        count += w.shape[0] * w.shape[2] * w.shape[3]
        s = train.source.get()["states"]
        st = np.asarray(s[int(r), train.t0:train.t0 + train.per_run + 1], np.float64)
        steps.append(np.abs(np.diff(st, axis=0)).ravel())
    mean = total / count
    std = np.sqrt(np.maximum(sq / count - mean**2, 0.0))
    std = np.where(std < 1e-6, 1.0, std)  # a constant channel (e.g. zero setpoints): leave it unscaled
    steps = np.concatenate(steps)
    if steps.size > 4_000_000:  # a deterministic subsample is plenty for a percentile
        steps = steps[:: steps.size // 4_000_000 + 1]
    return mean, std, float(np.percentile(steps, 95))


def check_first_weight(first_weight) -> int:
    """``InputError`` unless ``first_weight`` is an int >= 1 (not a bool, not a float such as 3.0)."""
    if isinstance(first_weight, bool) or not isinstance(first_weight, numbers.Integral) or first_weight < 1:
        raise InputError(f"first-weight must be an integer >= 1, got {first_weight!r}")
    return int(first_weight)


def load_data(path: str | os.PathLike, *, history: int = 0, target: str = "auto", val_fraction: float = 0.1,
              seed: int = 0, in_memory: bool | str = "auto", opening: bool = False, first_weight: int = 1) -> WindowData:
    """Check ``path`` (``check_file``), split its runs and fit the normalisation; see the module docstring.

    ``opening``: with ``history`` > 0, also the windows of each run's first ``history`` steps, whose steps
    before the run's start hold the run's ``s_0`` and a zero action, as the controller fills them at its first
    calls (without it those calls see windows no training window is like).

    ``first_weight``: each training run's first window (t0: the controller's first call when ``history`` is 0 or
    with ``opening``; its ``a_prev`` is the runner's ``a_0 = 0`` where the file's policy opens so, as the
    ``setpoint`` policy does) is indexed this many times per epoch, every other window once; the validation
    windows and the normalisation are unweighted.
    """
    check_first_weight(first_weight)
    info = check_file(path)
    target = _resolve_target(target, info)
    if history < 0:
        raise InputError(f"history {history} must be >= 0")
    if info.steps - 1 - history < 1:
        raise _fail(path, f"runs of {info.steps} steps hold no window with history {history} (need T >= {history + 2})")
    if in_memory == "auto":
        in_memory = info.nbytes <= IN_MEMORY_BYTES
    source = _Source(info, bool(in_memory), use_setpoints=target in ("setpoint", "mix"))
    mix = None
    if target == "mix":
        mix = np.random.default_rng([seed, 0x31]).random((info.runs, info.steps + 1)) < 0.5
    train_runs, val_runs = split_runs(info.runs, val_fraction, seed)
    train = WindowDataset(source, train_runs, info.steps, history, target, mix, opening, first_weight)
    val = WindowDataset(source, val_runs, info.steps, history, target, mix, opening) if len(val_runs) else None
    mean, std, p95 = _fit(train)
    return WindowData(str(path), train, val, train.channels, info.grid, mean, std, p95, target, history,
                      train_runs, val_runs, info)


class StepBatchSampler(torch.utils.data.Sampler):
    """Batches of steps ``start_step, start_step + 1, ...`` (endless), a pure function of (seed, step).

    Step k is in epoch e = k // P (P = n // G steps per epoch, G = batch * world) and takes positions
    [(k % P) G, (k % P + 1) G) of ``numpy.random.default_rng([seed, e]).permutation(n)``; process ``rank``
    takes its ``batch`` of those G. So a run resumed at any step sees the batches it would have seen.
    """

    def __init__(self, n: int, batch: int, seed: int, start_step: int = 0, rank: int = 0, world: int = 1):
        self.n, self.batch, self.seed, self.start, self.rank, self.world = n, batch, seed, start_step, rank, world
        self.per_epoch = n // (batch * world)
        if self.per_epoch < 1:
            raise InputError(f"only {n} training windows, fewer than one batch of {batch * world}; "
                             f"lower --batch-size or use a bigger dataset")

    def batch_at(self, step: int, perm: np.ndarray | None = None) -> list[int]:
        """This process's window indices at ``step``."""
        if perm is None:
            perm = np.random.default_rng([self.seed, step // self.per_epoch]).permutation(self.n)
        g = self.batch * self.world
        lo = (step % self.per_epoch) * g + self.rank * self.batch
        return perm[lo:lo + self.batch].tolist()

    def __iter__(self):
        step, epoch, perm = self.start, None, None
        while True:
            if step // self.per_epoch != epoch:
                epoch = step // self.per_epoch
                perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
            yield self.batch_at(step, perm)
            step += 1


def rank_seed(seed: int, rank: int) -> int:
    """A seed of its own for process ``rank`` of a run seeded ``seed`` (its noise generator)."""
    return int(np.random.SeedSequence([seed, rank, 0x7A]).generate_state(1)[0])
