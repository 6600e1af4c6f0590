"""Progress bars with time estimates for the long commands (``eval report``, ``eval study``; issue 19).

One tqdm bar per stage (offline methods, closed loop, generalisation), on stderr, with the elapsed time
and an ETA. Work is counted in *weighted* units so the ETA means something when the items differ in cost:
a DDPM controller's closed-loop run costs ``samples × denoising steps`` UNet calls per control step, a
baseline's almost nothing, so ``controller_weight`` gives a DDPM run that weight and a baseline 1.

    from eval.progress import stage_bar, controller_weight
    with stage_bar("closed loop", total=sum(weights), enabled=True) as bar:
        ...; bar.advance(weight, "varying ddpm-fixed-target 0.915")

``stage_bar(..., enabled=False)`` gives the same object with no output (``--no-progress``, tests).
"""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, Iterable, Iterator, Sequence

__all__ = ["StageBar", "stage_bar", "controller_weight", "callback"]


class StageBar:
    """A tqdm bar over weighted units; ``advance(units, message)`` moves it and shows ``message``."""

    def __init__(self, desc: str, total: float, enabled: bool = True, unit: str = "work"):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, dynamic_ncols=True,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} elapsed, ETA {remaining}{postfix}")

    def advance(self, units: float = 1.0, message: str | None = None) -> None:
        if message:
            self.bar.set_postfix_str(message.strip(), refresh=False)
        self.bar.update(units)

    def close(self) -> None:
        self.bar.close()


@contextlib.contextmanager
def stage_bar(desc: str, total: float, enabled: bool = True, unit: str = "work") -> Iterator[StageBar]:
    """A ``StageBar`` for one stage, closed at the end of the block."""
    bar = StageBar(desc, total, enabled, unit)
    try:
        yield bar
    finally:
        bar.close()


def controller_weight(controller) -> float:
    """Relative cost of one closed-loop run: ``samples × steps`` for a DDPM controller, 1 for anything else."""
    cfg = getattr(controller, "sampler_config", None)
    if cfg is None:
        return 1.0
    steps = cfg.steps or 1000
    return float(max(1, getattr(controller, "samples", 1)) * steps)


def callback(bar: StageBar, weights: Sequence[float] | Iterable[float],
             also: Callable[[str], None] | None = None) -> Callable[[str], None]:
    """A ``progress(message)`` callback that advances ``bar`` by the next of ``weights`` per call
    (the order the work is done in, e.g. ``eval.compare.compare``: scenario-major, then controllers)."""
    it = iter(weights)

    def report(message: str) -> None:
        bar.advance(next(it, 1.0), message)
        if also is not None:
            also(message)

    return report
