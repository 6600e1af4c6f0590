"""Test-suite settings: one torch/BLAS thread everywhere, and the CPU time of the run printed at the end.

The toolkit chooses its own thread counts (``datagen.threads``); an ``OMP_NUM_THREADS`` the user set caps
that choice, so setting it to 1 here (before numpy or torch start their pools) makes every test, and every
subprocess a test starts, run single-threaded: the suite's CPU time then does not grow with the load of the
machine (oversubscribed thread pools spin). No test depends on wall-clock speed.
"""

from __future__ import annotations

import os
import resource
import time

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ[_var] = "1"

import torch  # noqa: E402  (after the environment is set)

torch.set_num_threads(1)

_WALL0 = time.perf_counter()


def _cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)  # subprocesses the tests ran and waited for
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """One line at the end: CPU time of this pytest process and the subprocesses it waited for."""
    cpu, wall = _cpu_seconds(), time.perf_counter() - _WALL0
    terminalreporter.write_line(f"CPU time of the test run: {cpu / 60:.2f} CPU-min ({cpu:.0f} s; wall {wall:.0f} s, "
                                f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f})")
