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
(:func:`.fit.fit_device`, MAP with the same prior), which finds the gauge,
screens gross outliers and starts the sigmas; later frames pass a
chi-square gate on their innovation before they update. When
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

import numpy as np

from ...factors.device import DeviceFactor
from ...model.config import FilterConfig
from ...model.devices import DeviceSetup, Measurement
from ...numerics.kernel_cache import load_kernels
from .. import identifiability
from ..change import WINDOW
from ..contract import StepResult
from ..gating import threshold
from ..identifiability import Identifiability
from .changes import DeviceChanges
from .fit import fit_device, start_sigmas

__all__ = ["LOCKOUT", "RELINEARISE", "DeviceFilter"]

#: frames relinearised per step (module doc)
RELINEARISE = 4
#: frames failing the gate in a row that make the estimator refit (module doc)
LOCKOUT = 3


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
        self._window: list[Measurement] = []
        self._frames: list[Measurement] = []     # every frame in the information
        self._terms: list[tuple] = []            # its (group, H, y) blocks
        #: per frame: None (the current arm), or per parameter -1 or the
        #: change whose value before it the frame sees (module doc)
        self._eras: list[np.ndarray | None] = []
        self._old = np.zeros(0)                  # the values before each change
        self._old_parameters = np.zeros(0, dtype=int)   # and their parameters
        self._next = 0                           # the next frame to relinearise
        self._gated: list[Measurement] = []      # frames failing the gate in a row
        # the rank test's kernel and the measurement model's loaded now (one
        # prediction and Jacobian), not in the first fit's step
        load_kernels(identifiability)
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
        """The frames buffered for the first fit (empty once it has run)."""
        return tuple(self._window)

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
        if self.x is None:
            self._window = self._window + [frame]
            if len(self._window) < self.identify_after:
                return StepResult()
            return self._start()
        return self._update(frame)

    def _start(self) -> StepResult:
        """Fit the buffered window, then hold its frames as information."""
        inliers = self._refit(self._window, None)
        self._window = []
        self.stage = "estimating"
        return StepResult.of(None, 0, int((~inliers).sum()))

    def _refit(self, frames, start) -> np.ndarray:
        """Fit ``frames`` together (from ``start``; None: the nominal arm) and
        rebuild the information from the fit's inliers; returns the inlier
        mask over ``frames``."""
        fit = fit_device(self.setup, frames, prior_std=self.prior_std,
                         threshold_rank=self.cfg.identifiability_threshold,
                         gate_probability=self.cfg.gate_probability, sigmas=self.sigmas,
                         start=start)
        self.identifiability, self.active, self.sigmas = fit.identifiability, fit.active, \
            fit.sigmas
        self.e = fit.errors
        kept = [f for f, ok in zip(frames, fit.inliers) if ok]
        self._old, self._old_parameters = np.zeros(0), np.zeros(0, dtype=int)
        self._rebuild(kept, [None] * len(kept))
        return fit.inliers

    def _rebuild(self, frames, eras) -> None:
        """The information of ``frames`` (with their ``eras``) linearised at
        the estimate, and the solution."""
        k = self.active.size + self._old.size
        self.info = {g: (np.zeros((k, k)), np.zeros(k), 0.0, 0) for g in self._groups + ["cov"]}
        r, H = self._linearise(frames, eras)
        self._frames, self._eras = frames, eras
        self._terms = [self._terms_of(f, rk, Hk) for f, rk, Hk in zip(frames, r, H)]
        for terms in self._terms:
            self._accumulate(terms, 1.0)
        self._next = 0
        self._solve()

    def _linearise(self, frames, eras=None):
        """Residuals (N, m) and Jacobians (N, m, k + c) of frames at the
        estimate, unweighted: the active parameters, then the ``c`` values
        before a change, which a frame's era (None: the current arm) puts in
        place of the parameter (module doc)."""
        q = np.array([f.q for f in frames])
        z = np.array([f.z for f in frames])
        extra = np.zeros((len(frames), self.meas_dim, self._old.size))
        if eras is None or all(v is None for v in eras):
            pred, H = self.factor.linearise(self.e, q)
            return self.factor.residual(z, pred), np.concatenate([H[:, :, self.active], extra], 2)
        E = np.array([self.e if v is None else
                      np.where(v < 0, self.e, self._old[np.maximum(v, 0)]) for v in eras])
        rows, which = np.unique(E, axis=0, return_inverse=True)
        which = which.ravel()
        pred, H = [None] * len(frames), [None] * len(frames)
        for u, e in enumerate(rows):
            idx = np.flatnonzero(which == u)
            for i, pi, Hi in zip(idx, *self.factor.linearise(e, q[idx])):
                pred[i], H[i] = pi, Hi
                if eras[i] is not None:
                    held = np.flatnonzero(eras[i] >= 0)
                    extra[i][:, eras[i][held]] = Hi[:, held]
                    H[i] = Hi.copy()
                    H[i][:, held] = 0.0
        H = np.concatenate([np.array(H)[:, :, self.active], extra], 2)
        return self.factor.residual(z, np.array(pred)), H

    def _state_vector(self) -> np.ndarray:
        """The estimate as the information's unknowns: the active parameters,
        then the values before each change."""
        return np.concatenate([self.e[self.active], self._old])

    def _terms_of(self, f: Measurement, r, H) -> tuple:
        """A frame's linearised measurement ``y = r + H x`` split by noise
        group: ``((group, H_g, y_g), ...)`` (a frame's ``cov`` whitens it)."""
        y = r + H @ self._state_vector()
        if f.cov is not None:
            L = np.linalg.cholesky(f.cov)
            return (("cov", np.linalg.solve(L, H), np.linalg.solve(L, y)),)
        return tuple((g, H[rows], y[rows]) for g, rows in self._rows.items())

    def _accumulate(self, terms, sign: float) -> None:
        """Add (sign 1) or remove (-1) a frame's terms from the information."""
        info = dict(self.info)             # rebound, never written into (the contract)
        for g, H, y in terms:
            L, b, c, m = info[g]
            info[g] = (L + sign * (H.T @ H), b + sign * (H.T @ y),
                       c + sign * float(y @ y), m + sign * y.size)
        self.info = info

    def _relinearise(self) -> None:
        """Relinearise the next ``RELINEARISE`` frames at the estimate."""
        n = len(self._frames)
        picked = [(self._next + i) % n for i in range(min(RELINEARISE, n))]
        frames = [self._frames[k] for k in picked]
        eras = [self._eras[k] for k in picked]
        for k, f, r, H in zip(picked, frames, *self._linearise(frames, eras)):
            self._accumulate(self._terms[k], -1.0)
            self._terms[k] = self._terms_of(f, r, H)
            self._accumulate(self._terms[k], 1.0)
        self._next = (picked[-1] + 1) % n

    def _weights(self) -> dict:
        return {g: (1.0 if g == "cov" else 1.0 / self.sigmas[g] ** 2) for g in self.info}

    def _solve(self) -> None:
        """x and P from the information at the current sigmas; with unknown
        sigmas, one variance-component update first."""
        for _ in range(2 if self.unknown else 1):
            w = self._weights()
            A, rhs = self._normal_equations(w)
            P = np.linalg.inv(A)
            P = 0.5 * (P + P.T)
            x = P @ rhs
            if not self.unknown:
                break
            for g in self.unknown:
                L, b, c, m = self.info[g]
                rss = (c - 2 * b @ x + x @ L @ x) * w[g]
                redundancy = m - w[g] * np.sum(P * L)
                if redundancy > 0 and rss > 0:
                    self.sigmas = {**self.sigmas, g: self.sigmas[g] * math.sqrt(rss / redundancy)}
        k = self.active.size
        self.x, self.P, self._old = x[:k], P[:k, :k], x[k:]
        e = np.zeros(self.params.size)
        e[self.active] = x[:k]
        self.e = e

    def _normal_equations(self, w: dict):
        """``(A, rhs)`` of the MAP estimate from the information at weights ``w``."""
        std = self.prior_std[np.concatenate([self.active, self._old_parameters])]
        A = np.diag(1.0 / std ** 2)
        rhs = np.zeros(std.size)
        for g, (L, b, _, _) in self.info.items():
            A = A + w[g] * L
            rhs = rhs + w[g] * b
        return A, rhs

    def _update(self, f: Measurement) -> StepResult:
        (r,), (H,) = self._linearise([f])
        R = np.diag(self.factor.sigmas(self.sigmas) ** 2) if f.cov is None else f.cov
        Ha = H[:, :self.active.size]                # a new frame sees the current arm
        S = Ha @ self.P @ Ha.T + R
        nis = float(r @ np.linalg.solve(S, r))
        if not math.isfinite(nis):
            return StepResult(reason="non_finite")
        test = self._change_test(f, r, H)
        if test is not None and (test[0].separated or len(self._gated) + 1 >= WINDOW):
            return self._changed(f, *test)
        if nis > self.gate:
            return self._gate_failed(f, suspect=test is not None)
        self._gated = []
        self._frames.append(f)
        self._eras.append(None)
        self._terms.append(self._terms_of(f, r, H))
        self._accumulate(self._terms[-1], 1.0)
        self._relinearise()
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
        self._eras = list(st["eras"])
        self._old, self._old_parameters = st["old"], st["old_parameters"]
        i = st["identifiability"]
        self.identifiability = None if i is None else Identifiability.from_plain(i)
