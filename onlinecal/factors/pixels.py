"""The pixel-cameras factor (``[[camera]]`` setups): every (camera, point)
pair a camera saw, in raw (distorted) pixels through each camera's
intrinsics and distortion (:func:`onlinecal.model.measurement.predict_images`,
docs/model.md section 10), ``Sample(t, q, pixels=..., qdot=...)``.

A point enters with each camera that saw it, so a mono camera, or a point
one camera of several missed, still measures; a gate treats an
observation's two coordinates as one unit (:func:`observation_rows`); each
observation's noise is ``pixel_sigma`` times its ``Sample.pixel_scale``.
Only the full-information filter uses it (the two stages triangulate a
stereo pair). The model is numpy: a frame of a few cameras costs a
fraction of a millisecond, far below a camera's frame interval.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ..errors import ConfigError
from ..model.config import FilterConfig
from ..model.dynamics import MotionLayout, MotionPoint
from ..model.measurement import predict_images
from ..model.parameters import ParameterSet
from ..model.reconstruction import pnp_pose
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.codes import BEHIND, NON_FINITE
from .base import CameraFactor, joint_rates, numbers, time_order
from .stereo_workspace import whitened

__all__ = ["PixelFactor", "PixelWorkspace", "observation_rows"]


@lru_cache(maxsize=64)
def observation_rows(m: int) -> np.ndarray:
    """(m, 2) indices of each (camera, point) observation's entries in the
    innovation of a frame of pixel cameras, ordered (camera, point,
    coordinate) (read-only)."""
    rows = np.arange(2 * m).reshape(m, 2)
    rows.setflags(write=False)
    return rows


class PixelFactor(CameraFactor):
    """Pixel observations of the object's points (module doc); built once
    per calibrator from its setup."""

    kind = "pixels"
    estimators = ("full",)
    #: every update goes through the general (numpy) path
    compiled_update = False

    def __init__(self, setup: Setup, cfg: FilterConfig | None = None):
        super().__init__(setup)
        self._rates = bool(cfg and cfg.estimate_time_offset)
        self._pixel_shape = (len(setup.rig), setup.object_points.shape[0], 2)

    @property
    def meas_dim(self) -> int:
        """Pixel coordinates of a full frame: every point in every camera."""
        return 2 * self._pixel_shape[0] * self._pixel_shape[1]

    def check_config(self, cfg: FilterConfig) -> None:
        super().check_config(cfg)
        if cfg.estimator != "full":
            raise ConfigError(f"[filter] estimator: the {cfg.estimator} estimator reconstructs "
                              "each frame by stereo triangulation, which a [[camera]] setup "
                              "does not give; set estimator = \"full\"")

    def estimator(self, cfg: FilterConfig) -> str:
        return "full"

    def validate(self, s, last_t: float | None) -> tuple[str | None, Sample | None]:
        try:
            fields = s.t, s.q, s.pixels
        except Exception:                  # not a Sample: no attributes, or raising ones
            return "bad_shape", None
        t, q = numbers(fields[0], ()), numbers(fields[1], self._q_shape)
        z = numbers(fields[2], self._pixel_shape)
        if t is None or q is None or z is None:
            return "bad_shape", None
        rates, joints = None, (None, None, 0.0)
        if self._rates:
            rates, joints = joint_rates(s, self._q_shape)
            if rates == "bad_shape":
                return rates, None
        t = float(t)
        if not (math.isfinite(t) and np.all(np.isfinite(q))) or np.isinf(z).any() or rates:
            return "non_finite", None
        if not time_order(t, last_t):
            return "time_order", None
        seen = np.all(np.isfinite(z), axis=-1)
        if seen.any(axis=0).sum() < 3:
            return "too_few_points", None
        scale = getattr(s, "pixel_scale", None)
        if scale is not None:
            scale = numbers(scale, self._pixel_shape[:-1])
            if scale is None:
                return "bad_shape", None
            if not np.all(scale[seen] > 0):
                return "non_finite", None
        qdot, qddot, at = joints
        return None, Sample(t, q, pixels=z, qdot=qdot, qddot=qddot, joints_at=at,
                            pixel_scale=scale)

    # -- the full filter's linearisation ----------------------------------

    def workspace(self, params: ParameterSet) -> PixelWorkspace:
        return PixelWorkspace(self.setup, params)

    @staticmethod
    def pose_test(workspace: PixelWorkspace) -> None:
        """None: the pose test runs through the reference model
        (``onlinecal.estimators.frame_check.ReferencePoseTest``)."""
        return None

    @staticmethod
    def enough(seen, y) -> bool:
        """Whether a frame's innovation holds at least 3 points (each in any camera)."""
        return seen.any(axis=0).sum() >= 3

    @staticmethod
    def gate_units(rows: int) -> np.ndarray:
        """The innovation's entries a gate keeps or drops together: an observation's two."""
        return observation_rows(rows // 2)

    def reference_points(self, s: Sample):
        """``(None, every point)``: pixel cameras triangulate nothing; the pose
        fit tests every point."""
        return None, np.ones(self.setup.object_points.shape[0], dtype=bool)

    def start_pose(self, s: Sample, use, X):
        """The object pose in the rig frame a pose fit of the points ``use``
        starts at: PnP of the camera that saw the most of them
        (:func:`onlinecal.model.reconstruction.pnp_pose`), None if it gives none."""
        return pnp_pose(self.setup.rig, self.setup.object_points, s.keep(use).pixels)

    # -- an estimator's frames in a checkpoint ----------------------------

    def window_record(self, frames, rates: bool = False) -> dict:
        """The arrays of ``frames`` (a checkpoint's record); ``rates``: with
        their joint velocities, accelerations (NaN: not given) and the times
        their joints are of (``Sample.joints_at``)."""
        record = {"t": np.array([s.t for s in frames]), "q": np.array([s.q for s in frames]),
                  "pixels": np.array([s.pixels for s in frames]),
                  "pixel_scale": np.array([np.ones(s.pixels.shape[:-1]) if s.pixel_scale is None
                                           else s.pixel_scale for s in frames])}
        if rates:
            n = self._q_shape[0]
            qddot = [np.full(n, np.nan) if s.qddot is None else s.qddot for s in frames]
            record.update(qdot=np.array([s.qdot for s in frames]).reshape(-1, n),
                          qddot=np.array(qddot).reshape(-1, n),
                          joints_at=np.array([s.joints_at for s in frames]))
        return record

    def window_frames(self, w: dict) -> list[Sample]:
        """Inverse of :meth:`window_record`."""
        none = [None] * len(w["t"])
        qddot = [None if a is None or np.isnan(a).any() else a for a in w.get("qddot", none)]
        return [Sample(float(t), q, pixels=z, qdot=v, qddot=a, joints_at=float(at),
                       pixel_scale=scale)
                for t, q, z, v, a, at, scale in
                zip(w["t"], w["q"], w["pixels"], w.get("qdot", none), qddot,
                    w.get("joints_at", np.zeros(len(w["t"]))), w.get("pixel_scale", none))]


class PixelWorkspace:
    """Innovation and Jacobian rows of a frame of pixel cameras, with the
    contract of :meth:`.stereo_workspace.FrameWorkspace.innovation` over
    observations instead of points."""

    def __init__(self, setup: Setup, params: ParameterSet):
        self.setup, self.params = setup, params

    def innovation(self, R, p, s: Sample, errors, columns, use, offset, width):
        """``(y, H, seen, status)``: the rows of the (camera, point) pairs in
        ``use`` ((P,) or (C, P) bool) that ``s`` observed, ordered (camera,
        point, coordinate), each divided by its noise scale
        (``Sample.pixel_scale``: every row then has the noise ``sigma``);
        ``seen`` (C, P) marks them; H (2m, width) has
        the pose columns 0-5 and the errors' ``columns`` from ``offset`` (the
        joint angles those of ``s``'s time, :meth:`..ParameterSet.joints`);
        ``status`` 0, ``BEHIND`` or ``NON_FINITE``."""
        params = self.params
        robot = params.model(errors)
        q, rate = params.joints(s, errors)
        twist = params.jacobian(robot, q, errors, rate)[:, columns]
        pred = predict_images(robot, self.setup.rig, self.setup.object_points, R, p, q, twist)
        seen = s.observed() & use
        H = np.zeros((int(seen.sum()), 2, width))
        H[..., :6] = pred.H_pose[seen]
        H[..., offset:offset + columns.size] = pred.H_link[seen]
        scale = s.row_scale(seen)
        y = (s.pixels - pred.uv)[seen].ravel() / scale
        H = H.reshape(-1, width) / np.reshape(scale, (-1, 1))
        status = 0
        if not np.all(pred.depth[seen] > 0):
            status = BEHIND
        if not (np.all(np.isfinite(y)) and np.all(np.isfinite(H))):
            status = NON_FINITE
        return y, H, seen, status

    def fit_rows(self, layout: MotionLayout, point: MotionPoint, s: Sample, errors, columns,
                 use, sigma: float, normal):
        """:meth:`.stereo_workspace.FrameWorkspace.fit_rows` for pixel cameras: the
        motion ``point`` propagated to ``s``, its rows (:meth:`innovation`)
        whitened by ``sigma`` into ``normal = (A, g)``."""
        Rk, xk, F = layout.propagate(point.R, point.x, point.t, s.t - point.t)
        y, H, _, _ = self.innovation(Rk, xk[layout.p], s, errors, columns, use, 6,
                                     6 + columns.size)
        return whitened(y, H, np.ascontiguousarray(F[:6, :]), sigma, *normal)
