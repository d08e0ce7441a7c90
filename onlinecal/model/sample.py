"""One stereo frame, as the calibrator consumes it and the simulator yields it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Sample"]


@dataclass(frozen=True, slots=True, eq=False)
class Sample:
    """``Sample(t, q, uv_left, uv_right)``.

    t : float, seconds. q : (n,) measured joint angles, radians.
    uv_left, uv_right : (P, 2) image points in image-plane units, NaN rows
    for points not seen. Arrays are taken as given (no copy).
    """

    t: float
    q: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
