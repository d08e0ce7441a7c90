"""Next-best configurations: of K candidate joint configurations, the k whose
measurements would most reduce the uncertainty of the identifiable
parameters given everything the estimator has seen so far.

The criterion is a candidate's expected information gain (nats)::

    gain = 1/2 log det(I + R^-1/2 H P H^T R^-1/2)

``P`` the estimator's covariance of its estimated parameters (the
identifiable subspace: the gauge directions the rank test pinned are not
in the state, so they are locked), ``H`` the candidate's measurement
Jacobian over those parameters, linearised at the current estimate, and
``R`` the measurement noise the estimator weighs with now. For k > 1 the
picks are greedy: each pick conditions the covariance the next is chosen
against (``P <- P - P H^T S^-1 H P``, ``S = H P H^T + R``), so the k picks
together are worth the sum of their gains, and the covariance after all k
is the one the estimator would report after the k frames if the estimate
did not move (the linearisation stays that of now).

Before the estimator's first fit there is no gauge yet: the parameters
then are those the rank test finds identifiable from the frames buffered
so far and all the candidates together (the gauge those frames would give
the estimator), at their prior, conditioned on the buffered frames.

Sensors: the device factors (pose and position), whose ``linearise(errors,
q)`` gives ``H``. A candidate is feasible when every joint angle is finite
and inside ``limits`` (``(lower, upper)``, each (n,); the setups' arms
carry no joint limits, so without ``limits`` only finiteness is checked)
and its Jacobian is finite. A device sees its target in every
configuration (the setup records no field of view), so no visibility is
checked.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from .identifiability import rank_test

__all__ = ["Suggestion", "condition", "greedy", "information_gain", "suggest"]


@dataclass(frozen=True)
class Suggestion:
    """The outcome of :func:`suggest`: ``indices`` (k,) rows of the
    candidates, best first; ``gain`` (k,) each pick's expected information
    gain given the picks before it, nats; ``predicted_std`` name -> 1-sigma
    after all k picks, over the identifiable parameters; ``feasible`` (K,)
    which candidates could be picked; ``std_path`` (k, p) the 1-sigmas
    after each pick, columns in ``predicted_std``'s order. Arrays are
    read-only. Fewer than k picks when fewer candidates are feasible."""

    indices: np.ndarray
    gain: np.ndarray
    predicted_std: MappingProxyType
    feasible: np.ndarray
    std_path: np.ndarray


def _read_only(a) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def information_gain(H: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(K,) nats: ``1/2 log det(I + H P H^T)`` of whitened Jacobians H (K, m, p)."""
    S = np.eye(H.shape[1]) + H @ P @ np.swapaxes(H, -1, -2)
    return 0.5 * np.linalg.slogdet(S)[1]


def condition(P: np.ndarray, H: np.ndarray) -> np.ndarray:
    """``P`` after a measurement of whitened Jacobian H (m, p): ``P - P H^T S^-1 H P``."""
    PHt = P @ H.T
    S = np.eye(H.shape[0]) + H @ PHt
    P = P - PHt @ np.linalg.solve(S, PHt.T)
    return 0.5 * (P + P.T)


def greedy(H: np.ndarray, P: np.ndarray, k: int, travel=None):
    """Greedy picks from whitened Jacobians H (K, m, p) against covariance
    P: ``(indices, gains, variances, P_after)``, ``variances`` (k, p) the
    diagonal of P after each pick. ``travel(last)`` (optional) gives the
    (K,) penalty, in nats, of moving to each candidate after pick ``last``
    (None for the first); a candidate is picked at most once."""
    left = np.ones(H.shape[0], bool)
    picks, gains, variances, last = [], [], [], None
    for _ in range(min(k, H.shape[0])):
        g = information_gain(H, P)
        score = g - (0.0 if travel is None else travel(last))
        score[~left] = -np.inf
        i = int(np.argmax(score))
        picks.append(i)
        gains.append(float(g[i]))
        left[i] = False
        P = condition(P, H[i])
        variances.append(np.diag(P))
        last = i
    return (np.array(picks, dtype=int), np.array(gains),
            np.array(variances).reshape(len(picks), P.shape[0]), P)


