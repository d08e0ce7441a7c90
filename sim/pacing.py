"""Frames sent at a fixed rate against the wall clock (``onlinecal demo
--rate``): a person watching a live viewer sees the filter converge at the
pace of the scenario, not the end of a run pushed as fast as it computes."""

from __future__ import annotations

import argparse
import math
import time

__all__ = ["Pacer", "frame_rate", "rate_argument"]


def rate_argument(text: str) -> float:
    """An argparse type: frames per second, a finite number >= 0 (0: as
    fast as possible)."""
    try:
        rate = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected frames per second, got {text!r}") from None
    if not math.isfinite(rate) or rate < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return rate


def frame_rate(rate: float | None, live: bool, sample_interval: float) -> float:
    """The rate frames are sent at: ``rate`` when given; else real time
    (one frame per ``sample_interval`` seconds) to a live viewer, and as
    fast as possible (0) to a file."""
    if rate is not None:
        return rate
    return 1.0 / sample_interval if live else 0.0


class Pacer:
    """Spaces calls of :meth:`wait` ``1 / rate`` seconds apart on
    ``clock`` (``rate`` 0: never waits). A call that comes late (the frame
    took longer than its period) returns at once and the schedule starts
    again from it, so a slow frame delays the ones after it rather than
    letting them burst out to catch up."""

    def __init__(self, rate: float, clock=time.monotonic, sleep=time.sleep):
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(f"rate {rate}: expected a finite number >= 0")
        self.period = 1.0 / rate if rate else 0.0
        self._clock, self._sleep = clock, sleep
        self._next: float | None = None

    def wait(self) -> None:
        """Block until the next frame's slot (the first call: at once)."""
        if not self.period:
            return
        now = self._clock()
        if self._next is not None and now < self._next:
            self._sleep(self._next - now)
            now = self._next
        self._next = now + self.period
