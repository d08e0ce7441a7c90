"""The full-information calibrator (docs/model.md section 10): one extended Kalman
filter on the raw image points of both cameras (:class:`.core.MotionEKF`: the
state, its prediction and update), started and refitted by MAP fits of an
early window of frames (:mod:`.window_fit`, on the schedule of
:mod:`.schedule`).

``sigma`` is the noise model's (:class:`onlinecal.model.noise.NoiseModel`), and
so are the whitened residuals of the early window's MAP fits and the
per-frame pose test before them (:mod:`..frame_check`): every gate, NIS and
1-sigma of this filter is under that one model. An estimated model
(``[cameras] pixel_sigma = "auto"``) is re-estimated by each fit of the
early window and after each update (:mod:`.variance`), and the model now
is the one every later gate, NIS and 1-sigma is under.

Once the early window has closed, every frame runs the change test
(:mod:`.changes`): a knocked parameter is named, sized and its estimate
moved instead of the frames after the knock being rejected.
"""

from __future__ import annotations

import numpy as np

from ...model.config import FilterConfig
from ...model.dynamics import MotionPoint
from ...model.noise import NoiseModel
from ...model.sample import Sample
from ...model.setup import Setup
from ...numerics.kernel_cache import announce_compile, load_kernels
from .. import ekf_kernels, identifiability
from ..contract import StepResult, evolved
from ..frame_check import ReferencePoseTest, check_frame, check_frame_pose
from ..identifiability import Identifiability
from ..work_units import (
    ITERATION_UNITS,
    POSE_TEST_UNITS,
    REFIT_START_UNITS,
    START_UNITS,
    UPDATE_UNITS,
)
from . import changes, initialisation, window_fit
from .changes import FullChanges
from .initialisation import initial_motion, screen_at_robust_noise
from .priors import fit_priors
from .schedule import WindowSchedule
from .window_fit import WindowFit, fit_from_record, fit_record

__all__ = ["FullInformationFilter"]


