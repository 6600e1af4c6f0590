"""Simulate and write shards of runs, in this process, in worker processes, or on a dask.distributed cluster.

A shard is a contiguous range of runs ``[start, stop)``; shard k is written by whoever computes it
(``make_shard``: this process, a pool worker or a dask worker) as ``<out>.shards/shard-<k>.h5``, so no
array travels back to the main process (``datagen.layout`` describes the files). Everything random about
run r comes from its own seed, ``SeedSequence(seed, spawn_key=(1, r))`` (the r-th child of the root's second child, as
``SeedSequence(seed).spawn(2)[1].spawn(R)[r]``), and plant p from ``SeedSequence(seed, spawn_key=(0, p))``.
Shard boundaries are fixed by the config, never by the worker count, so the arrays are identical with any
number of workers and with either executor.

So the shards of a killed run are the shards of a rerun with any other worker count or executor, and
``make_shard`` keeps a complete one instead of computing it again. A worker holds one shard in memory at
a time (its float64 simulation and the float32 arrays it writes), whatever R is.
"""

from __future__ import annotations

import os
import signal
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from functools import lru_cache
from multiprocessing import get_all_start_methods, get_context
from typing import Callable, Iterator

import numpy as np

from .layout import ShardTarget, shard_is_complete, shard_name, write_shard
from .plant import Plant, make_plant
from .policies import draw_episode, rollout
from .errors import InputError
from .threads import one_blas_thread

__all__ = ["plant_seed", "run_seed", "build_plant", "shard_ranges", "simulate_shard", "make_shard", "ShardRunner"]


def plant_seed(seed: int, p: int) -> np.random.SeedSequence:
    """Seed of plant p: ``SeedSequence(seed).spawn(2)[0].spawn(P)[p]``."""
    return np.random.SeedSequence(seed, spawn_key=(0, p))


def run_seed(seed: int, r: int) -> np.random.SeedSequence:
    """Seed of run r: ``SeedSequence(seed).spawn(2)[1].spawn(R)[r]``."""
    return np.random.SeedSequence(seed, spawn_key=(1, r))


@lru_cache(maxsize=8)
def _cached_plant(spec: tuple, p: int) -> Plant:
    (topology, N, family, block, dt, coupling, boundary, rescale, seed, options) = spec
    return make_plant(topology, N, family, block=block, dt=dt, coupling=coupling, boundary=boundary,
                      rescale_coupling=rescale, cell_options=dict(options) if options else None,
                      rng=np.random.default_rng(plant_seed(seed, p)))  # make_plant runs with one BLAS thread


def build_plant(cfg: dict, p: int) -> Plant:
    """Plant p of a generation config (a ``GenerateConfig`` as dict), built once per process."""
    spec = (cfg["topology"], cfg["grid"], cfg["family"], cfg["subsystem_block"], cfg["dt"], cfg["coupling"],
            cfg["boundary"], cfg["rescale_coupling"], cfg["seed"], _cell_options(cfg))
    return _cached_plant(spec, p)


def _cell_options(cfg: dict):
    """The ``random`` family's options of a config as a hashable tuple of items (None for other families)."""
    if cfg.get("family") != "random":
        return None
    return (("max_order", cfg.get("max_order", 3)), ("gain_range", tuple(cfg.get("gain_range", (0.07, 20.0)))),
            ("sign", cfg.get("sign", "mixed")), ("feedthrough", cfg.get("feedthrough", 0.0)))


def shard_ranges(runs: int, shard_runs: int) -> Iterator[tuple[int, int]]:
    """Consecutive ``(start, stop)`` ranges of at most ``shard_runs`` runs covering ``range(runs)``."""
    for start in range(0, runs, shard_runs):
        yield start, min(runs, start + shard_runs)


def simulate_shard(cfg: dict, start: int, stop: int) -> dict[str, np.ndarray | int]:
    """Simulate runs ``start … stop-1`` of a generation config.

    Run r uses plant ``r % plants``; runs of the same plant are stepped together as one batch.

    Returns
    -------
    shard : dict
        ``start`` (int); ``states`` (n, T+1, N, N), ``actions`` (n, T, N, N), ``setpoints``
        (n, T+1, N, N, only for the ``setpoint`` policy), ``x0`` (n, n_x), all float32;
        ``run_plant`` (n,) int32; n = stop - start.

    Runs with one BLAS thread (``datagen.threads``): the products are sparse or small.
    """
    with one_blas_thread():
        return _simulate_shard(cfg, start, stop)


def _simulate_shard(cfg: dict, start: int, stop: int) -> dict[str, np.ndarray | int]:
    T, N, P = cfg["steps"], cfg["grid"], cfg["plants"]
    runs = np.arange(start, stop)
    n = runs.size
    out: dict[str, np.ndarray | int] = {"start": start, "run_plant": (runs % P).astype(np.int32)}
    for p in np.unique(runs % P):
        plant = build_plant(cfg, int(p))
        idx = np.flatnonzero(runs % P == p)
        m = idx.size
        a0 = np.empty((m, N, N))
        batch: dict[str, np.ndarray] = {}
        for i, r in enumerate(runs[idx]):  # per-run draws (cheap); the simulation below is batched
            rng = np.random.default_rng(run_seed(cfg["seed"], int(r)))
            a0[i] = plant.initial_actions(1, rng, state_block=cfg["state_block"])[0]
            episode = draw_episode(cfg["policy"], plant, T, rng, input_block=cfg["input_block"],
                                   scenario=cfg["scenario"], noise=cfg["noise"], smooth_sigma=cfg["smooth_sigma"],
                                   noise_low=cfg.get("noise_low"))
            for key, arr in episode.items():
                if key not in batch:  # actions are stored as float32; setpoints and noise stay float64
                    batch[key] = np.empty((m,) + arr.shape, np.float32 if key == "actions" else np.float64)
                batch[key][i] = arr
        x0 = plant.steady_state(a0)  # = plant.reset(...) run by run, in one sparse solve
        states, actions = rollout(plant, x0, T, dtype=np.float32, **batch)
        if P == 1:
            out.update(states=states, actions=actions, x0=x0.astype(np.float32))
            if "setpoints" in batch:
                out["setpoints"] = batch["setpoints"].astype(np.float32)
            continue
        for key, arr in (("states", states), ("actions", actions), ("x0", x0), ("setpoints", batch.get("setpoints"))):
            if arr is None:
                continue
            if key not in out:
                out[key] = np.empty((n,) + arr.shape[1:], dtype=np.float32)
            out[key][idx] = arr
    return out


