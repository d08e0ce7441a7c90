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
the estimator), at their prior, conditioned on the buffered frames. A
camera setup's buffered frames are linearised at zero errors and at the
object motion their pose tests' object poses give (the first fit's start,
``initialisation.initial_motion``; ``MIN_BUFFERED`` frames), the motion
state at its prior too.

The picks maximise that gain (``criterion="information"``, D-optimal) or
(``"trace"``, A-optimal) the expected reduction of the parameters'
variances, each divided by its prior variance::

    sum_i (P - P')_ii / prior_i^2,   P' = P - P H^T S^-1 H P

the criterion an accuracy target on every parameter, relative to its
prior, asks for: the information gain rewards shrinking the well
determined directions as much as the poorly determined ones, the trace
weighs each parameter by what is left of its variance. The reported
``gain`` is the information gain under either criterion.

With a state beyond the parameters (a camera setup's object pose and
rates) the gain is the information the measurement carries on the
parameters alone, the object's share taken out::

    gain = 1/2 log det(I + H P H^T) - 1/2 log det(I + H_o P_o|l H_o^T)

(whitened H; ``H_o`` the object-state columns, ``P_o|l`` their covariance
given the parameters), which is the first formula when there is no such
state. The picks condition the whole state.

Sensors:

- **Devices** (pose, position): ``H`` is the factor's ``linearise(errors,
  q)``. A device sees its target in every configuration (the setup
  records no field of view), so no visibility is checked.