class FullInformationFilter(FullChanges):
    """The EKF over motion + link errors (:class:`.core.MotionEKF`) with its
    early window, fed one frame at a time (see module doc). ``factor`` is
    the sensor's (:mod:`onlinecal.factors`: stereo points or pixel
    cameras), ``noise`` the image-noise model (the calibrator's)."""

    stage = "initialising"
    #: the lists a step appends to; everything else a step rebinds, never
    #: writes into (:mod:`onlinecal.estimators.contract`)
    lists_in_place = ("_window", "_poses")

    def __init__(self, factor, setup: Setup, cfg: FilterConfig, noise: NoiseModel):
        # load (or compile) every kernel now, not in a control loop's first frames
        with announce_compile("full estimator", "about 20 s"):
            super().__init__(factor, setup, cfg, noise)
            #: the pose test's model: the factor's compiled one, or the
            #: reference model's (``frame_check``), built once
            self._pose_test = factor.pose_test(self._fit_model.workspace) \
                or ReferencePoseTest(setup)
            load_kernels(ekf_kernels, identifiability, window_fit, initialisation, changes)
            self.layout.propagate(np.eye(3), np.zeros(self.layout.dim), 0.0, 1.0)
        self._window: list[Sample] = []     # frames of the early, refitted window
        self._poses: list[np.ndarray] = []  # their pose-test poses, while initialising
        self._fitting = None                # the window's fit under way (.window_fit)
        self._schedule = WindowSchedule.of(cfg, self.identify_after)
        self.late_rejected = 0              # window frames the post-fit test removed

    def buffered(self) -> tuple[list, list]:
        """``(frames, poses)``: before the first fit, the frames buffered for
        it and their pose tests' object poses (4x4, base frame); after it,
        both empty."""
        return (list(self._window), list(self._poses)) if self.x is None else ([], [])

    def _begin_fit(self, initial: bool, screen: bool = True):
        """Start a MAP fit of the window (:mod:`.window_fit`, advanced by
        :meth:`_advance`). The first (``initial``) starts at the motion of
        the buffered frames' poses (``initialisation.initial_motion``) with
        every link error, its first pass over the identification window
        (the frames still to come join it as they arrive), and runs the
        rank test; the later ones at the state now, with every parameter
        and the rank test again while a weakly determined one is pinned
        (``Identifiability.weak``): a short window of a smoothly moving arm
        can leave a parameter below the test's threshold that a longer one
        determines (pinned at its nominal value, it would bias the
        others)."""
        every = np.arange(len(self.names))
        if initial:
            if self.noise.estimated:
                self._screen_at_robust_noise()
            ref = initial_motion(self.layout, self._poses, [s.t for s in self._window])
            e0, active, rank = np.zeros(len(self.names)), every, True
            self._set_active(every)
            end = max(self.identify_after, len(self._window))
        else:
            rank = bool(self.identifiability.weak)
            ref, e0 = self.motion_point(), self._full_errors(self.x)
            active, end = (every if rank else self.active), len(self._window)
        priors = fit_priors(self.layout, self.params, self.cfg, ref, e0, active)
        # a refit's screening trims its window (window_fit's module doc):
        # frames waiting for it leave the state only predicted, so a refit
        # without a verdict would freeze it
        self._fitting = evolved(WindowFit.begin(ref, e0, priors, self.noise.sigma, rank, screen,
                                                end), together=not initial)

    def _advance(self, spent: int):
        """The window fit's work of this step
        (:meth:`.schedule.WindowSchedule.budget` units, ``spent`` of them on
        the step's own frame, :meth:`.window_fit.WindowFit.advance`); an
        ended fit becomes the filter state, without the frames its
        screening deleted. A screening that cannot tell which frame is bad
        (``frame_check.screen_window``) leaves state and window as they
        are, and so does a fit whose normal equations lose positive
        definiteness: the window is screened again once it has grown by
        half; the first fit, up to ``DEFER_FACTOR`` times the
        identification window, after which the fit of every frame starts
        the filter."""
        if self._fitting is None:
            return
        initial = self.x is None
        budget = self._schedule.budget(self.cfg.step_budget, initial)
        try:
            self._fitting, outcome = self._fitting.advance(self._fit_model, self._window,
                                                           budget, spent)
        except np.linalg.LinAlgError:
            # normal equations no longer positive definite (a stream the
            # model cannot explain drove the iterate off): the fit is
            # dropped like one that cannot tell which frame is bad, instead
            # of failing, and rejecting, every frame from now on
            self._fitting, outcome = None, None
        if self._fitting is not None:
            return
        if outcome is None:
            self._schedule = self._schedule.unexplained(len(self._window))
            if initial:
                self.identifiability = None
                self._set_active(np.arange(len(self.names)))
                if self._schedule.deferred_too_long(len(self._window)):
                    self._begin_fit(True, screen=False)
            return
        self._adopt(*outcome)
        if initial:
            self._poses, self.stage = [], "full"

    def _adopt(self, kept, point: MotionPoint, e, cov, active, ident, variance, capped):
        """The filter state from an ended fit of the window
        (:meth:`.window_fit.WindowFit.advance` gives its outcome)."""
        if ident is not None:
            self.identifiability = ident
        self._set_active(active)
        if variance is not None:
            self._set_variance(variance)
        self.late_rejected += len(self._window) - len(kept)
        self._window = kept
        self.R, self.t = point.R, point.t
        self.x = np.concatenate([point.x, e[self.active]])
        # the fit's covariance is under the noise it ended at: the estimate's
        # to window_fit.SIGMA_TOL
        self.P = np.ascontiguousarray(cov)     # the kernels' one compiled layout
        self._fix_axis_gauge()
        self._schedule = self._schedule.fitted(len(kept), capped, np.sqrt(np.diag(self.P)))

    def _screen_at_robust_noise(self) -> None:
        """An estimated noise at the first fit's start
        (:func:`.initialisation.screen_at_robust_noise`): the frames it
        rejects leave the window, counted late rejected."""
        screened = screen_at_robust_noise(self.setup, self._window, self._poses,
                                          self.cfg.gate_probability, self._pose_test)
        if screened is None:
            return
        self.noise, window, self._poses = screened
        self.late_rejected += len(self._window) - len(window)
        self._window = window

    def step(self, s: Sample) -> StepResult:
        """One validated frame (:meth:`_consume`), with the points its gate
        dropped, the early-window frames its fit removed, and whether a
        fit of the window is still under way (its work deferred to later
        steps: this step's estimate is the filter's without it)."""
        late = self.late_rejected
        out = self._consume(s)
        if isinstance(out, StepResult):          # from the change test (.changes)
            return out
        return StepResult.of(out, self.points_dropped, self.late_rejected - late,
                             self._fitting is not None)

    def _consume(self, s: Sample):
        """Consume one frame; returns ``(nis, dof)``, None while initialising,
        a rejection reason, or once the early window has closed the change
        test's outcome (:meth:`.changes.FullChanges._test_change`).

        The first ``identify_after`` frames are buffered (stage
        ``initialising``, :meth:`_buffer`); a MAP fit of that window starts
        once ``START_SHARE`` of it is in (:mod:`.schedule`,
        :meth:`_begin_fit`: the rank test, on the whole window, pins the
        gauge; priors from ``[filter.initial_std]``), spread over the next
        steps (:mod:`.window_fit`), and its solution starts the filter
        (later while the window cannot tell which frame is bad, see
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
        ``refit_until`` frames whatever is under way."""
        if self.x is None:
            return self._buffer(s)
        spent = self._update_units()
        before = self.R, self.x, self.P, self.t
        self.predict(s.t)
        prior = self.R, self.x, self.P, self.noise.variance
        out = self.update(s)
        if self._tests_changes():
            result = self._test_change(s, out, before, prior)
            if result.reason is None and result.change is None:
                self._fit_process_noise(prior)    # a jump's frame has no share
            return result
        waits = bool(self._window) and (
            out == "outlier_frame" or (not isinstance(out, str) and self.points_dropped > 0))
        if waits:
            out = self._wait_for_fit(s)
            spent += POSE_TEST_UNITS
        if isinstance(out, str):
            return out
        self.frames += 1
        if self._window:
            self._refit_window(s, waits, spent)
        else:
            self._fit_process_noise(prior)
        return out

    def _buffer(self, s: Sample):
        """An initialising frame: its pose test (``frame_check.check_frame_pose``),
        into the window, and the first fit's work of this step."""
        s, reason, self.points_dropped, pose = check_frame_pose(
            self.setup, s, self.cfg.gate_probability, self.noise, self._pose_test)
        if reason:
            return reason
        self._window.append(s)
        self._poses.append(pose)
        self.frames += 1
        spent = POSE_TEST_UNITS
        n = len(self._window)
        if self._fitting is None and self._schedule.starts_first_fit(n):
            self._begin_fit(True, self._schedule.may_screen(n))
            spent += START_UNITS
        self._advance(spent)
        return None

    def _refit_window(self, s: Sample, waited: bool, spent: int) -> None:
        """An accepted frame while the early window is refitted: into the
        window (unless it ``waited`` there already), a refit started when
        the schedule says so, this step's share of its work, and the
        window closed when its time has come (:mod:`.schedule`)."""
        if not waited:
            self._window.append(s.keep(self._points_used))
        n = len(self._window)
        if self._fitting is None and self._schedule.starts_refit(n, np.sqrt(np.diag(self.P))):
            self._begin_fit(False)
            spent += REFIT_START_UNITS
        self._advance(spent)
        if self._schedule.closes(n, self._fitting is not None):
            # from now on a frame beyond the gate is rejected, and the health watch sees it
            self._window, self._fitting = [], None
            self._schedule = evolved(self._schedule, waiting=False)

    def _update_units(self) -> int:
        """What this step's update costs in units (:meth:`update`)."""
        return self.cfg.iterations * ITERATION_UNITS if self._iterated() else UPDATE_UNITS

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
        self.points_dropped = dropped
        self._schedule = evolved(self._schedule, waiting=True)
        return None

    # -- checkpoint (onlinecal.checkpoint) ----------------------------------

    def state(self) -> dict:
        """Everything ``step`` depends on: arrays and plain values (no objects)."""
        ident = self.identifiability
        return {
            "stage": self.stage, "R": self.R, "x": self.x, "P": self.P, "t": self.t,
            "frames": self.frames, "active": self.active, **self._schedule.record(),
            "points_dropped": self.points_dropped, "late_rejected": self.late_rejected,
            "noise_sigma": self.noise.sigma,
            "variance": None if self._variance is None else list(self._variance),
            "fitting": None if self._fitting is None else fit_record(self._fitting),
            "poses": np.array(self._poses).reshape(-1, 4, 4),
            "identifiability": None if ident is None else ident.plain(),
            "window": self.factor.window_record(self._window, self.params.time_offset),
            "change_test": self.change_state(),
            "process_noise": None if self._process_noise is None else
            self._process_noise.record(),
        }

    def load_state(self, st: dict) -> None:
        """Inverse of :meth:`state` on a filter built from the same setup and config."""
        P = st["P"]        # None before the first fit (a 1-element array if made one)
        self.stage, self.R, self.x, self.t = st["stage"], st["R"], st["x"], st["t"]
        self.P = None if P is None else np.ascontiguousarray(P)
        self.frames, self._schedule = st["frames"], self._schedule.loaded(st)
        self.points_dropped, self.late_rejected = st["points_dropped"], st["late_rejected"]
        self._poses = list(st["poses"])
        self.noise = NoiseModel(st["noise_sigma"], self.noise.estimated)
        self._variance = None if st["variance"] is None else tuple(st["variance"])
        self._fitting = None if st["fitting"] is None else fit_from_record(st["fitting"])
        if self._process_noise is not None:
            self._process_noise = self._process_noise.loaded(st["process_noise"])
        self._set_active(np.asarray(st["active"], dtype=np.int64))
        ident = st["identifiability"]
        self.identifiability = None if ident is None else Identifiability.from_plain(ident)
        self._window = self.factor.window_frames(st["window"])
        self.load_change_state(st["change_test"])
