"""The device filter's information (:mod:`.filter`, module doc): every
frame's linearised measurement kept per noise group, relinearised a few
frames a step at the estimate, and the MAP estimate and covariance solved
from it at the current sigmas (with unknown sigmas, a variance-component
update first). The frames' rows come from the factor's compiled kernel
(:meth:`onlinecal.factors.device.DeviceFactor.rows`) and the solve is
compiled (:mod:`.kernels`)."""

from __future__ import annotations

import numpy as np

from ...model.devices import Measurement
from .kernels import solve_information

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
        self._accumulate([], self._terms)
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
            r, H = self.factor.rows(self.e, q, z)
            return r, np.concatenate([H[:, :, self.active], extra], 2)
        era = np.array([np.full(self.params.size, -1) if v is None else v for v in eras])
        r, H = self.factor.rows(np.where(era < 0, self.e, self._old[np.maximum(era, 0)]), q, z)
        i, j = np.nonzero(era >= 0)
        extra[i, :, era[i, j]] = H[i, :, j]
        H[i, :, j] = 0.0
        return r, np.concatenate([H[:, :, self.active], extra], 2)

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

    def _accumulate(self, removed, added) -> None:
        """Remove the terms of the frames ``removed`` from the information and
        add those of ``added`` (lists of frames' terms), one product per
        noise group: its rows stacked, the removed ones signed -1."""
        blocks: dict = {}
        for sign, frames in ((-1.0, removed), (1.0, added)):
            for terms in frames:
                for g, H, y in terms:
                    blocks.setdefault(g, []).append((sign, H, y))
        info = dict(self.info)             # rebound, never written into (the contract)
        for g, parts in blocks.items():
            sign = np.repeat([s for s, _, _ in parts], [y.size for _, _, y in parts])
            H = np.concatenate([H for _, H, _ in parts])
            y = np.concatenate([y for _, _, y in parts])
            signed = H * sign[:, None]
            L, b, c, m = info[g]
            info[g] = (L + signed.T @ H, b + signed.T @ y, c + float((sign * y) @ y),
                       m + float(sign.sum()))
        self.info = info

    def _relinearise(self, added=()) -> None:
        """Relinearise the next ``RELINEARISE`` frames at the estimate, the
        terms of ``added`` (new frames') joining the information with them."""
        n = len(self._frames)
        picked = [(self._next + i) % n for i in range(min(RELINEARISE, n))]
        frames = [self._frames[k] for k in picked]
        eras = [self._eras[k] for k in picked]
        removed = [self._terms[k] for k in picked]
        for k, f, r, H in zip(picked, frames, *self._linearise(frames, eras)):
            self._terms[k] = self._terms_of(f, r, H)
        self._accumulate(removed, [self._terms[k] for k in picked] + list(added))
        self._next = (picked[-1] + 1) % n

    def _weights(self) -> dict:
        return {g: (1.0 if g == "cov" else 1.0 / self.sigmas[g] ** 2) for g in self.info}

    def _solve(self) -> None:
        """x and P from the information at the current sigmas; with unknown
        sigmas, one variance-component update first (compiled:
        :func:`.kernels.solve_information`)."""
        groups = list(self.info)
        L, b, c, m = (np.array([self.info[g][i] for g in groups], dtype=float) for i in range(4))
        sigmas = np.array([1.0 if g == "cov" else self.sigmas[g] for g in groups])
        x, P, sigmas = solve_information(L, b, c, m, sigmas,
                                         np.array([g in self.unknown for g in groups]),
                                         self._prior_precision())
        if self.unknown:
            self.sigmas = {**self.sigmas, **{g: float(s) for g, s in zip(groups, sigmas)
                                             if g in self.unknown}}
        k = self.active.size
        self.x, self.P, self._old = x[:k], P[:k, :k], x[k:]
        e = np.zeros(self.e.size)
        e[self.active] = x[:k]
        self.e = e

    def _prior_precision(self) -> np.ndarray:
        """``1 / prior_std^2`` of the information's unknowns: the active
        parameters, then the values before each change."""
        return 1.0 / self.prior_std[np.concatenate([self.active, self._old_parameters])] ** 2

    def _normal_equations(self, w: dict):
        """``(A, rhs)`` of the MAP estimate from the information at weights ``w``."""
        precision = self._prior_precision()
        A = np.diag(precision)
        rhs = np.zeros(precision.size)
        for g, (L, b, _, _) in self.info.items():
            A = A + w[g] * L
            rhs = rhs + w[g] * b
        return A, rhs
