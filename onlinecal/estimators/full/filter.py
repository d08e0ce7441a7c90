"""The full-information calibrator (docs/model.md section 10): one extended Kalman
filter on the raw image points of both cameras.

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

``sigma`` is the noise model's (:class:`onlinecal.model.noise.NoiseModel`), and
so are the whitened residuals of the early window's MAP fits and the
per-frame pose test before them (:mod:`..frame_check`): every gate, NIS and
1-sigma of this filter is under that one model. An estimated model
(``[cameras] pixel_sigma = "auto"``) is re-estimated by each fit of the
early window and after each update (:mod:`.variance`), and the model now
is the one every later gate, NIS and 1-sigma is under.
"""

from __future__ import annotations

import math
from functools import partial

import numpy as np

from ...model.config import FilterConfig
from ...model.dynamics import MotionLayout, MotionPoint
from ...model.noise import NoiseModel
from ...model.parameters import ParameterSet
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.codes import FRAME, OK, POINT, REASONS
from ...numerics.kernel_cache import announce_compile, load_kernels
from ...numerics.rotations import exp_so3, log_so3
from ...numerics.spd import SPDFactor
from .. import ekf_kernels, identifiability
from ..contract import StepResult
from ..ekf_kernels import gated_update, pin_axis_gauge, predict_covariance
from ..frame_check import ReferencePoseTest, check_frame, check_frame_pose, pose_residuals
from ..gating import gate_frame, threshold
from ..identifiability import Identifiability
from . import initialisation, window_fit
from .initialisation import initial_motion
from .variance import robust_sigma, sigma_of, update_component
from .window_fit import WindowFit

__all__ = ["FullInformationFilter"]

#: the initial window may grow to this many times ``identify_after`` frames
#: while it cannot tell which of its frames is bad
DEFER_FACTOR = 2
#: the early window's refits go on to at least this many frames while the
#: time offset is estimated: over a stretch of smooth motion its column is
#: nearly a combination of the theta columns (their joint velocities change
#: slowly), so the linearisation errors a plain EKF accumulates move it by
#: several of its 1-sigmas where a refit of the window does not
OFFSET_REFIT_UNTIL = 200

#: a step's own work in the units of ``[filter] step_budget`` (a frame's
#: relinearisation in a window fit, :mod:`.window_fit`), charged before the
#: fit's share: a frame's pose test (:mod:`onlinecal.factors.stereo_pose`), its compiled
#: update, each iteration of an iterated update (numpy), and the start of
#: a refit (its priors at the state now)
POSE_TEST_UNITS, UPDATE_UNITS, ITERATION_UNITS, REFIT_START_UNITS = 7, 3, 6, 4
#: the first fit's start (the motion from the buffered frames' poses, the
#: priors), in the same units
START_UNITS = 6
#: the first fit starts once this share of the identification window
#: (``identify_after`` frames) is buffered, at least ``MIN_START`` frames
#: (the start's lever and translation polynomial need three poses): its
#: first pass takes each frame as it arrives, and its rank test, over the
#: whole window, runs when the window is complete. Work that would wait
#: for the last frame is done in the steps before it.
START_SHARE, MIN_START = 0.8, 3

#: the share of ``[filter] step_budget`` a refit's step takes: the filter
#: runs meanwhile and no estimate waits for a refit, so its steps are kept
#: below the first fit's, whose end the filter's start waits for
REFIT_SHARE = 0.8


