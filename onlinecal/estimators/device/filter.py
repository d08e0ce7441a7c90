"""The online estimator of a device log (docs/model.md section 12): link
errors and both device poses, frame by frame, from pose or position
measurements.

The parameters are static, so the extended Kalman filter is kept in
information form, one block per noise group g (``sigma_rotation``,
``sigma_position``, frames with their own ``cov``)::

    Lambda_g += H_g^T H_g,   b_g += H_g^T y_g,   c_g += y_g^T y_g
    P = (Lambda_0 + sum_g Lambda_g / sigma_g^2)^-1,   x = P sum_g b_g / sigma_g^2

with ``H`` the factor's Jacobian at the estimate when the frame arrives
and ``y = r + H x`` its linearised measurement (``r`` the residual): for a
known noise this is the EKF update of the same linearisation; kept per
group, an unknown sigma can be re-estimated at every frame
(variance components, :mod:`.fit`) and the estimate and covariance stay
those of the current sigmas.

An EKF keeps each frame's linearisation for ever, at an estimate that was
poorer than today's. Here every frame's ``(H, y)`` is kept (a few hundred
numbers), and each step relinearises ``RELINEARISE`` of them, oldest
linearisation first, at the current estimate (its old terms subtracted,
its new ones added): a fixed amount of work per step, the same frames on
every machine, and an estimate that approaches the batch maximum
likelihood of all frames so far instead of freezing early errors.

``Lambda_0`` is the prior (``[filter] initial_std``; the poses' angles
``mount_angle``, their lengths the arm's reach).

The first frames (``identify_after``, automatic: three frames per
parameter's worth of rows) are buffered and fitted together
(:func:`.fit.fit_pieces`, MAP with the same prior), which finds the gauge,
screens gross outliers and starts the sigmas. The fit is spread over
steps, ``work_units.DEVICE_STEP_UNITS`` of its pieces a step
(:class:`FitJob`); the frames that arrive meanwhile wait, and join the
information when it ends if they pass the gate at its estimate. Later
frames pass a chi-square gate on their innovation before they update. When
``LOCKOUT`` frames in a row fail it, the estimate is more likely wrong
than they are (a gate only ever sees the data through the estimate): all
frames so far, those included, are fitted again together (the same
screened fit as the window's, started from the estimate) and the
information rebuilt from that fit (a refit takes every frame as of one
arm: it forgets the changes below).

Before the gate, every frame runs the change test
(:mod:`onlinecal.estimators.change`) on the last ``WINDOW`` frames, held
ones and this one included. When it names a jump of parameter ``j`` from
frame ``o`` on, the value of ``j`` before the jump becomes one more
unknown of the information (with ``j``'s prior), which the frames before
``o`` see in place of ``j`` (their era): ``j`` is estimated again from the
changed frames, every other parameter keeps the information of all
frames, the covariance (``P``: the parameters' marginal) carries the
uncertainty of the old value, and the held frames are used. The step
reports the change (``StepResult.change``).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np

from ...factors import device_kernels
from ...factors.device import DeviceFactor
from ...model.config import FilterConfig
from ...model.devices import DeviceSetup, Measurement
from ...numerics.kernel_cache import load_kernels
from .. import identifiability
from ..change import WINDOW
from ..contract import StepResult
from ..gating import threshold
from ..identifiability import Identifiability
from ..work_units import DEVICE_START_UNITS, DEVICE_STEP_UNITS
from . import kernels
from .changes import DeviceChanges
from .fit import DeviceFit, fit_device, fit_pieces, start_sigmas

__all__ = ["LOCKOUT", "DeviceFilter", "FitJob"]

#: frames failing the gate in a row that make the estimator refit (module doc)
LOCKOUT = 3


@dataclass(frozen=True, eq=False)
class FitJob:
    """The first fit under way: the ``frames`` it fits, the units of its
    pieces run so far (``done``), and its outcome once it has ended
    (``fit``, its start waiting for a step with room). A value: the
    generator that runs the pieces is a cache keyed by the job
    (:func:`_advanced`), replayed from the start for a job it does not
    hold (a restored checkpoint, an undone step): the pieces are the same
    arithmetic in the same order, so the fit is bit-identical."""

    frames: tuple
    done: int = 0
    fit: DeviceFit | None = None


#: job -> the generator of its pieces, positioned after its ``done`` units
_RUNNING: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _advanced(job: FitJob, pieces, budget: int) -> tuple[FitJob, int]:
    """``(job, units)``: ``job`` after this step's pieces, at least one and
    then while ``budget`` units are left; ``pieces()`` makes the job's
    generator anew (:func:`.fit.fit_pieces`)."""
    run = _RUNNING.pop(job, None)
    if run is None:
        run, replayed = pieces(), 0
        while replayed < job.done:
            replayed += next(run)
    spent = 0
    while spent < budget:
        try:
            spent += next(run)
        except StopIteration as end:
            return FitJob(job.frames, job.done + spent, end.value), spent
    new = FitJob(job.frames, job.done + spent)
    _RUNNING[new] = run
    return new, spent


class DeviceFilter(DeviceChanges):
    """Information-form EKF over the parameters of a device log (module doc)."""

    stage = "initialising"
    lists_in_place = ("_window", "_frames", "_terms", "_gated", "_eras")
    layout = None                        # no motion states
    noise = None                         # the noise groups' sigmas are its own (``sigmas``)

    def __init__(self, factor: DeviceFactor, setup: DeviceSetup, cfg: FilterConfig):
        self.setup, self.cfg = setup, cfg
        self.factor = factor
        self.params = self.factor.params
        self.names = self.params.names
        self.prior_std = self.params.prior_std(cfg, pose_length=setup.robot.reach())
        self.identify_after = cfg.identification_frames(None, self.params.size, setup.meas_dim)
        self._groups = sorted(set(self.factor.groups))
        rows = np.array(self.factor.groups)
        #: each noise group's rows of a frame's residual
        self._rows = {g: rows == g for g in self._groups}
        self.unknown = tuple(g for g in self._groups if getattr(setup, g) is None)
        self.sigmas = start_sigmas(setup)
        self.gate = threshold(setup.meas_dim, cfg.gate_probability)
        self.meas_dim = setup.meas_dim
        self.identifiability = None
        self.active = np.arange(self.params.size)
        self.e = np.zeros(self.params.size)
        self.x = self.P = None
        self.info = None                 # group -> (Lambda, b, c, rows)
        self._window: list[Measurement] = []     # before the first fit, or during it
        self._job: FitJob | None = None          # the first fit under way
        self._frames: list[Measurement] = []     # every frame in the information
        self._terms: list[tuple] = []            # its (group, H, y) blocks
        #: per frame: None (the current arm), or per parameter -1 or the
        #: change whose value before it the frame sees (module doc)
        self._eras: list[np.ndarray | None] = []
        self._old = np.zeros(0)                  # the values before each change
        self._old_parameters = np.zeros(0, dtype=int)   # and their parameters
        self._next = 0                           # the next frame to relinearise
        self._gated: list[Measurement] = []      # frames failing the gate in a row
        # the rank test's kernel, the compiled rows, solve and change search,
        # and the numpy measurement model's kernels (one prediction and
        # Jacobian) loaded now, not in a step
        load_kernels(identifiability, device_kernels, kernels)
        self.factor.linearise(self.e, np.zeros((1, setup.robot.n)))

    # -- the calibrator's view ---------------------------------------------

    @property
    def dim(self) -> int:
        return self.active.size

    @property
    def state_names(self) -> tuple:
        return tuple(self.names[i] for i in self.active)

    def link_errors(self) -> np.ndarray:
        return self.e

    @property
    def window(self) -> tuple[Measurement, ...]:
        """The frames buffered for the first fit, and those that arrived
        while it runs (empty once it has ended)."""
        return (self._job.frames if self._job else ()) + tuple(self._window)

    def link_slots(self):
        return self.active, np.arange(self.active.size)

    def link_covariance(self, indices) -> np.ndarray:
        pos = [int(np.flatnonzero(self.active == i)[0]) for i in indices]
        return self.P[np.ix_(pos, pos)].copy()

    def motion_point(self):
        """None: a device log has no motion states."""
        return None

    def deferred_motion_point(self, errors):
        return None

    def not_estimated(self):
        """Nothing: every identifiable parameter is estimated from the first fit on."""
        return np.arange(0), np.zeros(0)

    # -- steps -----------------------------------------------------------------

    def step(self, frame: Measurement) -> StepResult:
        if self.x is not None:
            return self._update(frame)
        self._window = self._window + [frame]
        if self._job is None:
            if len(self._window) < self.identify_after:
                return StepResult()
            self._job, self._window = FitJob(tuple(self._window)), []
        return self._fit_step()

    def _fit_options(self, start) -> dict:
        """The fit's options (:func:`.fit.fit_pieces`) from ``start`` (None:
        the nominal arm) at the sigmas now."""
        return {"prior_std": self.prior_std, "threshold_rank": self.cfg.identifiability_threshold,
                "gate_probability": self.cfg.gate_probability, "sigmas": self.sigmas,
                "start": start}

    def _fit_step(self) -> StepResult:
        """This step's share of the first fit (``DEVICE_STEP_UNITS``); once it
        has ended and the step has ``DEVICE_START_UNITS`` left, the filter's
        start (:meth:`_start`)."""
        job, spent = self._job, 0
        if job.fit is None:
            frames = job.frames
            job, spent = _advanced(
                job, lambda: fit_pieces(self.setup, frames, **self._fit_options(None)),
                DEVICE_STEP_UNITS)
        self._job = job
        if job.fit is None or spent + DEVICE_START_UNITS > DEVICE_STEP_UNITS:
            return StepResult(deferred=True)
        return self._start()

    def _start(self) -> StepResult:
        """The information of the ended fit's inliers and of the frames that
        arrived meanwhile within the gate at its estimate; the fit's
        outliers and the frames beyond the gate are late rejected."""
        job, waited = self._job, self._window
        self._job, self._window = None, []
        kept = self._adopt(job.fit, job.frames)
        within = self._within_gate(waited, job.fit.covariance)
        frames = kept + [f for f, ok in zip(waited, within) if ok]
        self._rebuild(frames, [None] * len(frames))
        self.stage = "estimating"
        return StepResult.of(None, 0, len(job.frames) + len(waited) - len(frames))

    def _within_gate(self, frames, P) -> list[bool]:
        """Whether each of ``frames`` passes the innovation gate at the
        estimate with covariance ``P`` (the test of :meth:`_update`)."""
        if not frames:
            return []
        r, H = self._linearise(frames)
        k = self.active.size
        return [self._nis(f, rk, Hk[:, :k], P) <= self.gate for f, rk, Hk in zip(frames, r, H)]

    def _nis(self, f: Measurement, r, H, P) -> float:
        """The normalised innovation squared of frame ``f``: its residual
        ``r`` and Jacobian ``H`` over the active parameters, their
        covariance ``P``, and the frame's noise (its ``cov``, or the sigmas)."""
        R = np.diag(self.factor.sigmas(self.sigmas) ** 2) if f.cov is None else f.cov
        S = H @ P @ H.T + R
        return float(r @ np.linalg.solve(S, r))

    def _adopt(self, fit: DeviceFit, frames) -> list:
        """The fit's gauge, sigmas and estimate; returns its inliers among ``frames``."""
        self.identifiability, self.active, self.sigmas = fit.identifiability, fit.active, \
            fit.sigmas
        self.e = fit.errors
        self._old, self._old_parameters = np.zeros(0), np.zeros(0, dtype=int)
        return [f for f, ok in zip(frames, fit.inliers) if ok]

    def _refit(self, frames, start) -> np.ndarray:
        """Fit ``frames`` together from ``start`` in this step and rebuild the
        information from the fit's inliers; returns the inlier mask over
        ``frames``."""
        fit = fit_device(self.setup, frames, **self._fit_options(start))
        kept = self._adopt(fit, frames)
        self._rebuild(kept, [None] * len(kept))
        return fit.inliers

    def _update(self, f: Measurement) -> StepResult:
        (r,), (H,) = self._linearise([f])
        # a new frame sees the current arm: its Jacobian over the active parameters
        nis = self._nis(f, r, H[:, :self.active.size], self.P)
        if not math.isfinite(nis):
            return StepResult(reason="non_finite")
        terms = self._terms_of(f, r, H)
        test = self._change_test(terms)
        if test is not None and (test[0].separated or len(self._gated) + 1 >= WINDOW):
            return self._changed(f, *test)
        if nis > self.gate:
            return self._gate_failed(f, suspect=test is not None)
        self._gated = []
        self._frames.append(f)
        self._eras.append(None)
        self._terms.append(terms)
        self._relinearise(added=self._terms[-1:])
        self._solve()
        return StepResult(nis=nis, dof=r.size)

    def _gate_failed(self, f: Measurement, suspect: bool = False) -> StepResult:
        """A frame the gate rejects: held; the ``LOCKOUT``-th in a row makes
        the estimator refit all frames (module doc), unless the change test
        has raised an alarm (``suspect``) that more frames may explain."""
        gated = self._gated + [f]
        if len(gated) < (WINDOW if suspect else LOCKOUT):
            self._gated = gated
            return StepResult(reason="outlier_frame", held=True)
        used = len(self._frames)
        inliers = self._refit(self._frames + gated, self.e)
        self._gated = []
        return StepResult(reason=None if inliers[-1] else "outlier_frame", held=True,
                          late_rejected=int((~inliers[:used]).sum()),
                          late_accepted=int(inliers[used:-1].sum()))

    # -- checkpoint -------------------------------------------------------

    def state(self) -> dict:
        """Everything ``step`` depends on: arrays and plain values (no objects)."""
        ident = self.identifiability

        def frames(fs):
            return [[f.t, f.q, f.z, f.cov] for f in fs]

        return {
            "stage": self.stage, "e": self.e, "x": self.x, "P": self.P,
            "active": self.active, "sigmas": dict(self.sigmas),
            "info": None if self.info is None else {g: list(v) for g, v in self.info.items()},
            "window": frames(self._window), "frames": frames(self._frames),
            "job": None if self._job is None else [frames(self._job.frames), self._job.done],
            "gated": frames(self._gated), "next": self._next, "eras": list(self._eras),
            "old": self._old, "old_parameters": self._old_parameters,
            "terms": [[list(t) for t in terms] for terms in self._terms],
            "identifiability": None if ident is None else ident.plain(),
        }

    def load_state(self, st: dict) -> None:
        """Inverse of :meth:`state` on a filter built from the same setup and config."""
        self.stage, self.e, self.x, self.P = st["stage"], st["e"], st["x"], st["P"]
        self.active, self.sigmas = st["active"], dict(st["sigmas"])
        self.info = None if st["info"] is None else {g: tuple(v) for g, v in st["info"].items()}
        self._window, self._frames, self._gated = (
            [Measurement(*f) for f in st[k]] for k in ("window", "frames", "gated"))
        self._terms = [tuple(tuple(t) for t in terms) for terms in st["terms"]]
        self._next = st["next"]
        job = st["job"]
        self._job = None if job is None else \
            FitJob(tuple(Measurement(*f) for f in job[0]), job[1])
        self._eras = list(st["eras"])
        self._old, self._old_parameters = st["old"], st["old_parameters"]
        i = st["identifiability"]
        self.identifiability = None if i is None else Identifiability.from_plain(i)
