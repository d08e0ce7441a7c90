"""The early window's MAP fit, spread over steps (docs/model.md section 10,
"Initialisation"): a bounded amount of work per frame, at frames fixed by
the data alone.

The fit is Gauss-Newton over the window's frames: the motion state at a
reference time ``t`` (attitude as a left error around ``R``) and the
estimated link errors, with the priors of
:meth:`..full.filter.FullInformationFilter._fit_priors`. A pass relinearises
every frame of the window at the current iterate (one compiled kinematics
pass and one propagation per frame,
:meth:`..full.workspace.FrameWorkspace.innovation`) and sums the normal
equations; a step linearises at most ``budget`` frames
(``[filter] step_budget``), so a pass over a long window takes several
steps. The window grows while a pass runs: the frames that arrive join the
pass, so a pass that completes covers every frame up to the current one and
its solution is the state now (propagated from ``t``, its covariance with
it). A pass whose cost, over the frames the previous pass saw, is higher
than that pass's is retried a quarter of the step closer (backtracking);
the fit ends when its step is below ``STEP_SIGMAS`` of its 1-sigma in
every column (the step is applied) or after ``MAX_PASSES`` passes.

The fit whitens by the filter's noise model when it begins (``sigma``).
With an estimated noise (``"auto"``) the ended fit estimates it from its
own residuals (:func:`.variance.fit_component`); one that moved by more
than ``SIGMA_TOL`` goes on for one more pass at the new value (at most
``SIGMA_PASSES`` times), so that its screening and its covariance are
those of the noise it estimates.

The ended fit is screened (:func:`..frame_check.screen_verdict`); a frame
it deletes leaves the pass, and the fit goes on from its solution without
it. A fit is a value: :meth:`WindowFit.advance` returns a new one, so the
calibrator's undo of a rejected step also undoes its work
(:mod:`onlinecal.estimators.contract`), and :meth:`WindowFit.state` is a
checkpoint's record of it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ...model.dynamics import MotionPoint
from ...numerics.rotations import exp_so3, log_so3
from ...numerics.spd import scaled_inverse
from ..batch import gauge
from ..frame_check import screen_verdict
from ..identifiability import Identifiability
from .variance import fit_component, sigma_of

__all__ = ["MAX_PASSES", "SIGMA_PASSES", "SIGMA_TOL", "STEP_SIGMAS", "WindowFit"]

#: a fit ends when its step is below this many of its 1-sigmas in every column
STEP_SIGMAS = 0.5
#: passes after which a fit ends whatever its last step
MAX_PASSES = 12
#: a failed pass retries this fraction of its step, at most ``BACKTRACKS`` times in a row
SHRINK, BACKTRACKS = 0.25, 4
#: an estimated noise that moves by more than this fraction refits at the
#: new value, at most ``SIGMA_PASSES`` times per fit (its sampling spread
#: over a window of m coordinates is ``1 / sqrt(2 m)``: 8% at 80)
SIGMA_TOL, SIGMA_PASSES = 0.02, 3


@dataclass(frozen=True, eq=False)
class WindowFit:
    """One MAP fit of the early window in progress (module doc).

    ``t``/``R0``/``x0``/``e0``: the start (the prior's reference);
    ``cols``/``prior``/``offset``: the fitted columns (motion, then
    ``layout.dim + `` link index), their prior 1-sigma and the prior
    centre's offset from the start; ``R``/``x``/``e``: the iterate this
    pass linearises at; ``rank``: the pass runs the rank test at its end
    (over every parameter); ``screen``: the ended fit is screened;
    ``ident``: the rank test's outcome, the filter's gauge once the fit
    ends (None: the fit keeps the gauge); ``excluded``: times of window
    frames the screening deleted; ``deleted``: how many; ``passes``,
    ``backtracks``; ``accepted``: the last accepted iterate ``(R, x, e,
    step, frames, cost)`` (None before one); ``done``: window frames this
    pass has linearised; ``A``/``g``/``res``/``jac``/``costs``: its normal
    equations, and per frame its whitened residual, Jacobian and sum of
    squares; ``sigma``: the image noise it whitens by, ``sigma_passes``
    the passes its estimate restarted (module doc)."""

    t: float
    R0: np.ndarray
    x0: np.ndarray
    e0: np.ndarray
    cols: np.ndarray
    prior: np.ndarray
    offset: np.ndarray
    R: np.ndarray
    x: np.ndarray
    e: np.ndarray
    rank: bool
    screen: bool
    ident: Identifiability | None = None
    excluded: tuple = ()
    deleted: int = 0
    passes: int = 0
    backtracks: int = 0
    accepted: tuple | None = None
    end: int | None = None
    done: int = 0
    A: np.ndarray | None = None
    g: np.ndarray | None = None
    res: tuple = ()
    jac: tuple = ()
    costs: tuple = ()
    sigma: float = 1.0
    sigma_passes: int = 0

    @classmethod
    def begin(cls, filt, ref: MotionPoint, e0, active, rank: bool,
              screen: bool = True) -> WindowFit:
        """A fit of ``filt``'s window started at ``(ref, e0)`` over the
        parameters ``active`` (:meth:`..full.filter.FullInformationFilter._fit_priors`)."""
        cols, prior, offset = filt._fit_priors(ref, e0, active)
        return cls(ref.t, ref.R, ref.x, e0, cols, prior, offset, ref.R, ref.x, e0, rank, screen,
                   end=len(filt._window), sigma=filt.noise.sigma)

    # -- one step's work -----------------------------------------------------

    def advance(self, filt, window, budget: int):
        """``(fit, outcome)`` after at most ``budget`` frames of work: the
        fit going on (outcome None), or None and the outcome: ``(kept,
        point, errors, cov, active, ident, variance)`` (the window without
        the frames the screening deleted, the solution now, its covariance
        over ``cols``, the parameters in them, the rank test's outcome, None
        without one, and, with an estimated noise, the sums of its estimate
        (``.variance``; else None)) or ``None`` when the screening cannot
        tell which frame is bad."""
        job = self
        while True:
            end = len(window) if job.end is None else job.end
            pending = [k for k in range(job.done, end) if window[k].t not in job.excluded]
            take = pending[:budget]
            budget -= len(take)
            complete = len(take) == len(pending)
            job = job._linearise(filt, window, take, end if complete else take[-1] + 1)
            if not complete:
                return job, None
            job, outcome = job._end_pass(filt, window)
            if job is None or budget <= 0:
                return job, outcome

    def _linearise(self, filt, window, frames, done: int) -> WindowFit:
        """This pass with ``frames`` (window indices) added."""
        if not frames and done == self.done:
            return self
        m = filt.layout.dim
        links = self.cols[m:] - m
        A = np.zeros((self.cols.size,) * 2) if self.A is None else self.A
        g = np.zeros(self.cols.size) if self.g is None else self.g
        res, jac, costs = list(self.res), list(self.jac), list(self.costs)
        for k in frames:
            r, J = _frame_rows(filt, self.R, self.x, self.t, self.e, window[k], links,
                               self.sigma)
            A, g = A + J.T @ J, g + J.T @ r
            res.append(r)
            jac.append(J)
            costs.append(float(r @ r))
        return dataclasses.replace(self, A=A, g=g, res=tuple(res), jac=tuple(jac),
                                   costs=tuple(costs), done=done)

    def _deviation(self) -> np.ndarray:
        """The iterate's deviation from the start over ``cols``."""
        m = self.x0.size
        full = np.concatenate([self.x - self.x0, self.e - self.e0])
        full[:3] = log_so3(self.R @ self.R0.T)
        return full[np.concatenate([np.arange(m), self.cols[m:]])]

    def _end_pass(self, filt, window):
        """A pass over every frame is summed: accept or backtrack, then the
        next pass, or the end of the fit (see :meth:`advance`)."""
        job = self._rank_tested(filt) if self.rank else self
        prior_res = (job._deviation() - job.offset) / job.prior
        cost = sum(job.costs) + float(prior_res @ prior_res)
        acc = job.accepted
        if acc is not None:
            common = sum(job.costs[:acc[4]]) + float(prior_res @ prior_res)
            worse = not np.isfinite(cost) or common > acc[5]
            if worse and job.backtracks < BACKTRACKS and job.end is not None:
                return job._retry(acc, SHRINK ** (job.backtracks + 1), job.backtracks + 1,
                                  False), None
        info = job.A + np.diag(job.prior ** -2.0)
        grad = job.g - prior_res / job.prior
        cov = scaled_inverse(info)
        step = cov @ grad
        if job.end is None:
            return job._ended(filt, window, cov, step, prior_res)
        accepted = (job.R, job.x, job.e, step, len(job.costs), cost)
        job = dataclasses.replace(job, accepted=accepted)
        final = np.max(np.abs(step) / np.sqrt(np.diag(cov))) < STEP_SIGMAS \
            or job.passes + 2 >= MAX_PASSES
        return job._retry(accepted, 1.0, 0, final), None

    def _moved(self, R, x, e, d):
        """The iterate ``(R, x, e)`` moved by ``d`` over ``cols``."""
        m = x.size
        x = x + d[:m]
        R, x[:3] = exp_so3(x[:3]) @ R, 0.0
        e = e.copy()
        e[self.cols[m:] - m] += d[m:]
        return R, x, e

    def _retry(self, acc, fraction: float, backtracks: int, final: bool) -> WindowFit:
        """A new pass at the accepted iterate moved by ``fraction`` of its
        step, over the fit's frames (``final``: over every frame up to the
        current one)."""
        R, x, e = self._moved(*acc[:3], fraction * acc[3])
        return dataclasses.replace(self, R=R, x=x, e=e, passes=self.passes + 1,
                                   backtracks=backtracks, end=None if final else self.end,
                                   done=0, A=None, g=None, res=(), jac=(),
                                   costs=())

    def _rank_tested(self, filt) -> WindowFit:
        """The first pass's rank test (every parameter, at the start): the
        gauge the ended fit gives the filter, and this pass reduced to the
        identifiable columns."""
        m, f = filt.layout.dim, filt
        # on the triangular factor of the stacked Jacobian: J = Q R with Q
        # orthonormal, so every column's residual ratio is the same, over
        # as many rows as columns
        ident = gauge(np.linalg.qr(np.vstack(self.jac), mode="r"), f.layout, f.params,
                      f.cfg.identifiability_threshold, f.cfg.time_offset_std)
        active = np.array([i for i, n in enumerate(f.names) if ident.identifiable[n]])
        keep = np.concatenate([np.arange(m), m + active])
        return dataclasses.replace(
            self, rank=False, ident=ident, cols=self.cols[keep], prior=self.prior[keep],
            offset=self.offset[keep], A=self.A[np.ix_(keep, keep)], g=self.g[keep],
            jac=tuple(J[:, keep] for J in self.jac))

    def _ended(self, filt, window, cov, step, prior_res):
        """The ended fit, its last step applied (within ``STEP_SIGMAS`` of
        the linearisation point, where the model is linear to well below
        its 1-sigma), screened: ``(None, outcome)`` (see :meth:`advance`),
        or the fit going on without the frame the screening deletes."""
        R, x, e = self._moved(self.R, self.x, self.e, step)
        kept = [s for s in window if s.t not in self.excluded]
        variance = None
        if filt.noise.estimated:
            variance = fit_component([r - J @ step for r, J in zip(self.res, self.jac)],
                                     self.sigma, self.A, cov)
            sigma = sigma_of(variance) or self.sigma
            if abs(sigma / self.sigma - 1) > SIGMA_TOL and self.sigma_passes < SIGMA_PASSES:
                job = dataclasses.replace(self, sigma=sigma, sigma_passes=self.sigma_passes + 1,
                                          accepted=None)
                return job._retry((R, x, e, np.zeros(self.cols.size)), 0.0, 0, True), None
        verdict = "explained"
        if self.screen:
            residuals = np.concatenate([r - J @ step for r, J in zip(self.res, self.jac)]
                                       + [prior_res + step / self.prior])
            verdict = screen_verdict([r.size for r in self.res], residuals,
                                     np.vstack(self.jac), cov, filt.cfg.gate_probability,
                                     self.deleted)
        if verdict is None:
            return None, None
        if verdict != "explained":
            job = dataclasses.replace(self, excluded=self.excluded + (kept[verdict].t,),
                                      deleted=self.deleted + 1, accepted=None, passes=0,
                                      end=len(window))
            return job._retry((R, x, e, np.zeros(self.cols.size)), 0.0, 0, False), None
        L, now = filt.layout, window[-1].t
        R, x, F = L.propagate(R, x, self.t, now - self.t)
        T = np.eye(self.cols.size)
        T[:L.dim, :L.dim] = F
        return None, (kept, MotionPoint(now, R, x), e, T @ cov @ T.T, self.cols[L.dim:] - L.dim,
                      self.ident, variance)

    # -- checkpoint ---------------------------------------------------------

    def state(self) -> dict:
        """The fit as plain values and arrays (:meth:`from_state`)."""
        st = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        st["excluded"] = list(self.excluded)
        st["ident"] = None if self.ident is None else self.ident.plain()
        st["accepted"] = None if self.accepted is None else list(self.accepted)
        for k in ("res", "jac", "costs"):
            st[k] = list(st[k])
        return st

    @classmethod
    def from_state(cls, st: dict) -> WindowFit:
        st = dict(st)
        for k in ("excluded", "res", "jac", "costs"):
            st[k] = tuple(st[k])
        if st["accepted"] is not None:
            st["accepted"] = tuple(st["accepted"])
        if st["ident"] is not None:
            st["ident"] = Identifiability.from_plain(st["ident"])
        return cls(**st)


def _frame_rows(filt, R, x, t: float, errors, s, links, sigma: float):
    """Whitened residual ``(z - uv) / sigma`` of a frame's coordinates and its
    Jacobian over the motion at ``t`` and the link errors ``links``."""
    L = filt.layout
    Rk, xk, F = L.propagate(R, x, t, s.t - t)
    images = (s,) if filt._pixels else (s.uv_left, s.uv_right)
    y, H, _, _ = filt._workspace.innovation(Rk, xk[L.p], s.q, errors, links, *images,
                                            filt._every_point, 6, 6 + links.size)
    return y / sigma, np.concatenate([H[:, :6] @ F[:6], H[:, 6:]], axis=1) / sigma