def make_shard(cfg: dict, k: int, start: int, stop: int, target: ShardTarget) -> dict:
    """Task of one worker: make shard k in ``target.folder`` hold runs ``start … stop-1`` of ``cfg``.

    A shard already there is kept when ``layout.shard_is_complete`` (same key and range, every checksum
    valid); otherwise the runs are simulated (``simulate_shard``, one BLAS thread) and written
    (``layout.write_shard``, write-then-rename). ``target.folder`` is absolute: on a cluster it must be on a filesystem every worker
    sees at the same path.

    Returns
    -------
    result : dict
        ``k``, ``start``, ``stop``, ``bytes`` (file size), ``computed`` (False when an existing shard was kept);
        no arrays.
    """
    path = os.path.join(target.folder, shard_name(k))
    if shard_is_complete(path, cfg, target.key, start, stop, target.n_x):
        return {"k": k, "start": start, "stop": stop, "bytes": os.path.getsize(path), "computed": False}
    shard = simulate_shard(cfg, start, stop)  # one BLAS thread inside
    nbytes = write_shard(target, k, shard, cfg)
    return {"k": k, "start": start, "stop": stop, "bytes": nbytes, "computed": True}


def _noop() -> None:
    return None


def _die_with_parent(parent: int) -> None:
    """Pool-worker initializer: exit when the parent process dies. Forked workers share the task pipe's write
    end, so a SIGKILLed parent would leave them blocked on it forever, each holding a copy of the plants.
    Linux ``prctl(PR_SET_PDEATHSIG, SIGKILL)``; elsewhere a no-op."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # 1 = PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)


class ShardRunner:
    """Runs shards of a generation config; a context manager that owns the pool or dask client.

    Parameters
    ----------
    cfg : dict
        The generation config as a dict (``dataclasses.asdict(GenerateConfig)``).
    workers : int
        1 runs in this process (``executor="process"``); more uses a process pool of that size. On Linux
        the pool forks (no re-import, plants already built are inherited) and every worker is started on
        entering the context, so a file opened afterwards is never shared with a child.
    executor : {"process", "dask"}
        ``dask`` submits the same ``make_shard`` to a dask.distributed cluster: the one at ``scheduler``
        if given (its workers must see the shard folder at the same path: a shared filesystem), else a
        ``LocalCluster`` of ``workers`` single-threaded workers (processes, or threads in this process
        when ``dask_processes`` is False).

    Example::

        with ShardRunner(cfg, workers=2) as runner:
            runner.run([(k, a, b, target) for k, (a, b) in enumerate(shard_ranges(R, 64))], handle)
    """

    def __init__(self, cfg: dict, *, workers: int = 1, executor: str = "process", scheduler: str | None = None,
                 dask_processes: bool = True):
        self.cfg, self.workers, self.executor = cfg, workers, executor
        self.scheduler, self.dask_processes = scheduler, dask_processes
        self._pool = self._client = self._cluster = None

    def __enter__(self) -> "ShardRunner":
        if self.executor == "dask":
            try:  # optional extra: imported only when asked for
                from dask.distributed import Client, LocalCluster
            except ImportError:
                raise InputError("--executor dask needs dask.distributed: pip install 'setpoint-diffusion[dask]'") from None
            if self.scheduler:
                try:
                    self._client = Client(self.scheduler, timeout="10s")
                except (OSError, TimeoutError, ValueError) as exc:
                    raise InputError(f"cannot reach the dask scheduler at {self.scheduler!r} ({exc})") from None
            else:
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1,
                                             processes=self.dask_processes, dashboard_address=None)
                self._client = Client(self._cluster)
        elif self.workers > 1:
            method = "fork" if "fork" in get_all_start_methods() else "spawn"
            self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=get_context(method),
                                             initializer=_die_with_parent, initargs=(os.getpid(),))
            self._pool.submit(_noop).result()  # with fork, every worker starts now
        return self

    def __exit__(self, *exc) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()

    def run(self, tasks: list[tuple], handle: Callable[[dict], None], fn: Callable[..., dict] | None = None) -> None:
        """Call ``fn(cfg, *task)`` (default ``make_shard``) for every task and ``handle(result)`` for each result,
        in completion order. Results are small (shards are written by the workers themselves); the pool keeps
        ``2 × workers`` tasks in flight, a dask cluster gets them all and schedules them itself."""
        fn = fn or make_shard
        todo = list(tasks)
        if self._client is not None:
            from dask.distributed import as_completed

            futures = [self._client.submit(fn, self.cfg, *task, pure=False) for task in todo]
            for fut in as_completed(futures):
                handle(fut.result())
                fut.release()
        elif self._pool is not None:
            pending: set = set()
            in_flight = 2 * self.workers
            while todo or pending:
                while todo and len(pending) < in_flight:
                    pending.add(self._pool.submit(fn, self.cfg, *todo.pop(0)))
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    handle(fut.result())
        else:
            for task in todo:
                handle(fn(self.cfg, *task))
