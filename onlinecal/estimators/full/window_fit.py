"""The early window's MAP fit, spread over steps (docs/model.md section 10,
"Initialisation"): a bounded amount of work per frame, at frames fixed by
the data alone.

The fit is Gauss-Newton over the window's frames: the motion state at a
reference time ``t`` (attitude as a left error around ``R``) and the
estimated link errors, with the priors of :func:`.priors.fit_priors`. A pass relinearises
every frame of the window at the current iterate (one compiled kinematics
pass and one propagation per frame,
:meth:`onlinecal.factors.stereo_workspace.FrameWorkspace.innovation`) and sums the normal
equations. A step's work is counted in units of one frame's
relinearisation (``[filter] step_budget`` units a step, the step's own
frame's work included, :meth:`WindowFit.advance`): the rank test of the
first pass, the solve that ends a pass and the screening of an ended fit
are pieces of their own, charged what they cost in those units, so a pass
over a long window, and its end, take several steps. A pass covers the
frames the fit started with; the first fit's first pass may start before
they have all arrived, and takes each as it comes (its rank test waits for
the last). A pass whose cost, over the frames the previous pass saw, is
higher than that pass's is retried a quarter of the step closer
(backtracking). Once a pass's step is below ``STEP_SIGMAS`` of its 1-sigma
in every column (or after ``MAX_PASSES`` passes) a final pass, at the
iterate moved by that step, covers every frame up to the current one: the
frames that arrive while it runs join it, and its step is applied, so its
solution is the state now (propagated from ``t``, its covariance with it).

The fit whitens by the filter's noise model when it begins (``sigma``).
With an estimated noise (``"auto"``) the ended fit estimates it from its
own residuals (:func:`.variance.fit_component`); one that moved by more
than ``SIGMA_TOL`` goes on for one more pass at the new value (at most
``SIGMA_PASSES`` times), so that its screening and its covariance are
those of the noise it estimates.

The ended fit is screened (:func:`..frame_check.verdict_of`, its
deletion drops a few frames a piece); a frame it deletes leaves the pass,
and the fit goes on from its solution without it. A refit's screening
(``together``) starts at the state, near its solution, and is iterated
trimming instead: the frames beyond their own gate that it cannot
separate one at a time go together, each deletion is taken out of the
solved pass's normal equations (the fit without them at the same
linearisation, no pass again) and the rest is screened again, until the
window is explained or more than ``TRIM_SHARE`` of it would go (then the
refit ends without a verdict). Frames waiting for a refit leave the state
only predicted, so a refit that ends without one freezes it: one frame at
a time, a window of heavy-tailed frames (tracked corners, each a little
beyond its gate) never gets there. A frame that arrives
during the screening joins the solution, and the screening with what it
would add to the fit's sum of squares, its prediction residual against
the solved fit (:func:`..frame_check.deletion_drops` of a frame not in
the fit: to first order its deletion drop): the screening never starts
again for the frames that keep arriving.

A fit is a value: :meth:`WindowFit.advance` returns a new one, so the
calibrator's undo of a rejected step also undoes its work
(:mod:`onlinecal.estimators.contract`), and :func:`fit_record` is a
checkpoint's record of it. What it reads of its filter is a
:class:`FitModel`, constant over the run.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ...factors.stereo_workspace import whitened
from ...model.config import FilterConfig
from ...model.dynamics import MotionLayout, MotionPoint
from ...model.parameters import ParameterSet
from ...numerics import spd
from ...numerics.kernel_cache import load_kernels, loads_kernels
from ...numerics.rotations import exp_so3, log_so3
from ...numerics.spd import scaled_inverse
from ..batch import gauge
from ..contract import evolved
from ..frame_check import deletion_drops, verdict_of
from ..identifiability import Identifiability, fold_rows
from ..work_units import (
    DROPS_UNITS,
    JOINED_UNITS,
    RANK_FRAME_UNITS,
    RANK_UNITS,
    SOLVE_UNITS,
    VERDICT_UNITS,
)
from .variance import fit_component, sigma_of

__all__ = ["MAX_PASSES", "SCREEN_FRAMES", "SIGMA_PASSES", "SIGMA_TOL", "STEP_SIGMAS",
           "FitModel", "WindowFit", "fit_from_record", "fit_record"]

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
#: frames whose deletion diagnostics are one piece of the screening
SCREEN_FRAMES = 8
#: a refit's screening deletes at most this share of its window (the
#: coverage of three quarters a least-trimmed-squares fit keeps): a window
#: with more frames beyond their own gates has no majority to screen by,
#: and the refit ends without a verdict
TRIM_SHARE = 0.25


class FitModel(NamedTuple):
    """What a window fit reads of its filter, built once: the motion
    ``layout``, the estimated ``params``, the ``[filter]`` config, the
    factor's ``workspace`` (its ``fit_rows``), the mask of every object
    point, and whether the image noise is estimated."""

    layout: MotionLayout
    params: ParameterSet
    cfg: FilterConfig
    workspace: object
    every_point: np.ndarray
    estimated: bool


@dataclass(frozen=True, eq=False)
class WindowFit:
    """One MAP fit of the early window in progress (module doc).

    ``t``/``R0``/``x0``/``e0``: the start (the prior's reference);
    ``cols``/``prior``/``offset``: the fitted columns (motion, then ``layout.dim + `` link
    index), their prior 1-sigma and the prior centre's offset from the start;
    ``R``/``x``/``e``: the iterate this pass linearises at; ``rank``: the pass runs the rank
    test at its end (over every parameter); ``screen``: the ended fit is screened;
    ``ident``: the rank test's outcome, the filter's gauge once the fit ends (None: the fit
    keeps the gauge); ``excluded``: times of window frames the screening deleted;
    ``deleted``: how many, by a first fit (a refit trims by ``excluded``); ``passes``,
    ``backtracks``; ``accepted``: the last accepted iterate ``(R, x, e, step, frames,
    cost)`` (None before one); ``done``: window frames this pass has linearised;
    ``A``/``g``/``res``/``jac``/``costs``: its normal equations, and per frame its whitened
    residual, Jacobian and sum of squares; ``solved``: the final
    pass solved, ``(cov, step, prior_res, frames)``, its screening of those ``frames`` under
    way; ``drops``/``sumsq``: the screening's deletion drops so far and their frames' sum of
    squares; ``joined``: the drops of the frames that joined the pass after it was solved;
    ``waited``: the last step stopped at work beyond its budget (the next does that work
    whatever the budget); ``sigma``: the image noise it whitens by, ``sigma_passes`` the
    passes its estimate restarted (module doc); ``tri``: the triangular factor of the rank
    test's pass's stacked Jacobian so far (None in other passes); ``capped``: the final pass
    follows ``MAX_PASSES`` passes, not a step below ``STEP_SIGMAS``; ``together``: a
    refit's, its screening trims (module doc, :func:`_trimmed`)."""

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
    solved: tuple | None = None
    drops: tuple = ()
    sumsq: float = 0.0
    joined: tuple = ()
    waited: bool = False
    sigma: float = 1.0
    sigma_passes: int = 0
    tri: np.ndarray | None = None
    capped: bool = False
    together: bool = False

    @classmethod
    def begin(cls, ref: MotionPoint, e0, priors, sigma: float, rank: bool, screen: bool,
              end: int) -> WindowFit:
        """A fit started at ``(ref, e0)`` with the ``priors`` ``(cols, prior,
        offset)`` (:func:`.priors.fit_priors`), whitened by the image noise
        ``sigma``, its first pass over the window's first ``end`` frames
        (more than the window holds: the pass waits for the frames still
        to come)."""
        cols, prior, offset = priors
        return cls(ref.t, ref.R, ref.x, e0, cols, prior, offset, ref.R, ref.x, e0, rank, screen,
                   end=end, sigma=sigma)

    # -- one step's work -----------------------------------------------------

    def advance(self, model: FitModel, window, budget: int, spent: int = 0):
        """``(fit, outcome)`` after this step's share of the work: the fit
        going on (outcome None), or None and the outcome: ``(kept, point,
        errors, cov, active, ident, variance, capped)`` (the window without
        the frames the screening deleted, the solution now, its covariance
        over ``cols``, the parameters in them, the rank test's outcome, None
        without one, with an estimated noise the sums of its estimate
        (``.variance``; else None), and whether its passes ran out before
        its step converged) or ``None`` when the screening cannot tell
        which frame is bad.

        The step has ``budget`` units, ``spent`` of them on its own frame
        already. Frames are linearised while units are left; each other
        piece (:meth:`_piece`) starts only if its units fit in what is
        left. When the last step stopped at work that did not fit, this
        step does that work (one frame, or the piece, after the frames that
        arrived since) whatever the budget: every fit progresses, and no
        step does more than its budget or its own work, its new frames and
        one piece."""
        job, forced = self, self.waited
        while True:
            end = len(window) if job.end is None else min(job.end, len(window))
            pending = [k for k in range(job.done, end) if window[k].t not in job.excluded]
            if not pending and job.end is not None and end < job.end:
                return evolved(job, waited=False), None      # its pass waits for frames
            if pending:
                per = JOINED_UNITS if job.solved is not None and job.screen else \
                    RANK_FRAME_UNITS if job.rank else 1
                room = (budget - spent) // per
                if room <= 0:
                    if not forced:
                        return evolved(job, waited=True), None
                    room, forced = 1, False
                take = pending[:room]
                complete = len(take) == len(pending)
                job = job._linearise(model, window, take, end if complete else take[-1] + 1)
                spent += per * len(take)
                if not complete:
                    return evolved(job, waited=False), None
                continue
            units, piece = job._piece(model, window)
            if spent + units > budget and not forced:
                return evolved(job, waited=True), None
            job, outcome = piece()
            spent, forced = spent + units, False
            if job is None:
                return None, outcome

    def _piece(self, model: FitModel, window):
        """``(units, run)``: the fit's next piece once its pass has every
        frame, ``run()`` giving ``(fit, outcome)`` as :meth:`advance`: the
        rank test of the first pass, the pass's solve (:meth:`_end_pass`),
        then, for the final pass, its screening: the deletion drops of
        ``SCREEN_FRAMES`` frames a piece (:meth:`_with_drops`) and the
        verdict (:meth:`_ended`; with a solve again when frames joined
        meanwhile)."""
        if self.rank:
            return RANK_UNITS, lambda: (self._rank_tested(model), None)
        if self.solved is None:
            return SOLVE_UNITS, lambda: self._end_pass(model, window)
        if len(self.drops) < self.solved[3]:
            return DROPS_UNITS, lambda: (self._with_drops(), None)
        units = VERDICT_UNITS + (SOLVE_UNITS if len(self.res) > self.solved[3] else 0)
        return units, lambda: self._ended(model, window)

    def _linearise(self, model: FitModel, window, frames, done: int) -> WindowFit:
        """This pass with ``frames`` (window indices) added."""
        if not frames and done == self.done:
            return self
        m = model.layout.dim
        links = self.cols[m:] - m
        # fresh arrays, summed into in place (this fit's, never an earlier one's)
        A = np.zeros((self.cols.size,) * 2) if self.A is None else self.A.copy()
        g = np.zeros(self.cols.size) if self.g is None else self.g.copy()
        res, jac, costs = list(self.res), list(self.jac), list(self.costs)
        joined, tri = list(self.joined), self.tri
        point = MotionPoint(self.t, self.R, self.x)
        for k in frames:
            # a frame's whitened residual and Jacobian over the motion at t
            # and the links, their normal equations added to A, g
            r, J = model.workspace.fit_rows(model.layout, point, window[k], self.e, links,
                                            model.every_point, self.sigma, (A, g))
            res.append(r)
            jac.append(J)
            costs.append(float(r @ r))
            if self.rank:
                tri = fold_rows(np.zeros((J.shape[1],) * 2) if tri is None else tri, J.copy())
            if self.solved is not None and self.screen:
                cov, step = self.solved[:2]
                joined.append(float(deletion_drops(r - J @ step, J, cov, [r.size],
                                                   fitted=False)[0]))
        return evolved(self, A=A, g=g, res=tuple(res), jac=tuple(jac),
                       costs=tuple(costs), done=done, joined=tuple(joined), tri=tri)

    def _deviation(self) -> np.ndarray:
        """The iterate's deviation from the start over ``cols``."""
        m = self.x0.size
        full = np.concatenate([self.x - self.x0, self.e - self.e0])
        full[:3] = log_so3(self.R @ self.R0.T)
        return full[np.concatenate([np.arange(m), self.cols[m:]])]

    def _end_pass(self, model: FitModel, window):
        """A pass over every frame is summed (its rank test done): accept or
        backtrack, then the next pass; the final pass is solved, its
        screening the next pieces (unless the fit is not screened: then it
        ends here, see :meth:`advance`)."""
        job = self
        prior_res = job._prior_residual()
        cost = sum(job.costs) + float(prior_res @ prior_res)
        acc = job.accepted
        if acc is not None:
            common = sum(job.costs[:acc[4]]) + float(prior_res @ prior_res)
            worse = not np.isfinite(cost) or common > acc[5]
            if worse and job.backtracks < BACKTRACKS and job.end is not None:
                return job._retry(acc, SHRINK ** (job.backtracks + 1), job.backtracks + 1,
                                  False), None
        cov, step = job._solution(prior_res)
        if job.end is None:
            job = evolved(job, solved=(cov, step, prior_res, len(job.res)))
            return job._ended(model, window) if not job.screen else (job, None)
        accepted = (job.R, job.x, job.e, step, len(job.costs), cost)
        converged = np.max(np.abs(step) / np.sqrt(np.diag(cov))) < STEP_SIGMAS
        capped = not converged and job.passes + 2 >= MAX_PASSES
        job = evolved(job, accepted=accepted, capped=capped)
        return job._retry(accepted, 1.0, 0, converged or capped), None

    def _prior_residual(self) -> np.ndarray:
        """The whitened prior rows at the iterate."""
        return (self._deviation() - self.offset) / self.prior

    def _solution(self, prior_res):
        """``(cov, step)``: the Gauss-Newton step of this pass's normal
        equations with the prior, and its covariance."""
        info = self.A + np.diag(self.prior ** -2.0)
        grad = self.g - prior_res / self.prior
        cov = scaled_inverse(info)
        return cov, cov @ grad

    def _with_drops(self) -> WindowFit:
        """The screening's next ``SCREEN_FRAMES`` frames: their residuals
        after the solved step, sum of squares and deletion drops
        (:func:`..frame_check.deletion_drops`)."""
        cov, step, _, n = self.solved
        lo = len(self.drops)
        frames = range(lo, min(n, lo + SCREEN_FRAMES))
        res = [self.res[k] - self.jac[k] @ step for k in frames]
        drops = deletion_drops(np.concatenate(res), np.vstack([self.jac[k] for k in frames]),
                               cov, [r.size for r in res])
        return evolved(self, drops=self.drops + tuple(drops.tolist()),
                       sumsq=self.sumsq + sum(float(r @ r) for r in res))

    def _retry(self, acc, fraction: float, backtracks: int, final: bool) -> WindowFit:
        """A new pass at the accepted iterate moved by ``fraction`` of its
        step, over the fit's frames (``final``: over every frame up to the
        current one)."""
        R, x, e = _moved(self.cols, *acc[:3], fraction * acc[3])
        return evolved(self, R=R, x=x, e=e, passes=self.passes + 1,
                       backtracks=backtracks, end=None if final else self.end,
                       done=0, A=None, g=None, res=(), jac=(),
                       costs=(), solved=None, drops=(), sumsq=0.0, joined=())

    def _rank_tested(self, model: FitModel) -> WindowFit:
        """The first pass's rank test (every parameter, at the start): the
        gauge the ended fit gives the filter, and this pass reduced to the
        columns it estimates (``Identifiability.estimated``: the weak ones
        stay, held by their priors)."""
        m, f = model.layout.dim, model
        # on the triangular factor of the stacked Jacobian, folded in a
        # frame at a time (J = Q R with Q orthonormal, so every column's
        # residual ratio is the same, over as many rows as columns)
        ident = gauge(self.tri, f.layout, f.params, f.cfg.identifiability_threshold,
                      f.cfg.time_offset_std)
        kept = set(ident.estimated)
        active = np.array([i for i, n in enumerate(f.params.names) if n in kept])
        keep = np.concatenate([np.arange(m), m + active])
        return evolved(
            self, rank=False, ident=ident, tri=None, cols=self.cols[keep], prior=self.prior[keep],
            offset=self.offset[keep], A=self.A[np.ix_(keep, keep)], g=self.g[keep],
            jac=tuple(J[:, keep] for J in self.jac))

    def _ended(self, model: FitModel, window):
        """The ended fit, its last step applied (within ``STEP_SIGMAS`` of
        the linearisation point, where the model is linear to well below
        its 1-sigma), screened (the verdict of its drops,
        :func:`..frame_check.verdict_of`): ``(None, outcome)`` (see
        :meth:`advance`), or the fit going on without the frame the
        screening deletes. Frames that joined during the screening are in
        the solution: the normal equations solved again with them."""
        cov, step, prior_res, n = self.solved
        R, x, e = _moved(self.cols, self.R, self.x, self.e, step)
        kept = [s for s in window if s.t not in self.excluded]
        verdict = "explained"
        if self.screen:
            prior_rows = prior_res + step / self.prior
            verdict = verdict_of([r.size for r in self.res],
                                 self.sumsq + sum(self.joined) + float(prior_rows @ prior_rows),
                                 self.drops + self.joined, model.cfg.gate_probability,
                                 self.deleted, self.together)
        if verdict is None:
            return None, None
        if self.together and verdict != "explained":
            return _trimmed(self, verdict, kept), None
        if verdict != "explained":
            job = evolved(self, excluded=self.excluded + (kept[verdict].t,),
                          deleted=self.deleted + 1, accepted=None, passes=0,
                          end=len(window))
            return job._retry((R, x, e, np.zeros(self.cols.size)), 0.0, 0, False), None
        if len(self.res) > n:
            cov, step = self._solution(prior_res)
            R, x, e = _moved(self.cols, self.R, self.x, self.e, step)
        variance = None
        if model.estimated:
            variance = fit_component([r - J @ step for r, J in zip(self.res, self.jac)],
                                     self.sigma, self.A, cov)
            sigma = sigma_of(variance) or self.sigma
            if abs(sigma / self.sigma - 1) > SIGMA_TOL and self.sigma_passes < SIGMA_PASSES:
                job = evolved(self, sigma=sigma, sigma_passes=self.sigma_passes + 1,
                              accepted=None)
                return job._retry((R, x, e, np.zeros(self.cols.size)), 0.0, 0, True), None
        L, now = model.layout, window[-1].t
        R, x, F = L.propagate(R, x, self.t, now - self.t)
        T = np.eye(self.cols.size)
        T[:L.dim, :L.dim] = F
        return None, (kept, MotionPoint(now, R, x), e, T @ cov @ T.T, self.cols[L.dim:] - L.dim,
                      self.ident, variance, self.capped)


def fit_record(fit: WindowFit) -> dict:
    """A fit as plain values and arrays (:func:`fit_from_record`)."""
    st = {f.name: getattr(fit, f.name) for f in dataclasses.fields(fit)}
    st["ident"] = None if fit.ident is None else fit.ident.plain()
    for k in ("excluded", "res", "jac", "costs", "drops", "joined", "accepted", "solved"):
        st[k] = None if st[k] is None else list(st[k])
    return st


def fit_from_record(st: dict) -> WindowFit:
    """The fit :func:`fit_record` recorded."""
    st = dict(st)
    for k in ("excluded", "res", "jac", "costs", "drops", "joined", "accepted", "solved"):
        if st.get(k) is not None:
            st[k] = tuple(st[k])
    if st.get("ident") is not None:
        st["ident"] = Identifiability.from_plain(st["ident"])
    return WindowFit(**st)


def _trimmed(fit: WindowFit, verdict, kept) -> WindowFit | None:
    """``fit``'s final pass without the frames its screening's ``verdict``
    deletes (an index among its frames ``kept``, or a tuple of them): their
    rows taken out of its normal equations (for the model linearised at the
    iterate, the fit without them, without a pass again), to be solved and
    screened again; None (no verdict) once more than ``TRIM_SHARE`` of the
    window would be gone."""
    gone = verdict if isinstance(verdict, tuple) else (verdict,)
    if len(fit.excluded) + len(gone) > TRIM_SHARE * (len(kept) + len(fit.excluded)):
        return None
    A, g = fit.A.copy(), fit.g.copy()
    for k in gone:
        A -= fit.jac[k].T @ fit.jac[k]
        g -= fit.jac[k].T @ fit.res[k]
    left = [k for k in range(len(fit.res)) if k not in gone]
    return evolved(fit, excluded=fit.excluded + tuple(kept[k].t for k in gone),
                   A=A, g=g, res=tuple(fit.res[k] for k in left),
                   jac=tuple(fit.jac[k] for k in left), costs=tuple(fit.costs[k] for k in left),
                   solved=None, drops=(), sumsq=0.0, joined=())


def _moved(cols, R, x, e, d):
    """The iterate ``(R, x, e)`` moved by ``d`` over ``cols``."""
    m = x.size
    x = x + d[:m]
    R, x[:3] = exp_so3(x[:3]) @ R, 0.0
    e = e.copy()
    e[cols[m:] - m] += d[m:]
    return R, x, e


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels here now, not in the
    step of the first fit: the rows of a pixel frame, the screening's, the
    rotation logarithms and exponentials of the fit and its start (one
    vector and a batch each), its solve."""
    whitened(np.zeros(4), np.zeros((4, 7)), np.zeros((6, 9)), 1.0, np.zeros((10, 10)),
             np.zeros(10))
    deletion_drops(np.zeros(2), np.zeros((2, 1)), np.eye(1), [2])
    log_so3(np.eye(3))
    log_so3(np.eye(3)[None])
    exp_so3(np.zeros(3))
    exp_so3(np.zeros((1, 3)))
    load_kernels(spd)
