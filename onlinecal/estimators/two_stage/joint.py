"""The two stages as one extended Kalman filter, computed blockwise.

Filter 1 (the rotation stage) holds ``e1``, filter 2 (the translation
stage) ``e2``; ``P = [[A, B], [B^T, C]]`` is the covariance of ``[e1; e2]``,
and ``A`` is filter 1's own covariance. Before the switch only filter 1
runs; from the switch on both equations update both states with the
joint Kalman gain:

* eq. (33), ``H = [H1, 0]``: filter 1's own update (its gain ``K1`` is the
  joint gain's first block, ``A`` being its covariance) and filter 2
  following with ``K2 = B^T H1^T S1^-1`` (:func:`follow1`);
* eq. (38), ``H = [H21, H22]``: gain ``P H^T S^-1`` on both states
  (:func:`innovation2`, :func:`update2`). Eq. (38) is evaluated at filter
  1's k and theta/alpha, and its information corrects them: Kay's stage 2
  takes them as exact, and where rotations alone determine them poorly
  (the PUMA 560's wrist) the a/d solution moves far from linearly with
  their error (docs/accuracy.md).

The kernels are numba-compiled, and the two-stage step calls them from
its own compiled step; the joint matrix is multiplied whole only in the
eq. (38) update, whose gain has 3 columns. Each returns a new matrix and
never writes into P. ``tests/test_two_stage_workspace.py`` checks them
against the dense Kalman update of the joint matrix.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...numerics.small_matrices import mm, mm_sparse, mv

__all__ = ["add2", "condition_on_zero", "follow1", "innovation2", "joint_covariance", "nis2",
           "update2"]

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}


@njit(**_JIT)
def _sym(X):
    return 0.5 * (X + X.T)


def joint_covariance(P1, P2) -> np.ndarray:
    """The joint covariance of two independent errors (d1 + d2, d1 + d2)."""
    d1, d2 = P1.shape[0], P2.shape[0]
    P = np.zeros((d1 + d2, d1 + d2))
    P[:d1, :d1], P[d1:, d1:] = P1, P2
    return P


def condition_on_zero(x, P, slots):
    """``(x, P)`` given that the errors at ``slots`` are zero: the Gaussian's
    conditional, ``x - G x_s``, ``P - G P_s.``, ``G = P_.s P_ss^-1`` (a
    pinned error leaves the state without moving what the data determine)."""
    s = np.asarray(slots, np.int64)
    G = np.linalg.solve(P[np.ix_(s, s)], P[s, :]).T
    Pc = P - G @ P[s, :]
    return x - G @ x[s], 0.5 * (Pc + Pc.T)


@njit(**_JIT)
def follow1(P, F1, A, H1, K1, SI, R, T1, P1):
    """The joint covariance after a filter-1 step (predict with ``F1``, its
    predicted covariance ``A = F1 P11 F1^T + Q1`` as filter 1 computed it,
    update with gains ``[K1; K2]`` on ``[H1, 0]`` of noise R and innovation
    covariance ``SI^-1``, renormalisation ``T1``; ``P1`` filter 1's own
    covariance after it) and filter 2's gain K2 (module doc). ``P11`` is
    filter 1's own covariance, so A is filter 1's prediction.

    Joseph's ``P - K H P - (K H P)^T + K S K^T`` with ``H P = [H1 A, H1 B]``
    (B the predicted cross block) and ``S = H1 A H1^T + R``: every product
    has H1's few rows as one side, but the predict's and the
    renormalisation's, which skip the zeros of F1 and T1 (each the
    identity but for one block)."""
    d1 = F1.shape[0]
    B = mm_sparse(F1, P[:d1, d1:])
    HB, HA = mm(H1, B), mm(H1, A)
    K2 = mm(HB.T, SI)
    S = mm(HA, H1.T) + R
    B_new = B - mm(K1, HB) - mm(HA.T, K2.T) + mm(mm(K1, S), K2.T)
    KHB = mm(K2, HB)                                # the two middle terms are transposes
    C_new = P[d1:, d1:] + mm(mm(K2, S), K2.T) - KHB - KHB.T
    out = np.empty_like(P)
    out[:d1, :d1] = P1
    out[:d1, d1:] = mm_sparse(T1, B_new)
    out[d1:, :d1] = out[:d1, d1:].T
    out[d1:, d1:] = _sym(C_new)
    return out, K2


@njit(**_JIT)
def add2(P, q2):
    """The joint covariance after filter 2's process noise ``diag(q2)``."""
    out = P.copy()
    d1 = P.shape[0] - q2.size
    for i in range(q2.size):
        out[d1 + i, d1 + i] += q2[i]
    return out


@njit(**_JIT)
def innovation2(P, H21, H22, R):
    """``(H P, H P H^T + R)`` of a filter-2 equation, ``H = [H21, H22]``
    (both filters' errors and the noise): what :func:`nis2` and
    :func:`update2` take, S inverted once for both by their caller."""
    d1 = H21.shape[1]
    HP = mm(H21, P[:d1]) + mm(H22, P[d1:])
    return HP, _sym(mm(HP[:, :d1], H21.T) + mm(HP[:, d1:], H22.T) + R)


@njit(**_JIT)
def update2(P, HP, SI):
    """The joint Kalman update on a filter-2 equation (``HP`` of
    :func:`innovation2`, ``SI`` the inverse of its ``S``): ``(K, P - K H
    P)``, ``K = (H P)^T S^-1`` the gain on both states (its Joseph form ``P
    - K H P - (K H P)^T + K S K^T`` equals this at the optimal gain)."""
    K = mm(HP.T, SI)
    return K, _sym(P - mm(K, HP))


@njit(**_JIT)
def nis2(SI, y):
    """The NIS of a filter-2 innovation ``y``, ``SI`` the inverse of its
    covariance (:func:`innovation2`'s ``S``)."""
    return y @ mv(SI, y)
