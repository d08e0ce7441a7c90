"""The divergence watch behind ``Estimate.health``.

Over the last ``window`` frames that reached the estimator's gate:

* the NIS of the accepted ones, summed, against the chi2 quantile at their
  summed degrees of freedom, of probability ``1 - (1 - gate_probability)^2``
  (1 - 1e-8 by default: the window is tested at every frame) (a filter whose
  covariance is too small for its errors: every innovation a little large);
* the share of frames the gate threw out (``outlier_frame``): more than half
  means the filter no longer predicts the data (diverged), however few of
  the frames it still accepts.

Either makes the filter ``"inconsistent"``; otherwise it is ``"ok"``. A
single garbage frame or the odd 1-in-10^4 tail value does not trip it.
"""

from __future__ import annotations

from collections import deque

from .gating import threshold

__all__ = ["HEALTH_STATES", "HealthMonitor"]

HEALTH_STATES = ("ok", "inconsistent")


class HealthMonitor:
    """Windowed NIS and gate-rejection monitor (module doc)."""

    def __init__(self, window: int, probability: float):
        self.window, self.probability = window, probability
        self._frames: deque = deque(maxlen=window)   # (nis, dof) or None for a gated frame
        self._sums = [0.0, 0, 0]                    # the window's NIS, dof, gated frames

    def add(self, nis: float | None, dof: int | None, gated: bool = False) -> None:
        """One frame's outcome: its NIS and dof, or ``gated`` if thrown out."""
        if not gated and nis is None:
            return
        f = self._frames
        if len(f) == self.window:                   # the frame about to drop out
            self._count(f[0], -1)
        f.append(None if gated else (nis, dof))
        self._count(f[-1], 1)

    def _count(self, frame, sign: int) -> None:
        s = self._sums
        if frame is None:
            s[2] += sign
        else:
            s[0] += sign * frame[0]
            s[1] += sign * frame[1]

    @property
    def frames(self) -> tuple:
        """The window: ``(nis, dof)`` per accepted frame, None per gated one."""
        return tuple(self._frames)

    def reset(self) -> None:
        self._frames.clear()
        self._sums = [0.0, 0, 0]

    @property
    def full(self) -> bool:
        return len(self._frames) == self.window

    @property
    def state(self) -> str:
        nis, dof, gated = self._sums
        if 2 * gated > self.window:
            return "inconsistent"
        if (len(self._frames) - gated) * 2 < self.window:
            return "ok"                                  # too little evidence yet
        return "inconsistent" if nis > threshold(dof, self.probability) else "ok"
