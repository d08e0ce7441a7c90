"""Batch maximum-likelihood fit of a device log (docs/model.md section 12):
the link errors and both device poses from the frames' pose or position
measurements, with the gauge found by the rank test, gross outliers
screened out and unknown noise estimated by variance components.

Rows are whitened per frame: by the noise group's sigma
(``sigma_rotation`` / ``sigma_position``), or by the Cholesky factor of
the frame's own ``cov`` when it has one. The cost is the sum of squared
whitened residuals plus, for a MAP fit, ``(e / prior_std)^2``; it is
minimised by Levenberg-Marquardt over the identifiable parameters.

Variance components (unknown sigmas): with ``P`` the covariance of the
fit and ``Lambda_g = J_g^T J_g`` the whitened information of group g, a
group's redundancy is ``m_g - tr(P Lambda_g)`` and its sigma is updated to
``sigma_g^2 RSS_g / redundancy_g`` (RSS of its whitened residuals) until
it settles: the unbiased estimate of the group's variance at the fit.

The fit is a generator of its pieces (:func:`fit_pieces`): it yields the
units of work each piece took (``work_units.WHITEN_UNITS`` for the frames
whitened once, ``GAUGE_UNITS`` for the rank test), so the online filter
spreads one fit over several steps, and :func:`fit_device` runs it
through.
"""

from __future__ import annotations

import math
from collections.abc import Generator, Sequence
from dataclasses import dataclass

import numpy as np

from ...factors.device import DeviceFactor
from ...model.devices import DeviceSetup, Measurement
from ..gating import threshold
from ..identifiability import Identifiability, rank_test
from ..work_units import GAUGE_UNITS, WHITEN_UNITS

__all__ = ["DeviceFit", "Whitened", "fit_device", "fit_pieces", "whiten"]

#: starting sigmas for unknown noise: 1e-3 of the arm's reach, 1e-3 rad
_START = {"sigma_position": 1e-3, "sigma_rotation": 1e-3}


@dataclass(frozen=True)
class Whitened:
    """Whitened residuals ``r`` (N, m) and Jacobians ``J`` (N, m, size) of
    frames, with the group index of every row (-1: a frame's own ``cov``)."""

    r: np.ndarray
    J: np.ndarray
    group: np.ndarray


def start_sigmas(setup: DeviceSetup) -> dict:
    """The sigmas to start from: the setup's, or a guess for unknown ones."""
    guess = {"sigma_position": _START["sigma_position"] * setup.robot.reach(),
             "sigma_rotation": _START["sigma_rotation"]}
    return {g: (guess[g] if getattr(setup, g, None) is None else getattr(setup, g))
            for g in guess}


def whiten(factor: DeviceFactor, frames: Sequence[Measurement], errors,
           sigmas: dict) -> Whitened:
    """Residuals and Jacobians of ``frames`` at
    ``errors``, whitened (module doc): one compiled call for the rows
    (:meth:`DeviceFactor.rows`), a batched triangular solve for the frames
    with their own ``cov``."""
    q = np.array([f.q for f in frames])
    z = np.array([f.z for f in frames])
    r, J = factor.rows(errors, q, z)
    groups = factor.groups
    names = sorted(set(groups))
    group = np.tile([names.index(g) for g in groups], (len(frames), 1))
    own = np.array([f.cov is not None for f in frames], dtype=bool)
    s = factor.sigmas(sigmas)
    r[~own] /= s
    J[~own] /= s[:, None]
    if own.any():
        L = np.linalg.cholesky(np.array([f.cov for f in frames if f.cov is not None]))
        r[own] = np.linalg.solve(L, r[own][..., None])[..., 0]
        J[own] = np.linalg.solve(L, J[own])
        group[own] = -1
    return Whitened(r, J, group)


