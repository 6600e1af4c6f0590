"""Stop a training cleanly on SIGINT or SIGTERM: finish the step, save a checkpoint, then exit 130 / 143.

    stop = StopOnSignal().install()       # in the main thread; elsewhere it does nothing
    ...
    if stop.requested(accelerator):       # after each optimiser step
        save_checkpoint(...)
        raise stop.interrupted(step, ckpt, out)
    stop.restore()

The handler only records the signal; the training loop asks at the end of every step, so the checkpoint
is a whole step's state and ``--resume`` continues from it exactly. A second signal while the checkpoint is
being written raises ``KeyboardInterrupt`` at once (the previous checkpoint stays intact). With several
processes the request is shared (any process signalled stops all of them at the same step).
"""

from __future__ import annotations

import signal
import threading

import torch

from datagen.errors import Interrupted

__all__ = ["StopOnSignal"]

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopOnSignal:
    """Records SIGINT / SIGTERM instead of dying; see the module docstring."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def install(self) -> "StopOnSignal":
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self._previous[s] = signal.signal(s, self._handle)
        return self

    def restore(self) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def requested(self, accelerator=None) -> bool:
        """Whether any process was signalled (one all-reduce per call with several processes)."""
        if accelerator is None or accelerator.num_processes == 1:
            return self.signum is not None
        flag = torch.tensor([0 if self.signum is None else int(self.signum)], device=accelerator.device)
        flag = accelerator.reduce(flag, "sum")
        if self.signum is None and int(flag.item()) > 0:
            self.signum = signal.SIGTERM if int(flag.item()) % int(signal.SIGTERM) == 0 else signal.SIGINT
        return int(flag.item()) > 0

    def interrupted(self, step: int, ckpt, out) -> Interrupted:
        name = signal.Signals(self.signum).name
        return Interrupted(f"{name} at step {step}: checkpoint saved in {ckpt}; continue with "
                           f"`python -m diffusion train --out {out} --resume`", self.signum)
