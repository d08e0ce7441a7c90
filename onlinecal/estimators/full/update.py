"""The full-information filter's general measurement update (the module doc
of :mod:`.filter` gives the equations): the iterated EKF of the first
frames, and a frame whose gate drops points (:mod:`..gating`). A frame
within its gates past the iterated frames takes the compiled update
(:func:`onlinecal.estimators.ekf_kernels.gated_update`), which computes
the same.

The state is ``(R, x, P)``: the object attitude ``R`` with the attitude
error in ``x[:3]`` (0 between updates, folded into ``R`` after each), the
rest of the state, and its covariance.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ...numerics.rotations import exp_so3, log_so3
from ...numerics.spd import SPDFactor
from ..gating import gate_frame
from .variance import update_component

__all__ = ["Innovation", "UpdateOptions", "Updated", "general_update", "innovation_covariance"]


class Innovation(NamedTuple):
    """A frame linearised at a state: innovation ``y``, Jacobian rows ``H``
    and the points they come from (``seen``, a mask over the object's)."""

    y: np.ndarray
    H: np.ndarray
    seen: np.ndarray


class UpdateOptions(NamedTuple):
    """``r2``: the image noise's variance; ``iterations``: the IEKF's most
    (1: the plain EKF); ``gate_probability``: ``[filter]``'s; ``estimated``:
    whether the noise is estimated (the update's variance component is
    returned, :func:`.variance.update_component`)."""

    r2: float
    iterations: int
    gate_probability: float
    estimated: bool


class Updated(NamedTuple):
    """The state after an update, its frame NIS (the prior's innovation,
    over ``rows`` coordinates), the points the gate dropped and the ones
    used, and with an estimated noise the update's ``(squares,
    redundancy)`` (else None)."""

    R: np.ndarray
    x: np.ndarray
    P: np.ndarray
    nis: float
    rows: int
    dropped: int
    seen: np.ndarray
    variance: tuple | None


def innovation_covariance(H, P, r2):
    """``(P H^T, S = H P H^T + r2 I)``."""
    PHt = P @ H.T
    S = H @ PHt
    S.flat[::S.shape[0] + 1] += r2
    return PHt, S


def general_update(R0, x0, P, frame: Innovation, measure, gate_units,
                   options: UpdateOptions) -> Updated | str:
    """The (iterated) EKF update of the state ``(R0, x0, P)`` with ``frame``
    (its linearisation at that state), or a rejection reason.

    The frame's gate (:func:`..gating.gate_frame` over the row groups
    ``gate_units``) drops the points beyond it; each iteration after the
    first relinearises the points kept at the iterate (``measure(R, x,
    use) -> (y, H, seen, fault)``) and solves for the iterate's deviation
    from the prior in its tangent space; the covariance update is
    Joseph's."""
    y, H, seen = frame.y, frame.H, frame.seen.copy()
    r2 = options.r2
    PHt, S = innovation_covariance(H, P, r2)
    units = gate_units(y.size)
    gate = gate_frame(y, S, options.gate_probability, rows=units)
    if gate.reason:
        return gate.reason
    if not gate.keep.all():
        rows = np.sort(units[gate.keep].ravel())
        seen[seen] = gate.keep
        y, H, PHt, S = y[rows], H[rows], PHt[:, rows], S[np.ix_(rows, rows)]
    Ri, xi = R0, x0.copy()
    for it in range(options.iterations):
        if it:
            y, H, _, fault = measure(Ri, xi, seen)
            if fault:
                return fault
            PHt, S = innovation_covariance(H, P, r2)
        # deviation of the iterate from the prior, in the prior's tangent space
        dev = xi - x0
        if it:
            dev[:3] = log_so3(Ri @ R0.T)
        K = SPDFactor(S).solve(PHt.T).T
        innov = y + H @ dev if it else y
        K_innov = K @ innov
        delta = K_innov - (dev if it else 0.0)
        xn = xi + delta
        Rn = exp_so3(xn[:3]) @ Ri
        xn[:3] = 0.0
        step = np.abs(delta[:3]).max()
        Ri, xi = Rn, xn
        if it and step < 1e-10:
            break
    IKH = np.eye(P.shape[0]) - K @ H
    P = IKH @ P @ IKH.T + r2 * (K @ K.T)
    variance = update_component(innov, H, K, K_innov) if options.estimated else None
    return Updated(Ri, xi, np.ascontiguousarray(0.5 * (P + P.T)), gate.nis, y.size,
                   gate.dropped, seen, variance)
