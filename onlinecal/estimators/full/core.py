"""The full-information filter's core (docs/model.md section 10): an extended
Kalman filter over the motion and the link errors, on one factor's frames
(:mod:`onlinecal.factors`: stereo points or pixel cameras).

State: the motion block of :class:`onlinecal.model.dynamics.MotionLayout` (object
attitude as a multiplicative error around ``R``, position, angular velocity,
lever to the rotation axis, translation coefficients) followed by the link
errors still free (all 4n until the rank test pins the gauge) and, with
``[filter] estimate_time_offset`` (pixel cameras), the camera-to-joint time
offset last: a constant, its column the theta columns times the frame's
joint velocity (:meth:`onlinecal.model.parameters.ParameterSet.jacobian`,
docs/model.md section 13).

Why not filterpy's ``ExtendedKalmanFilter``: the attitude lives in an
error state that is folded into ``R`` after each update (filterpy has no
state-add hook in its EKF), the update may be iterated (IEKF, ``[filter]
iterated_frames``) on the first frames, the measurement dimension changes
with the points seen, and the gauge is pinned by conditioning and removing
states mid-run. The equations are the textbook ones (Bar-Shalom et al. 2001, ch. 5 and 10.3.2):

    predict  x = f(x, dt),  P = F P F^T + Q dt
    update   S = H P H^T + sigma^2 I,  K = P H^T S^-1,
             x = x + K y,  P = (I - K H) P (I - K H)^T + K sigma^2 K^T  (Joseph)
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from ...model.config import FilterConfig
from ...model.dynamics import MotionLayout, MotionPoint
from ...model.noise import NoiseModel
from ...model.parameters import TIME_OFFSET, ParameterSet
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.codes import FRAME, OK, POINT, REASONS
from ...numerics.rotations import exp_so3
from ..ekf_kernels import gated_update, pin_axis_gauge, predict_covariance
from ..gating import threshold
from .priors import process_rates
from .process_noise import ProcessNoiseFit
from .update import Innovation, UpdateOptions, general_update
from .variance import sigma_of
from .window_fit import FitModel

__all__ = ["MotionEKF"]


class MotionEKF:
    """The EKF over motion + link errors of one factor's frames (module
    doc): the state ``(R, x, P)`` at ``t``, the link parameters in it
    (``active``), :meth:`predict` and :meth:`update`, and the views the
    calibrator reads (:class:`onlinecal.estimators.contract.Estimator`).
    ``noise`` is the image-noise model (an ``estimated`` one is replaced by
    the estimate as the data arrive, :meth:`_set_variance`)."""

    def __init__(self, factor, setup: Setup, cfg: FilterConfig, noise: NoiseModel):
        self.setup, self.cfg, self.noise = setup, cfg, noise
        self.factor = factor
        self.layout = MotionLayout(setup.motion_model, setup.translation_degree)
        self.params = ParameterSet(setup.robot, cfg.estimate_mount,
                                   time_offset=cfg.estimate_time_offset)
        self.names = self.params.names
        #: the kinematic parameters (what the calibrator reports as link errors)
        self._kinematic = self.params.kinematic_size
        self.identifiability = None
        self.R = self.x = self.P = self.t = None
        self.frames = 0
        #: frames buffered before the first fit (``identify_after``, 0: automatic)
        self.identify_after = cfg.identification_frames(setup.motion_model, self.params.size,
                                                         factor.meas_dim)
        self.points_dropped = 0             # by the gate, in the last accepted frame
        #: an estimated noise's sums (squares, redundancy), .variance; None before a fit
        self._variance = None
        self._none_pending = (np.arange(0), np.zeros(0))
        #: the constant model of the factor's linearisation (its workspace)
        self._fit_model = FitModel(self.layout, self.params, cfg, factor.workspace(self.params),
                                   np.ones(setup.object_points.shape[0], dtype=bool),
                                   noise.estimated)
        #: the process noise fitted online (``"auto"`` rates), None: every rate fixed
        self._process_noise = ProcessNoiseFit.of(cfg, self.params)
        L = self.layout
        motion = [L.p] + [L.b(i) for i in range(1, L.degree + 1)] if L.rotating else [L.p]
        #: the motion slots a process-noise block sums beside the link errors
        self._noise_motion = np.concatenate([np.arange(m.start, m.stop) for m in motion])
        self._set_active(np.arange(len(self.names)))

    def _set_active(self, active):
        """Choose the link parameters in the state; rebuilds what depends on it
        once, not per frame (the slots, process-noise rates)."""
        self.active = active
        self._link_slots = self.layout.dim + np.arange(active.size)
        kinematic = active < self._kinematic
        self._kinematic_active = active[kinematic]
        self._kinematic_slots = self._link_slots[kinematic]
        self._q_fixed = process_rates(self.layout, self.params, self.cfg, active)
        self._q_rate = self._q_fixed if self._process_noise is None else \
            self._process_noise.rates_of(self._q_fixed, active, self.layout.dim)

    def _fit_process_noise(self, prior: tuple) -> None:
        """A used frame's share of a fitted process noise, if one is
        (:mod:`.process_noise`; ``prior`` the state ``(R, x, P, r2)`` after
        the prediction, before the update)."""
        if self._process_noise is None:
            return
        fit = self._process_noise.after_update(
            prior[1:3], (self.x, self.P), self.t, self.active, self.layout.dim,
            self._noise_motion)
        if fit.rates is not self._process_noise.rates:
            self._q_rate = fit.rates_of(self._q_fixed, self.active, self.layout.dim)
        self._process_noise = fit

    def fitted_process_noise(self) -> dict | None:
        """The ``"auto"`` rates fitted so far by group
        (:meth:`.process_noise.ProcessNoiseFit.by_group`); None when every
        rate is fixed."""
        return None if self._process_noise is None else self._process_noise.by_group()

    # -- the early window --------------------------------------------------

    # -- the calibrator's view ---------------------------------------------

    @property
    def dim(self) -> int:
        return self.layout.dim + self.active.size

    @property
    def meas_dim(self) -> int:
        """Image coordinates of a full frame: every point in every camera."""
        return self.factor.meas_dim

    @property
    def state_names(self) -> tuple:
        """A name per entry of ``x``: the motion block, then the estimated errors."""
        return self.layout.names + tuple(self.names[i] for i in self.active)

    def link_errors(self) -> np.ndarray:
        """The kinematic parameters' estimates (pinned: 0), without the time offset."""
        if self.x is None:
            return np.zeros(self._kinematic)
        return self._full_errors(self.x)[:self._kinematic]

    def link_slots(self) -> tuple[np.ndarray, np.ndarray]:
        """``(parameters, slots)``: the estimated kinematic parameters
        (indices into parameter_names) and their slots in ``x``; arrays a
        step rebinds, never changes."""
        return self._kinematic_active, self._kinematic_slots

    def _determined(self, name: str) -> bool:
        """Whether the data determine ``name``: identifiable by the last rank
        test, or no rank test yet."""
        ident = self.identifiability
        return ident is None or ident.identifiable.get(name, True)

    def time_offset(self) -> dict:
        """The camera-to-joint time offset, ``{"value": s, "std": s,
        "identifiable": bool}`` (:attr:`onlinecal.Estimate.time_offset`):
        value and std None before the first fit, and when the rank test
        pinned it (an arm that barely moves: not identifiable; a weak offset
        stays in the state at its prior, ``Identifiability.estimated``, and
        is reported as not identifiable). The offset is the state's last
        entry while it is estimated."""
        identifiable = bool(self.active[-1] == self._kinematic) and self._determined(TIME_OFFSET)
        if self.x is None or not identifiable:
            return {"value": None, "std": None, "identifiable": identifiable}
        k = self.dim - 1
        return {"value": float(self.x[k]), "std": math.sqrt(self.P[k, k]),
                "identifiable": True}

    def not_estimated(self) -> tuple[np.ndarray, np.ndarray]:
        """None: every parameter is in the state from the start (the
        contract's :meth:`..contract.Estimator.not_estimated`)."""
        return self._none_pending

    def link_covariance(self, indices) -> np.ndarray:
        """Covariance block of link parameters (indices into parameter_names)."""
        pos = [self.layout.dim + int(np.flatnonzero(self.active == i)[0]) for i in indices]
        return self.P[np.ix_(pos, pos)].copy()

    def _full_errors(self, x) -> np.ndarray:
        e = np.zeros(len(self.names))
        e[self.active] = x[self.layout.dim:]
        return e

    def motion_point(self) -> MotionPoint:
        return self.deferred_motion_point(None)()

    def deferred_motion_point(self, errors) -> partial:
        """:meth:`motion_point` now, as the calibrator's snapshot takes it
        (:meth:`..two_stage.filter.TwoStageFilter.deferred_motion_point`; the motion
        here is a slice of the state, ``errors`` not needed)."""
        return partial(MotionPoint, self.t, self.R.copy(), self.x[:self.layout.dim].copy())

    # -- the filter --------------------------------------------------------

    def _fix_axis_gauge(self):
        """Condition on ``omega . u = 0`` (a near-perfect pseudo-measurement).

        The lever's component along the rotation axis moves no point
        (``(Exp(omega dt) - I) omega = 0``), so the data never constrain it.
        Left free it keeps its wide prior and, through the dependence of
        the propagation Jacobian on it, makes the linearisation swing with
        every small change of the axis: the filter turns overconfident.
        Pinning it to 0 is the gauge docs/model.md section 7 recommends
        (``Q0`` perpendicular to the axis) and keeps P positive definite; the
        variance along the constraint stays near ``r``."""
        L = self.layout
        if L.rotating:
            self.x, self.P = pin_axis_gauge(self.x, self.P, L.omega.start, L.u.start,
                                            (1e-6 * self.cfg.std_centre) ** 2)

    def predict(self, t: float):
        dt = t - self.t
        L = self.layout
        R, xm, Fm = L.propagate(self.R, self.x[:L.dim], self.t, dt)
        if not math.isfinite(xm.sum() + Fm.sum()):
            # compiled: no floating-point trap; the calibrator rejects the frame
            raise FloatingPointError("the motion propagation overflowed")
        self.R, self.x = R, np.concatenate([xm, self.x[L.dim:]])
        self._transition = Fm               # the motion block's, for the change test
        self.P = predict_covariance(self.P, Fm, self._q_rate * abs(dt))    # Q dt, diagonal
        self.t = t

    def _measure(self, R, x, s: Sample, use):
        """``(y, H, seen, reason)`` at ``(R, x)``: innovation and Jacobian rows
        of the points in ``use`` the frame observed (the factor's workspace:
        stereo, :meth:`onlinecal.factors.stereo_workspace.FrameWorkspace.innovation`,
        one compiled kinematics pass; pixel cameras, each (camera, point)
        seen, :class:`onlinecal.factors.pixels.PixelWorkspace`), and why they
        cannot be used (or None)."""
        y, H, seen, status = self._fit_model.workspace.innovation(
            R, x[self.layout.p], s, self._full_errors(x), self.active, use, self.layout.dim,
            self.dim)
        return y, H, seen, REASONS.get(status)

    def update(self, s: Sample):
        """IEKF/EKF update with every point seen in both cameras.

        Returns ``(nis, dof)`` or a rejection reason string. Past the early,
        iterated frames a frame is linearised once and goes through the
        compiled update (:func:`onlinecal.estimators.ekf_kernels.gated_update`);
        the general path (:func:`.update.general_update`: iterations,
        dropping a point beyond its gate) computes the same."""
        y, H, seen, fault = self._measure(self.R, self.x, s, self._fit_model.every_point)
        self._innovation = (y, H, seen)     # at the predicted state, for the change test
        if not self.factor.enough(seen, y):
            return "too_few_points"
        if fault:
            return fault
        early = self._iterated()
        r2 = self.noise.variance
        if self.factor.compiled_update and not early:
            prob = self.cfg.gate_probability
            status, nis, dx, P = gated_update(self.P, H, y, r2, threshold(4, prob),
                                              threshold(y.size, prob))
            if status == OK:
                x = self.x + dx                  # x[:3] was 0: the attitude error is dx's
                self.R, x[:3] = exp_so3(x[:3]) @ self.R, 0.0
                self.x, self.P = x, P
                self._fix_axis_gauge()
                self.points_dropped, self._points_used = 0, seen
                return nis, y.size
            if status != POINT:
                return "outlier_frame" if status == FRAME else "non_finite"
        options = UpdateOptions(r2, self.cfg.iterations if early else 1,
                                self.cfg.gate_probability, self.noise.estimated)
        out = general_update(self.R, self.x, self.P, Innovation(y, H, seen),
                             lambda R, x, use: self._measure(R, x, s, use),
                             self.factor.gate_units, options)
        if isinstance(out, str):
            return out
        self.R, self.x, self.P = out.R, out.x, out.P
        self._fix_axis_gauge()
        if out.variance is not None:
            squares, redundancy = out.variance
            self._set_variance((self._variance[0] + squares, self._variance[1] + redundancy))
        self.points_dropped, self._points_used = out.dropped, out.seen
        return out.nis, out.rows          # the gate's frame NIS: the prior's innovation

    def _iterated(self) -> bool:
        """Whether this frame's update is iterated (the first
        ``[filter] iterated_frames`` frames of the filter)."""
        return self.frames < self.identify_after + self.cfg.iterated_frames

    def _set_variance(self, sums) -> None:
        """An estimated noise's new sums and, when they determine one, its
        model (:mod:`.variance`), with the covariance rescaled to it: ``P``
        times ``(sigma_new / sigma_old)^2``, exact for the share of ``P``
        the data determine (a linear model's posterior covariance is
        proportional to its noise variance), so that every 1-sigma is under
        the noise now, as the batch posterior of the same frames is."""
        self._variance = sums
        sigma = sigma_of(sums)
        if sigma is not None:
            if self.P is not None:
                self.P = self.P * (sigma / self.noise.sigma) ** 2
            self.noise = NoiseModel(sigma, estimated=True)
