"""The per-frame EKF arithmetic, compiled. For the full-information filter:
the covariance prediction, the axis-gauge pseudo-measurement, and the
measurement update with its chi-square gate in the steady state, where every
frame is linearised once (Bar-Shalom et al. 2001, eqs. 5.2.3-11 and
5.2.3-18 (Joseph); gate 5.4.2)::

    S = H P H^T + r2 I,   nis = y^T S^-1 y,   K = P H^T S^-1,
    x+ = x + K y,   P+ = (I - K H) P (I - K H)^T + r2 K K^T

Why compiled (numba): at these sizes (m = 16-32 image coordinates, 20-40
states) the arithmetic is ~20 k multiply-adds; as numpy calls (products, a
Cholesky, two triangular solves, the per-point 4x4 gates) the dispatch
would cost many times that. The per-point gate here only *detects*
a point beyond it: deciding what to drop stays with
:func:`onlinecal.estimators.gating.gate_frame` (status ``POINT``), which the
caller runs on that rare frame. Non-finite arithmetic is a status, never a
NaN in the state.

For the two stages of Kay's calibrator: the textbook predict and Joseph
update (:func:`ekf_predict`, :func:`ekf_update`) that their compiled steps
call.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..numerics.codes import FRAME, NON_FINITE, OK, POINT
from ..numerics.kernel_cache import loads_kernels
from ..numerics.small_matrices import cholesky_into, mm, mm_sparse, mv, spd_inverse, substitute

__all__ = ["ekf_predict", "ekf_update", "gated_update",
           "pin_axis_gauge", "predict_covariance"]



@njit(cache=True, error_model="numpy", nogil=True)
def _squared_norm(b) -> float:
    """Sum of squares of a column vector (m, 1)."""
    total = 0.0
    for i in range(b.shape[0]):
        total += b[i, 0] * b[i, 0]
    return total


@njit(cache=True, error_model="numpy", nogil=True)
def _points_pass(S, y, gate) -> bool:
    """Every point's ``y_j^T S_jj^-1 y_j`` within ``gate`` (its four rows:
    u, v left at 2j, 2j + 1; right at 2m + 2j, 2m + 2j + 1)."""
    m = y.size // 4
    B, L, b = np.empty((4, 4)), np.zeros((4, 4)), np.empty((4, 1))
    for j in range(m):
        rows = (2 * j, 2 * j + 1, 2 * m + 2 * j, 2 * m + 2 * j + 1)
        for r in range(4):
            b[r, 0] = y[rows[r]]
            for c in range(4):
                B[r, c] = S[rows[r], rows[c]]
        if not cholesky_into(B, L):
            return False
        substitute(L, b, False)
        if not _squared_norm(b) <= gate:
            return False
    return True


@njit(cache=True, error_model="numpy", nogil=True)
def gated_update(P, H, y, r2, point_gate, frame_gate):
    """``(status, nis, dx, P+)`` for prior covariance P (d, d), Jacobian H
    (m, d), innovation y (m,), white measurement variance r2 and the chi-square
    thresholds of one point (4 dof) and of the frame (m dof). ``dx``/``P+``
    are meaningful only with status ``OK``; ``POINT``: a point is beyond its
    gate, ``FRAME``: the frame is, ``NON_FINITE``: S or the result is not finite
    (or S not positive definite)."""
    d, m = P.shape[0], y.size
    empty = (np.empty(0), np.empty((0, 0)))
    PHt = P @ np.ascontiguousarray(H.T)
    S = H @ PHt
    for i in range(m):
        S[i, i] += r2
    if not _points_pass(S, y, point_gate):
        return POINT, math.inf, empty[0], empty[1]
    L = np.zeros((m, m))
    if not cholesky_into(S, L):
        return NON_FINITE, math.inf, empty[0], empty[1]
    a = y.copy().reshape(m, 1)
    substitute(L, a, False)
    nis = _squared_norm(a)
    if not nis <= frame_gate:
        return FRAME, nis, empty[0], empty[1]
    Kt = np.ascontiguousarray(PHt.T)                      # (m, d): becomes S^-1 H P = K^T
    substitute(L, Kt, False)
    substitute(L, Kt, True)
    K = np.ascontiguousarray(Kt.T)
    dx = K @ y
    IKH = -(K @ H)
    for i in range(d):
        IKH[i, i] += 1.0
    Pn = IKH @ P @ np.ascontiguousarray(IKH.T) + r2 * (K @ Kt)
    Pn = 0.5 * (Pn + Pn.T)
    if not (np.isfinite(dx).all() and np.isfinite(Pn).all()):
        return NON_FINITE, nis, empty[0], empty[1]
    return OK, nis, dx, Pn


@njit(cache=True, error_model="numpy", nogil=True)
def predict_covariance(P, Fm, q):
    """``F P F^T + diag(q)`` for ``F = diag(Fm, I)``: the motion block (the
    first ``Fm.shape[0]`` states) propagates, the link errors stay
    (Bar-Shalom et al. 2001, eq. 5.2.3-5 with this F)."""
    m = Fm.shape[0]
    A = Fm @ np.ascontiguousarray(P[:m])                # Fm [P_mm P_ml]
    out = np.empty_like(P)
    top = np.ascontiguousarray(A[:, :m]) @ np.ascontiguousarray(Fm.T)
    out[:m, :m] = 0.5 * (top + top.T)
    out[:m, m:] = A[:, m:]
    out[m:, :m] = A[:, m:].T
    out[m:, m:] = P[m:, m:]
    for i in range(P.shape[0]):
        out[i, i] += q[i]
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def pin_axis_gauge(x, P, omega, u, r):
    """``(x+, P+)`` conditioned on ``h = a . u = 0`` with ``a = omega / |omega|``
    the axis at its estimate now, the states ``omega`` and ``u`` at those
    offsets, as a scalar measurement of the lever of variance r
    (:meth:`onlinecal.estimators.full.core.MotionEKF._fix_axis_gauge` says
    why). The axis is held where it is: the data determine omega, and a
    gradient in omega would, each time the pin is renewed after the axis
    has moved, measure an omega direction with the pseudo-measurement's
    near-perfect variance, information the data never gave (the links'
    1-sigmas it is correlated with halve in one update). Once the
    constraint's variance is within 2 r it is pinned and P is returned as it
    is: conditioning again every frame would shrink that variance like r / N,
    towards the rounding floor of P."""
    w, lever = x[omega:omega + 3], x[u:u + 3]
    norm = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if norm == 0.0:
        return x, P
    axis = w / norm
    h = axis[0] * lever[0] + axis[1] * lever[1] + axis[2] * lever[2]
    g = np.zeros(x.size)
    g[u:u + 3] = axis
    Pg = P @ g
    var = g @ Pg
    k = Pg / (var + r)
    xn = x - k * h
    if var <= 2 * r:
        return xn, P
    IKH = -np.outer(k, g)
    for i in range(x.size):
        IKH[i, i] += 1.0
    Pn = IKH @ P @ np.ascontiguousarray(IKH.T) + r * np.outer(k, k)
    return xn, 0.5 * (Pn + Pn.T)


@njit(cache=True, error_model="numpy", nogil=True)
def ekf_predict(x, P, F, Q):
    """The textbook EKF prediction with a given transition Jacobian F and
    process noise Q: ``(F x, F P F^T + Q)`` (Bar-Shalom et al. 2001, eqs.
    5.2.3-2, 5.2.3-5), as filterpy's ``ExtendedKalmanFilter.predict``;
    F's zero entries skipped (``F P F^T = F (F P)^T``, P symmetric: stage
    1's F is the identity but for a shift of one block)."""
    return mv(F, x), mm_sparse(F, mm_sparse(F, P).T) + Q