@dataclass(frozen=True)
class DeviceFit:
    """Outcome of :func:`fit_device`.

    ``errors`` (size,) in ``parameters.names`` order, pinned ones 0;
    ``active`` the estimated parameters' indices, ``covariance`` their
    (k, k) covariance; ``identifiability`` the rank test's outcome;
    ``sigmas`` group -> sigma (estimated for unknown ones); ``inliers`` a
    mask over the frames given; ``cost`` the whitened squared residuals.
    """

    errors: np.ndarray
    active: np.ndarray
    covariance: np.ndarray
    identifiability: Identifiability
    sigmas: dict
    inliers: np.ndarray
    cost: float


def _gauge(params, w: Whitened, thr: float, free) -> Identifiability:
    """The rank test of the whitened Jacobian over the parameters ``free``
    (the others are held fixed: their columns count as zero)."""
    names = list(params.names)
    J = w.J.reshape(-1, len(names)).copy()
    J[:, np.setdiff1d(np.arange(len(names)), free)] = 0.0
    priority = [n for n in params.priority if names.index(n) in free]
    return rank_test(J, (), names, thr, priority=priority)


def _solve(factor, frames, e, active, sigmas, prior_std, iterations=50):
    """Levenberg-Marquardt over ``active`` from ``e``: a generator of its
    pieces' units (module doc) returning ``(e, P, w, cost)``."""
    lam = 1e-3
    w = whiten(factor, frames, e, sigmas)
    yield WHITEN_UNITS
    prior_w = 0.0 if prior_std is None else 1.0 / prior_std[active] ** 2

    def cost_of(w, e):
        return float(np.sum(w.r ** 2) + np.sum(prior_w * e[active] ** 2))

    cost = cost_of(w, e)
    for _ in range(iterations):
        J = w.J.reshape(-1, w.J.shape[-1])[:, active]
        A = J.T @ J + np.diag(np.broadcast_to(prior_w, (active.size,)))
        g = J.T @ w.r.ravel() - prior_w * e[active]
        while True:
            step = np.linalg.solve(A + lam * np.diag(np.diag(A)), g)
            e_new = e.copy()
            e_new[active] += step
            w_new = whiten(factor, frames, e_new, sigmas)
            yield WHITEN_UNITS
            c_new = cost_of(w_new, e_new)
            if c_new <= cost:
                break
            lam *= 10
            if lam > 1e12:
                step = np.zeros_like(step)
                e_new, w_new, c_new = e, w, cost
                break
        converged = cost - c_new <= 1e-10 * max(cost, 1.0)
        e, w, cost = e_new, w_new, c_new
        lam = max(lam / 10, 1e-12)
        if converged:
            break
    J = w.J.reshape(-1, w.J.shape[-1])[:, active]
    P = np.linalg.inv(J.T @ J + np.diag(np.broadcast_to(prior_w, (active.size,))))
    return e, P, w, cost


def _variance_components(w: Whitened, active, P, sigmas, unknown) -> dict:
    """One variance-component update of the unknown groups' sigmas (module doc)."""
    names = sorted(sigmas)
    out = dict(sigmas)
    J = w.J[..., active]
    for g in unknown:
        rows = w.group == names.index(g)
        if not rows.any():
            continue
        Jg = J[rows]
        redundancy = rows.sum() - np.trace(P @ (Jg.T @ Jg))
        rss = float(np.sum(w.r[rows] ** 2))
        if redundancy > 0:
            out[g] = sigmas[g] * math.sqrt(rss / redundancy)
    return out


def fit_device(setup: DeviceSetup, frames: Sequence[Measurement], **options) -> DeviceFit:
    """ML or MAP fit of ``frames`` (:func:`fit_pieces`, its ``options``), run through."""
    pieces = fit_pieces(setup, frames, **options)
    while True:
        try:
            next(pieces)
        except StopIteration as end:
            return end.value


