"""The device filter's information (:mod:`.filter`, module doc): every
frame's linearised measurement kept per noise group, relinearised a few
frames a step at the estimate, and the MAP estimate and covariance solved
from it at the current sigmas (with unknown sigmas, a variance-component
update first)."""

from __future__ import annotations

import math

import numpy as np

from ...model.devices import Measurement

__all__ = ["RELINEARISE", "DeviceInformation"]

#: frames relinearised per step (:mod:`.filter`, module doc)
RELINEARISE = 4


class DeviceInformation:
    """The information form of :class:`.filter.DeviceFilter`: its frames'
    terms, their relinearisation and the solve (the filter holds the
    state: ``info``, ``_frames``, ``_terms``, ``_eras``, ``_old``)."""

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
