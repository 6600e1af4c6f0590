"""Thread counts the toolkit chooses for itself, so a user never has to set ``OMP_NUM_THREADS`` (issue 19).

Two kinds of work, two rules:

- **Small dense and sparse linear algebra** (cell discretisation, eigenvalues, ``splu``, the simulator's
  products in ``datagen``): one BLAS thread (``one_blas_thread``, ``threadpoolctl``). These matrices
  are tiny (2×2 cells) or sparse, so a thread pool only adds hand-offs: on a busy 2-core machine a
  default OpenBLAS pool made one ``control.c2d`` of a 2×2 cell 25× slower (8 ms vs 0.33 ms).
- **torch** (UNet training and sampling): ``torch_threads_for(elements)`` threads, where ``elements`` is the
  number of pixels one UNet call processes (batch × N × N): one thread below ``PARALLEL_ELEMENTS``, else
  half the available cores (at least 1, at most ``MAX_TORCH_THREADS``), so one thread on a 2-core
  machine. Measured on this project's 2 shared cores under load (tiny UNet, one forward): 2 threads were
  3-70× *slower* than 1 at every size from B = 1 at N = 8 to B = 160 at N = 16 (an oversubscribed OpenMP
  pool spins), while on a quiet machine a second of 2 cores gains at most 2×; leaving half the cores free
  keeps the worst case bounded. ``torch_threads(n)`` applies a count for a block of work and restores the
  previous one (about 10 µs).

The user stays in charge: an explicit count (``threads=`` in ``DiffusionController``, ``--threads`` in
``diffusion train``) wins, and an ``OMP_NUM_THREADS`` the user set caps the automatic choice.

Example::

    with one_blas_thread():
        plant = make_plant("diffusion", 32, "second-order", rng=0)
    n = torch_threads_for(64 * 32 * 32)        # 1 on a 2-core machine, 4 on an 8-core one
    with torch_threads(n):
        ...
"""

from __future__ import annotations

import contextlib
import os
from typing import Iterator

__all__ = ["PARALLEL_ELEMENTS", "MAX_TORCH_THREADS", "available_cores", "one_blas_thread", "torch_threads_for",
           "resolve_threads", "torch_threads", "thread_settings"]

PARALLEL_ELEMENTS: int = 16384
"""Pixels per UNet call (batch × N × N) from which torch gets more than one thread."""

MAX_TORCH_THREADS: int = 8
"""Upper bound of the automatic torch thread count (small UNets stop scaling beyond a few threads)."""

_ENV_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


def available_cores() -> int:
    """Cores this process may run on (the affinity mask where the OS has one, else ``os.cpu_count()``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _env_cap() -> int | None:
    raw = os.environ.get("OMP_NUM_THREADS", "").strip()
    try:
        return max(1, int(raw)) if raw else None
    except ValueError:
        return None


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with one BLAS thread (``threadpoolctl.threadpool_limits(1, user_api="blas")``), then restore.

    Only BLAS pools (OpenBLAS, MKL) are limited, not OpenMP, so torch's own thread count is untouched.
    Costs about a millisecond; use it around whole builds or shards, not single products. It also keeps the
    arrays the same whoever computes them: OpenBLAS rounds a dense product differently with another thread
    count, and dask workers run one thread (their nanny sets ``OMP_NUM_THREADS=1``).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # a dependency, but the simulator must not fail without it
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def torch_threads_for(elements: int) -> int:
    """The automatic torch thread count for UNet calls on ``elements`` pixels (batch × N × N) each.

    1 below ``PARALLEL_ELEMENTS``, else ``available_cores() // 2`` clipped to [1, ``MAX_TORCH_THREADS``];
    never above an ``OMP_NUM_THREADS`` the user set.
    """
    n = 1 if int(elements) < PARALLEL_ELEMENTS else max(1, min(available_cores() // 2, MAX_TORCH_THREADS))
    cap = _env_cap()
    return max(1, min(n, cap)) if cap else n


def resolve_threads(threads: int | str | None, elements: int) -> int:
    """An explicit ``threads`` (int >= 1) as given; ``None`` or ``"auto"``: ``torch_threads_for(elements)``."""
    if threads is None or threads == "auto":
        return torch_threads_for(elements)
    n = int(threads)
    if n < 1 or n != float(threads):
        from .errors import InputError

        raise InputError(f"threads must be an integer >= 1 or 'auto', got {threads!r}")
    return n


@contextlib.contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` torch intra-op threads, then restore the previous count."""
    import torch

    before = torch.get_num_threads()
    if n != before:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


def thread_settings() -> dict:
    """What decides thread counts in this process: environment variables, cores, torch and BLAS pools."""
    info: dict = {"env": {k: os.environ.get(k) for k in _ENV_VARS}, "available_cores": available_cores(),
                  "cpu_count": os.cpu_count()}
    try:
        import torch

        info["torch_default_threads"] = torch.get_num_threads()
    except ImportError:
        pass
    try:
        from threadpoolctl import threadpool_info

        info["blas_pools"] = [{"api": p.get("internal_api"), "threads": p.get("num_threads")}
                              for p in threadpool_info()]
    except ImportError:
        pass
    return info