def fit_pieces(setup: DeviceSetup, frames: Sequence[Measurement], *, free=None,
               prior_std=None, threshold_rank: float = 1e-4, gate_probability: float = 0.9999,
               sigmas: dict | None = None,
               start=None) -> Generator[int, None, DeviceFit]:
    """ML (``prior_std`` None) or MAP fit of ``frames``: a generator of its
    pieces' units of work (module doc) returning the :class:`DeviceFit`.

    ``free``: indices of the parameters that may be estimated (default all;
    the rank test pins what the data cannot tell apart among them);
    ``sigmas``: start values (default :func:`start_sigmas`); the setup's
    unknown sigmas are estimated. A frame whose whitened squared residual
    exceeds the chi-square quantile ``gate_probability`` of its dimension
    (with its own leverage) is screened out and the fit repeated, the
    worst first (a frame that passes again at a later fit is taken back),
    never down to no frame.
    """
    factor = DeviceFactor(setup)
    params = factor.params
    free = np.arange(params.size) if free is None else np.asarray(free)
    unknown = [g for g in set(factor.groups) if getattr(setup, g) is None]
    sigmas = dict(start_sigmas(setup) if sigmas is None else sigmas)
    e = np.zeros(params.size) if start is None else np.array(start, float)
    frames = list(frames)
    inliers = np.ones(len(frames), bool)
    gate = threshold(setup.meas_dim, gate_probability)
    ident = _gauge(params, whiten(factor, frames, e, sigmas), threshold_rank, free)
    yield WHITEN_UNITS + GAUGE_UNITS
    active = np.array([k for k, n in enumerate(params.names)
                       if k in free and ident.identifiable[n]], dtype=int)
    for _ in range(10 + len(frames) // 10):
        kept = [f for f, ok in zip(frames, inliers) if ok]
        for _ in range(20):
            e, P, w, cost = yield from _solve(factor, kept, e, active, sigmas, prior_std)
            new = _variance_components(w, active, P, sigmas, unknown)
            settled = all(abs(new[g] / sigmas[g] - 1) < 1e-4 for g in unknown)
            sigmas = new
            if settled:
                break
        w_all = whiten(factor, frames, e, sigmas)
        yield WHITEN_UNITS
        screened = _screened(w_all, P, active, inliers, gate)
        if screened is None:
            break
        inliers = screened
    return DeviceFit(e, active, P, ident, sigmas, inliers, cost)


def _screened(w: Whitened, P, active, inliers, gate: float):
    """The inliers after screening every frame at a fit (covariance ``P``
    over ``active``; ``w`` all frames whitened at it): a frame's squared
    whitened residual over its expected value's quantile ``gate`` (a frame
    of the fit leaves less residual); None when they stay as they are or
    none would be left."""
    m = w.r.shape[1]
    J = w.J[..., active]
    lev = np.einsum("kij,jl,kil->k", J, P, J)
    stat = np.sum(w.r ** 2, axis=1) / np.maximum(1 - lev / m, 1e-3)
    new = stat <= gate
    if np.array_equal(new, inliers):
        return None
    added = ~new & inliers
    if added.sum() > 1:
        # a gross outlier drags the fit and with it the residuals of
        # good frames: take out only the worst frame flagged now
        keep = np.ones_like(added)
        keep[np.flatnonzero(added)[np.argmax(stat[added])]] = False
        new = new | (added & keep)
    if not new.any():
        # nothing would be left to fit: the screening stops at the
        # inliers it has (the start is too far from the data for a gate)
        return None
    return new


def device_crlb(setup: DeviceSetup, frames: Sequence[Measurement], errors, sigmas: dict,
                active) -> np.ndarray:
    """(k,) Cramér-Rao 1-sigmas of the ``active`` parameters at ``errors``
    under ``sigmas``: the inverse Fisher information of the frames."""
    w = whiten(DeviceFactor(setup), frames, errors, sigmas)
    J = w.J.reshape(-1, w.J.shape[-1])[:, active]
    return np.sqrt(np.diag(np.linalg.inv(J.T @ J)))
