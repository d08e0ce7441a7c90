"""One camera frame, as the calibrator consumes it and the simulator yields it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

__all__ = ["Sample"]


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """``Sample(t, q, uv_left, uv_right)`` (a ``[stereo]`` setup) or
    ``Sample(t, q, pixels=pixels, qdot=qdot)`` (a ``[[camera]]`` setup).

    t : float, seconds. q : (n,) measured joint angles, radians.
    uv_left, uv_right : (P, 2) image points in image-plane units, NaN rows
    for points not seen. pixels : (C, P, 2) raw pixel coordinates in each
    camera, NaN where a camera did not see a point. qdot, qddot : (n,)
    joint velocity (rad/s) and acceleration (rad/s^2) at ``t``: the time
    offset's model (``[filter] estimate_time_offset``) needs ``qdot`` and
    takes ``qddot`` when given. joints_at : s, the joint stream's time the
    frame's ``q``, ``qdot`` and ``qddot`` are of is ``t + joints_at`` (0:
    the stamp); the offset's model expands about it, so a frame whose
    joints were read near its estimated offset is modelled closer to
    exactly. pixel_scale : (C, P) each observation's noise relative to
    the cameras' ``pixel_sigma`` (None: 1 for all). Arrays are taken as
    given (no copy).
    """

    t: float
    q: np.ndarray
    uv_left: np.ndarray | None = None
    uv_right: np.ndarray | None = None
    pixels: np.ndarray | None = None
    qdot: np.ndarray | None = None
    qddot: np.ndarray | None = None
    joints_at: float = 0.0
    pixel_scale: np.ndarray | None = None

    @property
    def images(self) -> np.ndarray:
        """(C, P, 2): every camera's image points (stereo: left, right)."""
        if self.pixels is not None:
            return self.pixels
        return np.stack([self.uv_left, self.uv_right])

    def observed(self) -> np.ndarray:
        """(C, P) bool: the (camera, point) pairs the estimators use. A stereo
        frame's point counts only when seen in both cameras; a camera frame's
        point counts in each camera that saw it."""
        seen = np.all(np.isfinite(self.images), axis=-1)
        if self.pixels is not None:
            return seen
        return np.broadcast_to(seen.all(axis=0), seen.shape)

    def row_scale(self, seen) -> np.ndarray | float:
        """The noise scale of each row (camera, point, coordinate) of the
        observations ``seen`` (C, P), or 1.0 for all."""
        if self.pixel_scale is None:
            return 1.0
        return np.repeat(self.pixel_scale[seen], 2)

    def keep(self, keep) -> Sample:
        """The frame with every observation outside ``keep`` ((P,) or (C, P)
        bool) set to NaN (not seen)."""
        keep = np.asarray(keep)
        if self.pixels is not None:
            return dataclasses.replace(self, pixels=np.where(keep[..., None], self.pixels, np.nan))
        keep = keep[:, None] if keep.ndim == 1 else keep.all(axis=0)[:, None]
        return Sample(self.t, self.q, np.where(keep, self.uv_left, np.nan),
                      np.where(keep, self.uv_right, np.nan))