@njit(cache=True, error_model="numpy", nogil=True)
def ekf_update(x, P, H, y, R):
    """The textbook EKF update on the innovation ``y = z - h(x)`` with
    Jacobian H and noise R, Joseph form (Bar-Shalom et al. 2001, eqs.
    5.2.3-11 to 5.2.3-18), in filterpy's ``ExtendedKalmanFilter.update``
    order of operations::

        S = H P H^T + R,  K = P H^T S^-1,  x+ = x + K y,
        P+ = (I - K H) P (I - K H)^T + K R K^T

    Returns ``(x+, P+, K, S^-1)``, S^-1 by Cholesky
    (:func:`onlinecal.numerics.small_matrices.spd_inverse`: ``LinAlgError`` unless S
    is positive definite). For the few-row updates of the two-stage
    calibrator (3-4 rows, 12-42 states), where a filterpy call's Python
    dispatch costs far more than its arithmetic. The Joseph product is
    taken expanded, ``P - K H P - (K H P)^T + K S K^T`` (the same function
    of any gain K, symmetrised): every product then has a side of the few
    rows, where the factored form multiplies two d x d matrices twice."""
    PHt = mm(P, H.T)
    S = mm(H, PHt) + R
    SI = spd_inverse(S)
    K = mm(PHt, SI)
    KHP = mm(K, PHt.T)
    Pn = P - KHP - KHP.T + mm(mm(K, S), K.T)
    return x + mv(K, y), 0.5 * (Pn + Pn.T), K, SI


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel here now, so that a
    control loop's first frames do not wait for it."""
    P = np.eye(6)
    gated_update(P, np.zeros((4, 6)), np.zeros(4), 1.0, 1.0, 1.0)
    predict_covariance(P, np.eye(3), np.zeros(6))
    pin_axis_gauge(np.zeros(6), P, 0, 3, 1.0)
