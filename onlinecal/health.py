"""The divergence watch behind ``Estimate.health`` (issue 7).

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

from .filters.gating import threshold

__all__ = ["HEALTH_STATES", "HealthMonitor"]

HEALTH_STATES = ("ok", "inconsistent")


class HealthMonitor:
    """Windowed NIS and gate-rejection monitor (module doc)."""

    def __init__(self, window: int, probability: float):
        self.window, self.probability = window, probability
        self._frames: deque = deque(maxlen=window)   # (nis, dof) or None for a gated frame

    def add(self, nis: float | None, dof: int | None, gated: bool = False) -> None:
        """One frame's outcome: its NIS and dof, or ``gated`` if thrown out."""
        if gated:
            self._frames.append(None)
        elif nis is not None:
            self._frames.append((nis, dof))

    @property
    def frames(self) -> tuple:
        """The window: ``(nis, dof)`` per accepted frame, None per gated one."""
        return tuple(self._frames)

    def reset(self) -> None:
        self._frames.clear()

    @property
    def full(self) -> bool:
        return len(self._frames) == self.window

    @property
    def state(self) -> str:
        kept = [f for f in self._frames if f is not None]
        if 2 * (len(self._frames) - len(kept)) > self.window:
            return "inconsistent"
        if len(kept) * 2 < self.window:
            return "ok"                                  # too little evidence yet
        nis, dof = sum(f[0] for f in kept), sum(f[1] for f in kept)
        return "inconsistent" if nis > threshold(dof, self.probability) else "ok"