def _feasible(q: np.ndarray, limits) -> np.ndarray:
    """(K,) finite rows inside ``limits`` (module doc)."""
    ok = np.isfinite(q).all(axis=1)
    if limits is not None:
        lower, upper = (np.broadcast_to(np.asarray(b, float), q.shape[1:]) for b in limits)
        with np.errstate(invalid="ignore"):
            ok &= ((q >= lower) & (q <= upper)).all(axis=1)
    return ok


def _whitened(estimator, q: np.ndarray) -> np.ndarray:
    """(K, m, size) Jacobians of configurations q at the estimate, over all
    parameters, whitened by the noise the estimator weighs with now."""
    factor = estimator.factor
    _, H = factor.linearise(estimator.e, q)
    return H / factor.sigmas(estimator.sigmas)[:, None]


def _frames_jacobian(estimator, frames) -> np.ndarray:
    """(N m, size) whitened Jacobian rows of held frames (their own ``cov`` whitens them)."""
    size = estimator.params.size
    if not frames:
        return np.zeros((0, size))
    H = _whitened(estimator, np.array([f.q for f in frames]))
    s = estimator.factor.sigmas(estimator.sigmas)
    for k, f in enumerate(frames):
        if f.cov is not None:
            H[k] = np.linalg.solve(np.linalg.cholesky(f.cov), H[k] * s[:, None])
    return H.reshape(-1, size)


def _state(estimator, H_candidates: np.ndarray):
    """``(active, P)``: the estimated parameters' indices and covariance, or
    before the first fit the gauge and covariance of the module doc."""
    if estimator.P is not None:
        return estimator.active, estimator.P
    J = _frames_jacobian(estimator, list(estimator.window))
    names = list(estimator.names)
    ident = rank_test(np.vstack([J, H_candidates.reshape(-1, len(names))]), (), names,
                      estimator.cfg.identifiability_threshold,
                      priority=estimator.params.priority)
    active = np.array([k for k, n in enumerate(names) if ident.identifiable[n]], dtype=int)
    Ja = J[:, active]
    info = Ja.T @ Ja + np.diag(1.0 / estimator.prior_std[active] ** 2)
    return active, np.linalg.inv(info)


def suggest(estimator, candidates, k: int = 1, travel_weight: float = 0.0, *,
            limits=None, current=None) -> Suggestion:
    """The ``k`` next-best of ``candidates`` (K, n) for a device estimator
    (module doc). ``travel_weight`` (nats per radian) trades gain against
    the Euclidean joint distance from the previous pick, the first from
    ``current`` (n,) (None: the first pick travels free). Reads the
    estimator, never changes it; a bad candidate row is infeasible."""
    if not hasattr(estimator.factor, "linearise"):
        raise ValueError("suggest: next-best configurations need a device setup "
                         "([measurement] of a pose or position device)")
    n = estimator.setup.robot.n
    q = np.array(candidates, dtype=float, ndmin=2)
    if q.ndim != 2 or q.shape[1] != n:
        raise ValueError(f"suggest: candidates must be (K, {n}) joint configurations, "
                         f"got shape {q.shape}")
    ok = _feasible(q, limits)
    rows = np.flatnonzero(ok)
    H = _whitened(estimator, q[rows]) if rows.size else \
        np.zeros((0, estimator.meas_dim, estimator.params.size))
    finite = np.isfinite(H).all(axis=(1, 2))
    rows, H = rows[finite], H[finite]
    ok[:] = False
    ok[rows] = True
    active, P = _state(estimator, H)
    travel = None
    if travel_weight and rows.size:
        here = None if current is None else np.asarray(current, float)

        def travel(last):
            start = here if last is None else q[rows[last]]
            return 0.0 if start is None else \
                travel_weight * np.linalg.norm(q[rows] - start, axis=1)

    picks, gains, variances, P_after = greedy(H[:, :, active], P, k, travel)
    names = estimator.names
    std = {names[i]: math.sqrt(v) for i, v in zip(active, np.diag(P_after))}
    return Suggestion(_read_only(rows[picks]), _read_only(gains), MappingProxyType(std),
                      _read_only(ok), _read_only(np.sqrt(variances)))
