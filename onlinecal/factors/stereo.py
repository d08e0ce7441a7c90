"""The stereo-points factor (Kay's sensor): a ``[stereo]`` rig's two images of
the object's points, in image-plane units, a point used when both cameras
see it (``Sample(t, q, uv_left, uv_right)``).

Its linearisation is :class:`.stereo_workspace.FrameWorkspace` (one compiled
kinematics pass for a frame's image points and Jacobian rows), its
per-frame pose test :class:`.stereo_pose.StereoPoseTest`; a gate treats a
point's four coordinates as one unit (:func:`point_rows`). Both estimators
use it: the full-information filter on the raw image points, Kay's two
stages on each frame's triangulated pose.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numba import njit

from ..errors import ConfigError
from ..model.config import FilterConfig
from ..model.parameters import ParameterSet
from ..model.reconstruction import COLLINEAR_TOL, absolute_orientation
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.codes import NON_FINITE, TOO_FEW_POINTS
from .base import CameraFactor, numbers, time_order
from .stereo_pose import StereoPoseTest
from .stereo_workspace import FrameWorkspace

__all__ = ["StereoFactor", "point_rows"]


@njit(cache=True, nogil=True)
def _frame_fault(q, uv_left, uv_right) -> int:
    """``NON_FINITE`` if a joint angle is not finite or an image coordinate
    infinite (NaN marks a point not seen), ``TOO_FEW_POINTS`` if fewer than 3
    points are seen in both cameras, else 0 (compiled: one pass instead of
    a dozen numpy calls per frame)."""
    for v in q:
        if not np.isfinite(v):
            return NON_FINITE
    seen = 0
    for j in range(uv_left.shape[0]):
        both = True
        for c in range(2):
            for v in (uv_left[j, c], uv_right[j, c]):
                if np.isinf(v):
                    return NON_FINITE
                both = both and not np.isnan(v)
        seen += both
    return TOO_FEW_POINTS if seen < 3 else 0


@lru_cache(maxsize=64)
def point_rows(m: int) -> np.ndarray:
    """(m, 4) indices of each point's entries in a frame's innovation (read-only)."""
    j = np.arange(m)[:, None]
    rows = np.concatenate([2 * j + np.arange(2), 2 * m + 2 * j + np.arange(2)], axis=1)
    rows.setflags(write=False)
    return rows


class StereoFactor(CameraFactor):
    """Stereo image points of the object (module doc); built once per
    calibrator from its setup."""

    kind = "stereo"
    estimators = ("full", "two_stage")
    #: the full filter's update of a frame within its gates runs compiled
    compiled_update = True

    def __init__(self, setup: Setup):
        super().__init__(setup)
        self._uv_shape = (setup.object_points.shape[0], 2)
        _frame_fault(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)))      # compile now

    @property
    def meas_dim(self) -> int:
        """Image coordinates of a full frame: every point in both cameras."""
        return 4 * self.setup.object_points.shape[0]

    def check_config(self, cfg: FilterConfig) -> None:
        super().check_config(cfg)
        if cfg.estimator == "two_stage" and self.setup.urdf is not None:
            raise ConfigError("[filter] estimator = \"two_stage\": Kay's two stages take the "
                              "arm as a modified-DH table; a URDF arm runs the \"full\" "
                              "estimator")
        if cfg.estimate_time_offset:
            raise ConfigError("[filter] estimate_time_offset: needs a [[camera]] setup, whose "
                              "logs carry the joint velocity qdot (onlinecal track writes "
                              "them); set estimate_time_offset = false for a [stereo] setup")

    def estimator(self, cfg: FilterConfig) -> str:
        return cfg.estimator

    def validate(self, s, last_t: float | None) -> tuple[str | None, Sample | None]:
        try:
            fields = s.t, s.q, s.uv_left, s.uv_right
        except Exception:                  # not a Sample: no attributes, or raising ones
            return "bad_shape", None
        t, q = numbers(fields[0], ()), numbers(fields[1], self._q_shape)
        uvl, uvr = numbers(fields[2], self._uv_shape), numbers(fields[3], self._uv_shape)
        if t is None or q is None or uvl is None or uvr is None:
            return "bad_shape", None
        t = float(t)
        fault = _frame_fault(q, uvl, uvr)
        if not math.isfinite(t) or fault == NON_FINITE:
            return "non_finite", None
        if not time_order(t, last_t):
            return "time_order", None
        if fault == TOO_FEW_POINTS:
            return "too_few_points", None
        return None, Sample(t, q, uvl, uvr)

    # -- the full filter's linearisation ----------------------------------

    def workspace(self, params: ParameterSet) -> FrameWorkspace:
        return FrameWorkspace(self.setup, params)

    def pose_test(self, workspace: FrameWorkspace) -> StereoPoseTest:
        return StereoPoseTest(self.setup, workspace)

    @staticmethod
    def enough(seen, y) -> bool:
        """Whether a frame's innovation holds at least 3 points (4 rows each)."""
        return y.size >= 12

    @staticmethod
    def gate_units(rows: int) -> np.ndarray:
        """The innovation's entries a gate keeps or drops together: a point's four."""
        return point_rows(rows // 4)

    def reference_points(self, s: Sample):
        """``(X, front)``: the frame's triangulated points (P, 3) and which
        are finite with a positive depth in both cameras (a point
        triangulated behind a camera: its two images disagree)."""
        rig = self.setup.rig
        X, _ = rig.triangulate(s.uv_left, s.uv_right)
        return X, np.all(np.isfinite(X), axis=1) & np.all(rig.to_cameras(X)[..., 2] > 0, axis=0)

    def start_pose(self, s: Sample, use, X):
        """The object pose in the rig frame a pose fit of the points ``use``
        starts at: the Kabsch pose of their triangulated points ``X``
        (:meth:`reference_points`), None if they are collinear."""
        model = self.setup.object_points[use]
        sv = np.linalg.svd(model - model.mean(axis=0), compute_uv=False)
        if sv[1] <= COLLINEAR_TOL * sv[0]:
            return None
        return absolute_orientation(model, X[use])

    # -- an estimator's frames in a checkpoint ----------------------------

    def window_record(self, frames, rates: bool = False) -> dict:
        """The arrays of ``frames`` (a checkpoint's record)."""
        return {"t": np.array([s.t for s in frames]), "q": np.array([s.q for s in frames]),
                "uv_left": np.array([s.uv_left for s in frames]),
                "uv_right": np.array([s.uv_right for s in frames])}

    def window_frames(self, w: dict) -> list[Sample]:
        """Inverse of :meth:`window_record`."""
        return [Sample(float(t), q, ul, ur) for t, q, ul, ur in
                zip(w["t"], w["q"], w["uv_left"], w["uv_right"])]
