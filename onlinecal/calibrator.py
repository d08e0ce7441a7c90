"""``oc.Calibrator``: frame validation, the chosen estimator, and the
:class:`onlinecal.Estimate` a user reads (PRODUCT.md)."""

from __future__ import annotations

from collections import Counter

import numpy as np
from scipy.spatial.transform import Rotation

from .config import Config, FilterConfig
from .dynamics import MotionLayout
from .errors import ConfigError
from .estimate import Estimate
from .filters.full_information import FullInformationFilter
from .parameters import ParameterSet
from .sample import Sample
from .setup import Setup

__all__ = ["REJECTION_REASONS", "Calibrator"]

REJECTION_REASONS = ("non_finite", "bad_shape", "too_few_points", "behind_camera",
                     "time_order", "outlier_frame")


def motion_dict(setup: Setup, layout: MotionLayout, R, x, t) -> dict:
    """The motion estimate in PRODUCT.md's keys, from a state at time t."""
    R0, x0, _ = layout.propagate(R, x, t, -t)
    p0 = x0[layout.p]
    out = {"orientation0": Rotation.from_matrix(R0).as_quat().tolist(), "position0": p0.tolist()}
    if not layout.rotating:
        out.update(omega=[0.0, 0.0, 0.0], centre0=p0.tolist(), translation=[])
        return out
    w = x0[layout.omega]
    c0 = p0 - x0[layout.u]
    centroid = R0 @ setup.object_points.mean(axis=0) + p0
    if w @ w > 0:
        c0 = c0 + w * (w @ (centroid - c0)) / (w @ w)
    out.update(omega=w.tolist(), centre0=c0.tolist(),
               translation=[x0[layout.b(i)].tolist() for i in range(1, layout.degree + 1)])
    if layout.precessing:
        out["omega_body"] = x0[layout.omega_body].tolist()
    return out


class Calibrator:
    """Online calibrator: ``step(sample) -> Estimate``, once per stereo frame.

    ``setup`` is the nominal world (:func:`onlinecal.load_setup`), ``cfg`` a
    :class:`onlinecal.Config` (or its ``filter`` section; None: defaults).
    A bad frame is rejected with a reason and counted; it never raises.
    """

    def __init__(self, setup: Setup, cfg: Config | FilterConfig | None = None):
        fc = cfg.filter if isinstance(cfg, Config) else (cfg or FilterConfig())
        self.setup, self.cfg = setup, fc
        if fc.estimate_mount and fc.estimator != "full":
            raise ConfigError(f"[filter] estimate_mount: the {fc.estimator} estimator keeps the "
                              "mount known; set estimator = \"full\" or estimate_mount = false")
        #: the estimated parameters: link errors (then the mount, if unknown)
        self.params = ParameterSet(setup.robot, fc.estimate_mount)
        if fc.estimator == "full":
            self._filter = FullInformationFilter(setup, fc)
        else:
            from .filters.two_stage import TwoStageFilter
            self._filter = TwoStageFilter(setup, fc)
        self.rejected = Counter()
        self.used = 0
        self.nis_sum = 0.0
        self.nis_dof_sum = 0
        self._last_t = None
        self._latest: Estimate | None = None

    @property
    def state_dim(self) -> int:
        return self._filter.dim

    @property
    def meas_dim(self) -> int:
        """Measurement dimension of a full frame (every point in both cameras)."""
        return 4 * self.setup.object_points.shape[0]

    def _validate(self, s: Sample) -> str | None:
        n, P = self.setup.robot.n, self.setup.object_points.shape[0]
        try:
            t = float(s.t)
            q = np.asarray(s.q, dtype=float)
            uvl = np.asarray(s.uv_left, dtype=float)
            uvr = np.asarray(s.uv_right, dtype=float)
        except (TypeError, ValueError):
            return "bad_shape"
        if q.shape != (n,) or uvl.shape != (P, 2) or uvr.shape != (P, 2):
            return "bad_shape"
        if not np.isfinite(t) or not np.all(np.isfinite(q)):
            return "non_finite"
        if np.any(np.isinf(uvl)) or np.any(np.isinf(uvr)):
            return "non_finite"
        if self._last_t is not None and t <= self._last_t:
            return "time_order"
        seen = np.all(np.isfinite(uvl), axis=1) & np.all(np.isfinite(uvr), axis=1)
        if seen.sum() < 3:
            return "too_few_points"
        return None

    def step(self, sample: Sample) -> Estimate:
        """Consume one frame and return the current estimate."""
        reason = self._validate(sample)
        out = None
        if reason is None:
            clean = Sample(float(sample.t), np.asarray(sample.q, float),
                           np.asarray(sample.uv_left, float), np.asarray(sample.uv_right, float))
            out = self._filter.step(clean)
            if isinstance(out, str):
                reason = out
        if reason is not None:
            self.rejected[reason] += 1
            est = self._estimate(sample, False, reason, None, None)
        else:
            self.used += 1
            self._last_t = float(sample.t)
            nis, dof = out if out is not None else (None, None)
            if nis is not None:
                self.nis_sum += nis
                self.nis_dof_sum += dof
            est = self._estimate(sample, True, None, nis, dof)
        self._latest = est
        return est

    def _estimate(self, sample, accepted, reason, nis, dof) -> Estimate:
        f = self._filter
        names = self.params.names
        e, sd = f.link_errors(), f.link_std()
        pinned = set(f.identifiability.pinned) if f.identifiability else set()
        ident = {n: n not in pinned for n in names}
        p = self.motion_point()
        motion = {} if p is None else motion_dict(self.setup, f.layout, p.R, p.x, p.t)
        t = float(sample.t) if np.isfinite(np.asarray(sample.t, float)).all() else float("nan")
        return Estimate(
            t=t, stage=f.stage,
            link_errors={n: (0.0 if n in pinned else float(e[i])) for i, n in enumerate(names)},
            link_std={n: (None if n in pinned or not np.isfinite(sd[i]) else float(sd[i]))
                      for i, n in enumerate(names)},
            identifiable=ident, motion=motion, accepted=accepted, reason=reason, nis=nis,
            nis_dof=dof, frames_used=self.used)

    def latest(self) -> Estimate | None:
        """The most recent estimate (immutable)."""
        return self._latest

    def motion_point(self):
        """The motion state now (:class:`onlinecal.batch.MotionPoint`), or None."""
        return None if self._filter.x is None else self._filter.motion_point()

    def motion_covariance(self) -> np.ndarray:
        """The filter's covariance of the motion state (``MotionLayout`` order,
        attitude as the left error), at the time of ``motion_point()``."""
        L = self._filter.layout.dim
        return self._filter.P[:L, :L].copy()

    @property
    def estimator(self) -> str:
        return self.cfg.estimator

    def link_covariance(self, names) -> np.ndarray:
        """The filter's covariance of the named (estimated) parameters."""
        return self._filter.link_covariance([self.params.names.index(n) for n in names])

    def corrected_robot(self):
        """The nominal robot with the current estimates (links, mount) applied."""
        return self.params.model(self._filter.link_errors())