- **Cameras** (stereo, pixel cameras; the ``full`` estimator, from its
  ``MIN_BUFFERED``-th frame): ``H`` is the image Jacobian of the object
  points at the object pose the filter (before its first fit: the
  buffered frames' motion) predicts for the next frame time (the last
  frame's time plus the setup's ``sample_interval``; for a static object
  the current estimate), with the arm at rest at the candidate (no joint
  velocity). A point is visible in a camera when its predicted depth is
  finite and positive and, for a pixel camera with a known image size,
  its pixel lies inside ``[0, width) x [0, height)``; a stereo rig has no
  image bounds, so depth alone decides. A candidate needs at least 3
  points visible: in both cameras (stereo; those points' rows are used),
  in any camera (pixel cameras; every visible observation's rows). The
  viewing angle is not checked. Every pick is one frame time ahead: later
  picks are conditioned without a further propagation.

A candidate is feasible when every joint angle is finite and inside
``limits`` (``(lower, upper)``, each (n,); the setups' arms carry no joint
limits, so without ``limits`` only finiteness is checked), it sees enough,
and its Jacobian is finite; the suggestion names the first of these each
infeasible candidate fails and counts them (``Suggestion.reasons``,
``Suggestion.infeasible``).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ..model.config import POSE_CRITERIA
from ..model.measurement import predict_images
from .batch import gauge, stacked_jacobian
from .full.initialisation import initial_motion
from .full.priors import initial_variances
from .identifiability import rank_test

__all__ = ["CRITERIA", "JACOBIAN_NOT_FINITE", "MIN_BUFFERED", "NOT_FINITE", "OUTSIDE_LIMITS",
           "TOO_FEW_VISIBLE", "Suggestion", "condition", "greedy", "information_gain",
           "ready", "suggest", "trace_reduction"]

#: what a pick maximises: "information" the expected information gain on
#: the identifiable parameters (D-optimal), "trace" the expected reduction
#: of their variances, each normalised by its prior variance (A-optimal)
CRITERIA = POSE_CRITERIA

#: object points a camera candidate must see (the factors' ``enough``)
MIN_POINTS = 3
#: buffered frames a camera estimator plans from before its first fit: the
#: object motion of their poses needs three (``initialisation.initial_motion``)
MIN_BUFFERED = 3
#: why a candidate is infeasible (:attr:`Suggestion.reasons`)
NOT_FINITE, OUTSIDE_LIMITS = "joint angles not finite", "outside the joint limits"
TOO_FEW_VISIBLE = f"fewer than {MIN_POINTS} object points visible"
JACOBIAN_NOT_FINITE = "Jacobian not finite"


@dataclass(frozen=True, eq=False)
class Suggestion:
    """The outcome of :func:`suggest`: ``indices`` (k,) rows of the
    candidates, best first; ``gain`` (k,) each pick's expected information
    gain given the picks before it, nats; ``predicted_std`` name -> 1-sigma
    after all k picks, over the identifiable parameters; ``feasible`` (K,)
    which candidates could be picked; ``std_path`` (k, p) the 1-sigmas
    after each pick, columns in ``predicted_std``'s order;
    ``predicted_tool_rms`` (k,) for a device, after each pick, the RMS
    over the feasible candidates (the test set) of the predicted error of
    the target's position in the sensor frame (length unit:
    ``sqrt(mean_j tr(H_j P H_j^T))``, ``H_j`` its position rows), None for
    cameras; ``reasons`` (K,) str, why each candidate is infeasible
    (``NOT_FINITE``, ``OUTSIDE_LIMITS``, ``TOO_FEW_VISIBLE``,
    ``JACOBIAN_NOT_FINITE``; "" where feasible), counted by
    :attr:`infeasible`. Arrays are read-only. Fewer than k picks when fewer
    candidates are feasible."""

    indices: np.ndarray
    gain: np.ndarray
    predicted_std: MappingProxyType
    feasible: np.ndarray
    std_path: np.ndarray
    predicted_tool_rms: np.ndarray | None
    reasons: np.ndarray

    @property
    def infeasible(self) -> dict:
        """reason -> number of candidates infeasible for it (only reasons that occur)."""
        found, counts = np.unique(self.reasons[self.reasons != ""], return_counts=True)
        return {str(r): int(c) for r, c in zip(found, counts)}


def _read_only(a) -> np.ndarray:
    a = np.array(a)
    a.setflags(write=False)
    return a


def _log_det_gain(H: np.ndarray, P: np.ndarray) -> np.ndarray:
    """(K,) ``1/2 log det(I + H P H^T)`` of H (K, m, d), through the smaller
    of m and d (``det(I_m + H L L^T H^T) = det(I_d + L^T H^T H L)``; the
    m form when P has no Cholesky factor)."""
    if H.shape[2] == 0:
        return np.zeros(H.shape[0])
    L = None
    if H.shape[1] > H.shape[2]:
        try:
            L = np.linalg.cholesky(P)
        except np.linalg.LinAlgError:
            L = None
    if L is None:
        S = np.eye(H.shape[1]) + H @ P @ np.swapaxes(H, -1, -2)
    else:
        HL = H @ L
        S = np.eye(H.shape[2]) + np.swapaxes(HL, -1, -2) @ HL
    return 0.5 * np.linalg.slogdet(S)[1]


def information_gain(H: np.ndarray, P: np.ndarray, links=None) -> np.ndarray:
    """(K,) nats: the information whitened Jacobians H (K, m, d) carry on
    the state slots ``links`` (None: all) of covariance P (module doc)."""
    full = _log_det_gain(H, P)
    if links is None or len(links) == P.shape[0]:
        return full
    other = np.setdiff1d(np.arange(P.shape[0]), links)
    P_ol = P[np.ix_(other, links)]
    P_o_given_l = P[np.ix_(other, other)] - P_ol @ np.linalg.solve(P[np.ix_(links, links)],
                                                                   P_ol.T)
    return full - _log_det_gain(H[:, :, other], 0.5 * (P_o_given_l + P_o_given_l.T))


def trace_reduction(H: np.ndarray, P: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """(K,) ``sum_i w_i (P - P_i)_ii``: how much a measurement of whitened
    Jacobian H_i (K, m, d) lowers the weighted trace of covariance P, the
    weights ``w`` (d,) zero on the slots that do not count (``P_i`` is
    :func:`condition`'s; the reduction is ``tr(S_i^-1 H_i P W P H_i^T)``).
    Zero rows of H (padding) add nothing."""
    if H.shape[2] == 0 or H.shape[1] == 0:
        return np.zeros(H.shape[0])
    PHt = P @ np.swapaxes(H, -1, -2)                    # (K, d, m)
    S = np.eye(H.shape[1]) + H @ PHt
    X = np.linalg.solve(S, np.swapaxes(PHt, -1, -2))    # (K, m, d): S^-1 H P
    return np.einsum("kdm,kmd,d->k", PHt, X, weights)


def condition(P: np.ndarray, H: np.ndarray) -> np.ndarray:
    """``P`` after a measurement of whitened Jacobian H (m, d): ``P - P H^T S^-1 H P``."""
    PHt = P @ H.T
    S = np.eye(H.shape[0]) + H @ PHt
    P = P - PHt @ np.linalg.solve(S, PHt.T)
    return 0.5 * (P + P.T)


def greedy(H: np.ndarray, P: np.ndarray, k: int, travel=None, links=None, weights=None):
    """Greedy picks from whitened Jacobians H (K, m, d) against covariance
    P: ``(indices, gains, covariances, P_after)``, ``gains`` on the slots
    ``links`` (:func:`information_gain`), ``covariances`` (k, d, d) P
    after each pick. Each pick maximises its gain or, given ``weights``
    (d,), its :func:`trace_reduction`. ``travel(last)`` (optional) gives the
    (K,) penalty, in the criterion's units, of moving to each candidate
    after pick ``last`` (None for the first); a candidate is picked at most
    once."""
    left = np.ones(H.shape[0], bool)
    picks, gains, covariances, last = [], [], [], None
    for _ in range(min(k, H.shape[0])):
        g = information_gain(H, P, links) if weights is None else None    # every candidate's
        score = (trace_reduction(H, P, weights) if g is None else g) - \
            (0.0 if travel is None else travel(last))
        score[~left] = -np.inf
        i = int(np.argmax(score))
        picks.append(i)
        gains.append(float(information_gain(H[i:i + 1], P, links)[0] if g is None else g[i]))
        left[i] = False
        P = condition(P, H[i])
        covariances.append(P)
        last = i
    return (np.array(picks, dtype=int), np.array(gains),
            np.array(covariances).reshape((len(picks),) + P.shape), P)


def _joint_reasons(q: np.ndarray, limits) -> np.ndarray:
    """(K,) str: "" for a finite row inside ``limits`` (module doc), else
    why not (``NOT_FINITE``, ``OUTSIDE_LIMITS``)."""
    reason = np.full(q.shape[0], "", dtype=object)
    if limits is not None:
        lower, upper = (np.broadcast_to(np.asarray(b, float), q.shape[1:]) for b in limits)
        with np.errstate(invalid="ignore"):
            reason[~((q >= lower) & (q <= upper)).all(axis=1)] = OUTSIDE_LIMITS
    reason[~np.isfinite(q).all(axis=1)] = NOT_FINITE
    return reason


def _whitened(estimator, q: np.ndarray) -> np.ndarray:
    """(K, m, size) device Jacobians of configurations q at the estimate,
    over all parameters, whitened by the noise the estimator weighs with now."""
    factor = estimator.factor
    _, H = factor.linearise(estimator.e, q)
    return H / factor.sigmas(estimator.sigmas)[:, None]


def _frames_jacobian(estimator, frames) -> np.ndarray:
    """(N m, size) whitened Jacobian rows of held device frames (their own
    ``cov`` whitens them)."""
    size = estimator.params.size
    if not frames:
        return np.zeros((0, size))
    H = _whitened(estimator, np.array([f.q for f in frames]))
    s = estimator.factor.sigmas(estimator.sigmas)
    for k, f in enumerate(frames):
        if f.cov is not None:
            H[k] = np.linalg.solve(np.linalg.cholesky(f.cov), H[k] * s[:, None])
    return H.reshape(-1, size)


def _device_state(estimator, H_all: np.ndarray):
    """``(active, P)``: the estimated parameters and their covariance, or
    before the first fit the gauge and covariance of the module doc."""
    if estimator.P is not None:
        return estimator.active, estimator.P
    J = _frames_jacobian(estimator, list(estimator.window))
    names = list(estimator.names)
    ident = rank_test(np.vstack([J, H_all.reshape(-1, len(names))]), (), names,
                      estimator.cfg.identifiability_threshold,
                      priority=estimator.params.priority)
    active = np.array([k for k, n in enumerate(names) if ident.identifiable[n]], dtype=int)
    Ja = J[:, active]
    info = Ja.T @ Ja + np.diag(1.0 / estimator.prior_std[active] ** 2)
    return active, np.linalg.inv(info)


def _device_problem(estimator, q: np.ndarray, reason: np.ndarray):
    """``(H, P, links, active)`` of a device estimator (module doc), H
    over the feasible rows only (``reason`` "", which it updates)."""
    rows = np.flatnonzero(reason == "")
    size = estimator.params.size
    H = _whitened(estimator, q[rows]) if rows.size else np.zeros((0, estimator.meas_dim, size))
    finite = np.isfinite(H).all(axis=(1, 2))
    if not finite.all():
        reason[rows[~finite]] = JACOBIAN_NOT_FINITE
        H = H[finite]
    active, P = _device_state(estimator, H)
    return H[:, :, active], P, None, active


def _visible_rows(factor, pred) -> np.ndarray:
    """(C, P) bool: the observations a camera candidate's frame would use
    (module doc), all False when fewer than ``MIN_POINTS`` points."""
    seen = np.isfinite(pred.depth) & (pred.depth > 0) & np.isfinite(pred.uv).all(axis=-1)
    cameras = getattr(factor.setup.rig, "cameras", None)
    if cameras is None:                        # stereo: a point in both cameras
        both = seen.all(axis=0)
        return np.broadcast_to(both, seen.shape) if both.sum() >= MIN_POINTS else \
            np.zeros_like(seen)
    for c, cam in enumerate(cameras):
        if cam.width > 0 and cam.height > 0:
            u, v = pred.uv[c, :, 0], pred.uv[c, :, 1]
            with np.errstate(invalid="ignore"):
                seen[c] &= (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    return seen if seen.any(axis=0).sum() >= MIN_POINTS else np.zeros_like(seen)


def _camera_rows(estimator, q: np.ndarray, reason: np.ndarray, pose, active, e):
    """(K', m, d) the whitened image Jacobians of the feasible candidates
    (``reason`` "", which it updates), rows of each one's visible
    observations, zero rows padding.
    ``pose`` ``(R, p, F)``: the object's attitude and position at the
    frame's time and F (6, motion dim), the derivative of that pose's error
    by the state's motion block; the columns after it are the parameters
    ``active`` at the errors ``e``."""
    L, params, setup = estimator.layout, estimator.params, estimator.setup
    robot = params.model(e)
    rate = np.zeros(robot.n) if params.time_offset else None
    scale = 1.0 / math.sqrt(estimator.noise.variance)
    R, p, F = pose
    blocks = {}
    for k in np.flatnonzero(reason == ""):
        twist = params.jacobian(robot, q[k], e, rate)[:, active]
        with np.errstate(all="ignore"):
            pred = predict_images(robot, setup.rig, setup.object_points, R, p, q[k], twist)
        seen = _visible_rows(estimator.factor, pred)
        Hk = np.zeros((2 * int(seen.sum()), L.dim + active.size))
        Hk[:, :L.dim] = (pred.H_pose[seen] @ F).reshape(-1, L.dim) * scale
        Hk[:, L.dim:] = pred.H_link[seen].reshape(-1, active.size) * scale
        if not Hk.size:
            reason[k] = TOO_FEW_VISIBLE
        elif not np.isfinite(Hk).all():
            reason[k] = JACOBIAN_NOT_FINITE
        blocks[k] = Hk
    rows = np.flatnonzero(reason == "")
    H = np.zeros((rows.size, max((blocks[k].shape[0] for k in rows), default=0),
                  L.dim + active.size))
    for j, k in enumerate(rows):
        H[j, :blocks[k].shape[0]] = blocks[k]
    return H


def _buffered_camera_problem(estimator, q: np.ndarray, reason: np.ndarray):
    """:func:`_camera_problem` before the first fit (module doc): the
    motion of the buffered frames' object poses, every parameter at zero
    error, the gauge the rank test finds in the buffered frames and the
    candidates together, its parameters at their prior conditioned on the
    buffered frames."""
    frames, poses = estimator.buffered()
    if len(frames) < MIN_BUFFERED:
        raise ValueError(f"suggest: a camera setup needs {MIN_BUFFERED} frames first, "
                         f"it has {len(frames)}: step more frames first")
    L, params, cfg = estimator.layout, estimator.params, estimator.cfg
    every, e = np.arange(params.size), np.zeros(params.size)
    ref = initial_motion(L, poses, [s.t for s in frames])
    _, J = stacked_jacobian(estimator.setup, L, ref, e, frames, params, estimator.noise)
    R, x, F = L.propagate(ref.R, ref.x, ref.t, estimator.setup.sample_interval)
    H = _camera_rows(estimator, q, reason, (R, x[L.p], F[:6]), every, e)
    ident = gauge(np.vstack([J, H.reshape(-1, J.shape[1])]), L, params,
                  cfg.identifiability_threshold, cfg.time_offset_std)
    active = np.array([k for k, n in enumerate(params.names) if ident.identifiable[n]],
                      dtype=int)
    cols = np.concatenate([np.arange(L.dim), L.dim + active])
    Jc = J[:, cols]
    P = np.linalg.inv(Jc.T @ Jc + np.diag(1.0 / initial_variances(L, params, cfg, active)))
    return H[:, :, cols], 0.5 * (P + P.T), L.dim + np.arange(active.size), active


def _camera_problem(estimator, q: np.ndarray, reason: np.ndarray):
    """``(H, P, links, active)`` of a camera estimator (module doc), H over
    the feasible rows only (``reason`` "", which it updates)."""
    if estimator.cfg.estimator != "full":
        raise ValueError("suggest: camera setups need the full estimator")
    if estimator.x is None:
        return _buffered_camera_problem(estimator, q, reason)
    ahead = copy.copy(estimator)               # predict rebinds its arrays: f is untouched
    ahead.predict(estimator.t + estimator.setup.sample_interval)
    L, active = ahead.layout, ahead.active
    e = np.zeros(ahead.params.size)
    e[active] = ahead.x[L.dim:]
    H = _camera_rows(ahead, q, reason, (ahead.R, ahead.x[L.p], np.eye(6, L.dim)), active, e)
    return H, ahead.P, L.dim + np.arange(active.size), active


def ready(estimator) -> bool:
    """Whether :func:`suggest` can plan for the estimator now: a device
    always, a camera setup's full estimator after its first fit or with
    ``MIN_BUFFERED`` frames buffered before it."""
    if hasattr(estimator.factor, "linearise"):
        return True
    if estimator.cfg.estimator != "full":
        return False
    return estimator.x is not None or len(estimator.buffered()[0]) >= MIN_BUFFERED


def suggest(estimator, candidates, k: int = 1, travel_weight: float = 0.0, *,
            limits=None, current=None, criterion: str = "information") -> Suggestion:
    """The ``k`` next-best of ``candidates`` (K, n) for an estimator (module
    doc) under ``criterion`` (:data:`CRITERIA`). ``travel_weight`` (the
    criterion's units, nats or normalised variance, per radian) trades the
    criterion against the Euclidean joint distance from the previous pick,
    the first from ``current`` (n,) (None: the first pick travels free).
    Reads the estimator, never changes it; a bad candidate row is
    infeasible."""
    if criterion not in CRITERIA:
        raise ValueError(f"suggest: criterion must be one of {CRITERIA}, got {criterion!r}")
    n = estimator.setup.robot.n
    q = np.array(candidates, dtype=float, ndmin=2)
    if q.ndim != 2 or q.shape[1] != n:
        raise ValueError(f"suggest: candidates must be (K, {n}) joint configurations, "
                         f"got shape {q.shape}")
    problem = _device_problem if hasattr(estimator.factor, "linearise") else _camera_problem
    reason = _joint_reasons(q, limits)
    H, P, links, active = problem(estimator, q, reason)
    ok = reason == ""
    rows = np.flatnonzero(ok)
    travel = None
    if travel_weight and rows.size:
        here = None if current is None else np.asarray(current, float)

        def travel(last):
            start = here if last is None else q[rows[last]]
            return 0.0 if start is None else \
                travel_weight * np.linalg.norm(q[rows] - start, axis=1)

    slots = np.arange(P.shape[0]) if links is None else links
    weights = None
    if criterion == "trace":
        weights = np.zeros(P.shape[0])
        weights[slots] = _prior_std(estimator)[active] ** -2.0
    picks, gains, covariances, P_after = greedy(H, P, k, travel, links, weights)
    names = estimator.names
    std = {names[i]: math.sqrt(v) for i, v in zip(active, np.diag(P_after)[slots])}
    variances = np.diagonal(covariances, axis1=1, axis2=2)[:, slots]
    tool = None if links is not None else _tool_rms(estimator, H, covariances)
    return Suggestion(_read_only(rows[picks]), _read_only(gains), MappingProxyType(std),
                      _read_only(ok), _read_only(np.sqrt(variances)),
                      None if tool is None else _read_only(tool), _read_only(reason.astype(str)))


def _prior_std(estimator) -> np.ndarray:
    """The prior 1-sigma of every parameter the estimator weighs its state with."""
    prior = getattr(estimator, "prior_std", None)
    return estimator.params.prior_std(estimator.cfg) if prior is None else prior


def _tool_rms(estimator, H: np.ndarray, covariances: np.ndarray) -> np.ndarray:
    """(k,) :attr:`Suggestion.predicted_tool_rms` from the whitened device
    Jacobians H (K, m, p) of the test set and the covariances after each pick."""
    if not H.shape[0]:
        return np.zeros(len(covariances))
    position = (H[:, -3:, :] * estimator.factor.sigmas(estimator.sigmas)[-3:, None]).reshape(
        -1, H.shape[2])
    G = position.T @ position / H.shape[0]
    return np.sqrt(np.einsum("kij,ij->k", covariances, G))