class FullInformationFilter:
    """EKF over motion + link errors, fed one frame at a time (see module doc).
    ``factor`` is the sensor's (:mod:`onlinecal.factors`: stereo points or
    pixel cameras), ``noise`` the image-noise model (the calibrator's; an
    ``estimated`` one is replaced by the filter's estimate as the data
    arrive)."""

    stage = "initialising"
    #: the lists a step appends to; everything else a step rebinds, never
    #: writes into (:mod:`onlinecal.estimators.contract`)
    lists_in_place = ("_window", "_poses")

    def __init__(self, factor, setup: Setup, cfg: FilterConfig, noise: NoiseModel):
        self.setup, self.cfg, self.noise = setup, cfg, noise
        self.factor = factor
        self.layout = MotionLayout(setup.motion_model, setup.translation_degree)
        self.params = ParameterSet(setup.robot, cfg.estimate_mount,
                                   time_offset=cfg.estimate_time_offset)
        self.names = self.params.names
        #: the kinematic parameters (what the calibrator reports as link errors)
        self._kinematic = self.params.kinematic_size
        self.active = np.arange(len(self.names))        # link parameters in the state
        self.identifiability = None
        self.R = None
        self.x = None
        self.P = None
        self.t = None
        self.frames = 0
        self._window: list[Sample] = []     # frames of the early, refitted window
        self._poses: list[np.ndarray] = []  # their pose-test poses, while initialising
        self._fitting = None                # the window's fit under way (.window_fit)
        self._waiting = False               # a frame beyond the gate waits for a fit
        #: frames buffered before the first fit (``identify_after``, 0: automatic)
        self.identify_after = cfg.identification_frames(setup.motion_model, self.params.size,
                                                         factor.meas_dim)
        #: the early window's last refit (``refit_until``; ``OFFSET_REFIT_UNTIL``)
        self._refit_until = max(cfg.refit_until, OFFSET_REFIT_UNTIL) \
            if cfg.estimate_time_offset else cfg.refit_until
        self._last_fit = self.identify_after
        #: the last fit's passes ran out before its step converged: the next
        #: starts at once and, as the first, takes the whole budget
        self._capped = False
        self._fit_std = None                # state 1-sigma after the last fit
        #: window size when its last screening could not tell which frame is
        #: bad (None: it could); the next screening waits until it grows by half
        self._unexplained_at = None
        self.points_dropped = 0             # by the gate, in the last accepted frame
        self.late_rejected = 0              # window frames the post-fit test removed
        #: an estimated noise's sums (squares, redundancy), .variance; None before a fit
        self._variance = None
        self._every_point = np.ones(setup.object_points.shape[0], dtype=bool)
        self._none_pending = (np.arange(0), np.zeros(0))
        # load (or compile) every kernel now, not in a control loop's first frames
        with announce_compile("full estimator", "about 20 s"):
            self._workspace = factor.workspace(self.params)
            #: the pose test's model: the factor's compiled one, or the
            #: reference model's (``frame_check``), built once
            self._pose_test = factor.pose_test(self._workspace) or ReferencePoseTest(setup)
            load_kernels(ekf_kernels, identifiability, window_fit, initialisation)
            self.layout.propagate(np.eye(3), np.zeros(self.layout.dim), 0.0, 1.0)
        self._set_active(self.active)

    def _set_active(self, active):
        """Choose the link parameters in the state; rebuilds what depends on it
        once, not per frame (identity, process-noise rates)."""
        self.active = active
        self._link_slots = self.layout.dim + np.arange(active.size)
        kinematic = active < self._kinematic
        self._kinematic_active = active[kinematic]
        self._kinematic_slots = self._link_slots[kinematic]
        self._eye = np.eye(self.dim)
        self._q_rate = np.diag(self._process_noise(1.0)).copy()

    # -- state bookkeeping -------------------------------------------------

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

    def time_offset(self) -> dict:
        """The camera-to-joint time offset, ``{"value": s, "std": s,
        "identifiable": bool}`` (:attr:`onlinecal.Estimate.time_offset`):
        value and std None before the first fit, and when the rank test
        pinned it (an arm that barely moves: not identifiable). The offset
        is the state's last entry while it is estimated."""
        identifiable = bool(self.active[-1] == self._kinematic)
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

    def _initial_covariance(self, active) -> np.ndarray:
        """The prior covariance of the motion block and the parameters ``active``."""
        c, L = self.cfg, self.layout
        var = np.zeros(L.dim)
        var[L.phi], var[L.p] = c.std_attitude ** 2, c.std_position ** 2
        if L.rotating:
            var[L.omega] = c.std_omega ** 2
            if L.precessing:
                var[L.omega_body] = c.std_omega ** 2
            var[L.u] = c.std_centre ** 2
            for i in range(1, L.degree + 1):
                var[L.b(i)] = c.std_translation ** 2
        links = self.params.prior_std(c) ** 2
        return np.diag(np.concatenate([var, links[active]]))

    def _process_noise(self, dt: float) -> np.ndarray:
        c, L = self.cfg, self.layout
        q = np.zeros(L.dim)
        q[L.p] = c.q_position
        if L.rotating:
            q[L.omega] = c.q_omega
            if L.degree:
                q[L.b(1)] = c.q_translation
        angle, length = c.q_link_angle, c.q_link_length
        links = self.params.per_parameter({"theta": angle, "alpha": angle, "a": length,
                                           "d": length, "pose_angle": angle,
                                           "pose_length": length, "time_offset": 0.0})
        return np.diag(np.concatenate([q, links[self.active]]) * abs(dt))

    # -- the filter --------------------------------------------------------

    def _begin_fit(self, initial: bool, screen: bool = True):
        """Start a MAP fit of the window (:mod:`.window_fit`, advanced by
        :meth:`_advance`). The first (``initial``) starts at the motion of
        the buffered frames' poses (``initialisation.initial_motion``) with
        every link error, its first pass over the identification window
        (the frames still to come join it as they arrive), and runs the
        rank test; the later ones at the
        state now, with every parameter and the rank test again while a
        weakly determined one is pinned (``Identifiability.weak``): a short
        window of a smoothly moving arm can leave a parameter below the
        test's threshold that a longer one determines (pinned at its
        nominal value, it would bias the others)."""
        every = np.arange(len(self.names))
        if initial:
            if self.noise.estimated:
                self._screen_at_robust_noise()
            ref = initial_motion(self.layout, self._poses, [s.t for s in self._window])
            self._set_active(every)
            self._fitting = WindowFit.begin(self, ref, np.zeros(len(self.names)), every, True,
                                            screen, self.identify_after)
        else:
            rank = bool(self.identifiability.weak)
            self._fitting = WindowFit.begin(self, self.motion_point(), self._full_errors(self.x),
                                            every if rank else self.active, rank)

    def _advance(self, spent: int):
        """The window fit's work of this step, ``[filter] step_budget`` units
        (a refit's ``REFIT_SHARE`` of them, unless it follows a fit whose
        passes ran out) with ``spent`` of them on the step's own frame
        (:meth:`.window_fit.WindowFit.advance`); an ended fit becomes the
        filter state, without the frames its screening deleted. A screening
        that cannot tell which frame is bad (``frame_check.screen_window``)
        leaves state and window as they are, and so does a fit whose normal
        equations lose positive definiteness: the window is screened again
        once it has grown by half (:meth:`_may_screen`); the first fit, up
        to ``DEFER_FACTOR`` times the identification window, after which
        the fit of every frame starts the filter."""
        if self._fitting is None:
            return
        initial = self.x is None
        budget = self.cfg.step_budget if initial or self._capped else \
            max(1, int(self.cfg.step_budget * REFIT_SHARE))
        try:
            self._fitting, outcome = self._fitting.advance(self, self._window, budget, spent)
        except np.linalg.LinAlgError:
            # normal equations no longer positive definite (a stream the
            # model cannot explain drove the iterate off): the fit is
            # dropped like one that cannot tell which frame is bad, instead
            # of failing, and rejecting, every frame from now on
            self._fitting, outcome = None, None
        if self._fitting is not None:
            return
        self._waiting = False
        if outcome is None:
            self._unexplained_at = len(self._window)
            if initial:
                self.identifiability = None
                self._set_active(np.arange(len(self.names)))
                if self._deferred_too_long():
                    self._begin_fit(True, screen=False)
            return
        kept, point, e, cov, active, ident, variance, capped = outcome
        if ident is not None:
            self.identifiability = ident
        self._set_active(active)
        if variance is not None:
            self._set_variance(variance)
        self._unexplained_at = None
        self.late_rejected += len(self._window) - len(kept)
        self._window = kept
        self._last_fit, self._capped = len(kept), capped
        self._start(point, e, cov)
        if initial:
            self._poses, self.stage = [], "full"

    def _screen_at_robust_noise(self) -> None:
        """An estimated noise at the first fit's start: the robust noise of
        the buffered frames' pose-test residuals (:func:`.variance.robust_sigma`),
        and each frame's pose test again at it (points and frames it
        rejects leave the window, counted late rejected). Nothing changes
        when it would leave fewer than two frames."""
        res = [pose_residuals(self.setup, s, T)
               for s, T in zip(self._window, self._poses)]
        sigma = robust_sigma(res, 6)
        if sigma is None:
            return
        noise, prob = NoiseModel(sigma, estimated=True), self.cfg.gate_probability
        kept = []
        for s, T, r in zip(self._window, self._poses, res):
            # the pose fit does not depend on the noise: a frame within the
            # gate at the new noise stays as it is, only one beyond it is tested
            if r @ r <= sigma ** 2 * threshold(r.size - 6, prob):
                kept.append((s, T))
                continue
            c, reason, _, pose = check_frame_pose(self.setup, s, prob, noise, self._pose_test)
            if reason is None:
                kept.append((c, pose))
        if len(kept) < 2:
            return
        self.noise = noise
        self.late_rejected += len(self._window) - len(kept)
        self._window, self._poses = [c for c, _ in kept], [pose for _, pose in kept]

    def _set_variance(self, sums) -> None:
        """An estimated noise's new sums and, when they determine one, its
        model (:mod:`.variance`)."""
        self._variance = sums
        sigma = sigma_of(sums)
        if sigma is not None:
            self.noise = NoiseModel(sigma, estimated=True)

    def _deferred_too_long(self) -> bool:
        return len(self._window) >= DEFER_FACTOR * self.identify_after

    def _may_screen(self) -> bool:
        """Whether the window is worth screening again: it was explained at
        its last screening, or has grown by half since (bounds the work on a
        stream the window cannot sort out: a screening costs up to
        ``1 + frame_check.DELETIONS`` fits of the window)."""
        return self._unexplained_at is None or len(self._window) >= 1.5 * self._unexplained_at

    def _fit_priors(self, ref: MotionPoint, e0, active):
        """``(cols, prior_std, prior_offset)`` of the MAP fit of the window
        started at ``(ref, e0)`` over the parameters ``active``: the priors
        of ``[filter.initial_std]``, link errors 0 +- std, lever and
        translation 0 +- std (the start's values, from a short window where
        the two trade off, only seed the solver), pose and rates at the
        start +- std (wide; the data dominate)."""
        L = self.layout
        cols = np.concatenate([np.arange(L.dim), L.dim + active])
        prior = np.sqrt(np.diag(self._initial_covariance(active)))
        offset = np.zeros(cols.size)
        offset[L.dim:] = -e0[active]
        if L.rotating:
            offset[L.u.start:L.dim] = -ref.x[L.u.start:]
        return cols, prior, offset

    def _start(self, point: MotionPoint, e, cov):
        """The filter state from a fit of the window."""
        self.R, self.t = point.R, point.t
        self.x = np.concatenate([point.x, e[self.active]])
        self.P = np.ascontiguousarray(cov)     # the kernels' one compiled layout
        self._fix_axis_gauge()
        self._fit_std = np.sqrt(np.diag(self.P))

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
        self.P = predict_covariance(self.P, Fm, self._q_rate * abs(dt))    # Q dt, diagonal
        self.t = t

    def _measure(self, R, x, s: Sample, use):
        """``(y, H, seen, reason)`` at ``(R, x)``: innovation and Jacobian rows
        of the points in ``use`` the frame observed (the factor's workspace:
        stereo, :meth:`onlinecal.factors.stereo_workspace.FrameWorkspace.innovation`,
        one compiled kinematics pass; pixel cameras, each (camera, point)
        seen, :class:`onlinecal.factors.pixels.PixelWorkspace`), and why they
        cannot be used (or None)."""
        y, H, seen, status = self._workspace.innovation(
            R, x[self.layout.p], s, self._full_errors(x), self.active, use, self.layout.dim,
            self.dim)
        return y, H, seen, REASONS.get(status)

    def _full_errors(self, x) -> np.ndarray:
        e = np.zeros(len(self.names))
        e[self.active] = x[self.layout.dim:]
        return e

    def _innovation_covariance(self, H, P, r2):
        """``(P H^T, S = H P H^T + r2 I)``."""
        PHt = P @ H.T
        S = H @ PHt
        S.flat[::S.shape[0] + 1] += r2
        return PHt, S

    def update(self, s: Sample):
        """IEKF/EKF update with every point seen in both cameras.

        Returns ``(nis, dof)`` or a rejection reason string. Past the early,
        iterated frames a frame is linearised once and goes through the
        compiled update (:func:`onlinecal.estimators.ekf_kernels.gated_update`);
        the general path below (iterations, dropping a point beyond its gate)
        computes the same."""
        y, H, seen, fault = self._measure(self.R, self.x, s, self._every_point)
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
        iterations = self.cfg.iterations if early else 1
        R0, x0, P = self.R, self.x, self.P
        Ri, xi = R0, x0.copy()
        PHt, S = self._innovation_covariance(H, P, r2)
        units = self.factor.gate_units(y.size)
        gate = gate_frame(y, S, self.cfg.gate_probability, rows=units)   # ..gating
        if gate.reason:
            return gate.reason
        if not gate.keep.all():
            rows = np.sort(units[gate.keep].ravel())
            seen[seen] = gate.keep
            y, H, PHt, S = y[rows], H[rows], PHt[:, rows], S[np.ix_(rows, rows)]
        for it in range(iterations):
            if it:
                y, H, _, fault = self._measure(Ri, xi, s, seen)
                if fault:
                    return fault
                PHt, S = self._innovation_covariance(H, P, r2)
            # deviation of the iterate from the prior, in the prior's tangent space
            dev = xi - x0
            if it:
                dev[:3] = log_so3(Ri @ R0.T)
            cf = SPDFactor(S)
            K = cf.solve(PHt.T).T
            innov = y + H @ dev if it else y
            K_innov = K @ innov
            delta = K_innov - (dev if it else 0.0)
            xn = xi + delta
            Rn = exp_so3(xn[:3]) @ Ri
            xn[:3] = 0.0
            step = np.abs(delta[:3]).max()
            Ri, xi = Rn, xn
            if it and step < 1e-10:
                break
        IKH = self._eye - K @ H
        P = IKH @ P @ IKH.T + r2 * (K @ K.T)
        self.R, self.x, self.P = Ri, xi, np.ascontiguousarray(0.5 * (P + P.T))
        self._fix_axis_gauge()
        if self.noise.estimated:
            squares, redundancy = update_component(innov, H, K, K_innov)
            self._set_variance((self._variance[0] + squares, self._variance[1] + redundancy))
        self.points_dropped, self._points_used = gate.dropped, seen
        return gate.nis, y.size          # the gate's frame NIS: the prior's innovation

    def step(self, s: Sample) -> StepResult:
        """One validated frame (:meth:`_consume`), with the points its gate
        dropped, the early-window frames its fit removed, and whether a
        fit of the window is still under way (its work deferred to later
        steps: this step's estimate is the filter's without it)."""
        late = self.late_rejected
        return StepResult.of(self._consume(s), self.points_dropped, self.late_rejected - late,
                             self._fitting is not None)

    def _consume(self, s: Sample):
        """Consume one frame; returns ``(nis, dof)``, None while initialising,
        or a rejection reason.

        The first ``identify_after`` frames are buffered (stage
        ``initialising``), each with its own pose test
        (``frame_check.check_frame``); a MAP fit of that window starts once
        ``START_SHARE`` of it is in (:meth:`_first_fit_at`, :meth:`_begin_fit`:
        the rank test, on the whole window, pins the gauge; priors from
        ``[filter.initial_std]``), spread over the next steps
        (:mod:`.window_fit`), and its solution starts the filter (later
        while the window cannot tell which frame is bad, see
        :meth:`_advance`). Every fit drops the frames it cannot explain
        (``frame_check.screen_window``).
        Until ``refit_until`` frames (with the time offset estimated, at
        least ``OFFSET_REFIT_UNTIL``), a fit is started again each time
        their number grows by half, or sooner when a state's 1-sigma has
        shrunk by a third since the last fit: an iterated smoother over the
        early window, where a plain EKF linearised at a poorly known state is
        biased and overconfident (the bilinear omega-lever term of the
        propagation; the space/body split of a precession, which a short
        window barely determines — one frame linearised at a wrong split can
        cut its sigma five-fold while its error stays). The window closes
        once no fit is under way, or at ``DEFER_FACTOR`` times
        ``refit_until`` frames whatever is under way (:meth:`_stuck`)."""
        if self.x is None:
            s, reason, self.points_dropped, pose = check_frame_pose(
                self.setup, s, self.cfg.gate_probability, self.noise, self._pose_test)
            if reason:
                return reason
            self._window.append(s)
            self._poses.append(pose)
            self.frames += 1
            spent = POSE_TEST_UNITS
            if self._fitting is None and len(self._window) >= self._first_fit_at() \
                    and (self._may_screen() or self._deferred_too_long()):
                self._begin_fit(True, self._may_screen())
                spent += START_UNITS
            self._advance(spent)
            return None
        spent = self._update_units()
        self.predict(s.t)
        out = self.update(s)
        waits = bool(self._window) and (
            out == "outlier_frame" or (not isinstance(out, str) and self.points_dropped > 0))
        if waits:
            out = self._wait_for_fit(s)
            spent += POSE_TEST_UNITS
        if isinstance(out, str):
            return out
        self.frames += 1
        if self._window:
            if not waits:
                self._window.append(s.keep(self._points_used))
            n = len(self._window)
            shrunk = np.any(1.5 * np.sqrt(np.diag(self.P)) < self._fit_std)
            if self._fitting is None and self._may_screen() \
                    and (n >= 1.5 * self._last_fit or shrunk or self._waiting or self._capped):
                self._begin_fit(False)
                spent += REFIT_START_UNITS
            self._advance(spent)
            if n >= self._refit_until and (self._fitting is None or self._stuck(n)):
                self._close_window()
        return out

    def _first_fit_at(self) -> int:
        """Frames buffered when the first fit starts: ``START_SHARE`` of the
        identification window (at least ``MIN_START``), or the window
        itself once a fit of it could not tell which frame is bad."""
        if self._unexplained_at is not None:
            return self.identify_after
        return max(MIN_START, int(START_SHARE * self.identify_after))

    def _iterated(self) -> bool:
        """Whether this frame's update is iterated (the first
        ``[filter] iterated_frames`` frames of the filter)."""
        return self.frames < self.identify_after + self.cfg.iterated_frames

    def _update_units(self) -> int:
        """What this step's update costs in units (:meth:`update`)."""
        return self.cfg.iterations * ITERATION_UNITS if self._iterated() else UPDATE_UNITS

    def _stuck(self, n: int) -> bool:
        """The early window has grown to ``DEFER_FACTOR`` times
        ``refit_until`` frames with a fit still under way: a stream its fits
        cannot explain (every frame beyond the gate waits for the next fit)."""
        return n >= DEFER_FACTOR * self._refit_until

    def _close_window(self) -> None:
        """End the early window (and a fit under way): from now on a frame
        beyond the gate is rejected, and the health watch sees it."""
        self._window, self._fitting, self._waiting = [], None, False

    def _wait_for_fit(self, s: Sample):
        """A frame (or a point) beyond the gate while the early window is
        still refitted: the EKF's prediction is overconfident there (see
        ``_consume``), so the frame's own pose test (``frame_check.check_frame``)
        decides its points and a fit of the window with the frame decides
        the frame (``frame_check.screen_window``): the frame waits in the
        window, the state only predicted, for a fit that has it (started
        now unless one is under way). None if the frame stays, else why not."""
        clean, reason, dropped = check_frame(self.setup, s, self.cfg.gate_probability,
                                             self.noise, self._pose_test)
        if reason:
            return reason
        self._window.append(clean)
        self.points_dropped, self._waiting = dropped, True
        return None

    # -- checkpoint (onlinecal.checkpoint) ----------------------------------

    def state(self) -> dict:
        """Everything ``step`` depends on: arrays and plain values (no objects)."""
        ident = self.identifiability
        w = self._window
        return {
            "stage": self.stage, "R": self.R, "x": self.x, "P": self.P, "t": self.t,
            "frames": self.frames, "active": self.active, "last_fit": self._last_fit,
            "capped": self._capped,
            "fit_std": self._fit_std, "points_dropped": self.points_dropped,
            "unexplained_at": self._unexplained_at,
            "late_rejected": self.late_rejected, "waiting": self._waiting,
            "noise_sigma": self.noise.sigma,
            "variance": None if self._variance is None else list(self._variance),
            "fitting": None if self._fitting is None else self._fitting.state(),
            "poses": np.array(self._poses).reshape(-1, 4, 4),
            "identifiability": None if ident is None else ident.plain(),
            "window": self.factor.window_record(w, self.params.time_offset),
        }

    def load_state(self, st: dict) -> None:
        """Inverse of :meth:`state` on a filter built from the same setup and config."""
        P = st["P"]        # None before the first fit (a 1-element array if made one)
        self.stage, self.R, self.x, self.t = st["stage"], st["R"], st["x"], st["t"]
        self.P = None if P is None else np.ascontiguousarray(P)
        self.frames, self._last_fit, self._fit_std = st["frames"], st["last_fit"], st["fit_std"]
        self._capped = st["capped"]
        self._unexplained_at = st["unexplained_at"]
        self.points_dropped, self.late_rejected = st["points_dropped"], st["late_rejected"]
        self._waiting, self._poses = st["waiting"], list(st["poses"])
        self.noise = NoiseModel(st["noise_sigma"], self.noise.estimated)
        self._variance = None if st["variance"] is None else tuple(st["variance"])
        self._fitting = None if st["fitting"] is None else WindowFit.from_state(st["fitting"])
        self._set_active(np.asarray(st["active"], dtype=np.int64))
        ident = st["identifiability"]
        self.identifiability = None if ident is None else Identifiability.from_plain(ident)
        self._window = self.factor.window_frames(st["window"])

    def motion_point(self) -> MotionPoint:
        return self.deferred_motion_point(None)()

    def deferred_motion_point(self, errors) -> partial:
        """:meth:`motion_point` now, as the calibrator's snapshot takes it
        (:meth:`..two_stage.filter.TwoStageFilter.deferred_motion_point`; the motion
        here is a slice of the state, ``errors`` not needed)."""
        return partial(MotionPoint, self.t, self.R.copy(), self.x[:self.layout.dim].copy())
