"""The honest joint covariance of two cascaded filters (a "consider"
analysis, Schmidt 1966; Simon 2006, section 7.5).

Filter 2 (Kay's translation stage) evaluates its measurement at filter 1's
current estimate (the rotation stage), whose error is therefore common to
every filter-2 equation: treated as white per equation it would average out
and filter 2 would be overconfident by about the number of equations.
Filter 1 never sees filter 2's measurements. This class keeps the
covariance of the joint error ``[e1; e2]`` for whatever gains the two
filters use, in Joseph form (valid for any gain):

* a filter-1 update (``H = [H1, 0]``) with filter 1's gain ``K1``; filter 2
  follows with ``K2 = P21 H1^T S1^-1`` (the joint Kalman gain: the change
  of filter 1's estimate moves filter 2's estimate along their correlation,
  so filter 2 stays the solution of its equations at filter 1's *current*
  estimate);
* a filter-2 update (``H = [H21, H22]``) with filter 2's own gain and no
  change of filter 1 (the stages stay separate, as in the paper).

Both updates are computed blockwise (``P = [[A, B], [B^T, C]]``, numba
kernels, which the two-stage step calls from its own compiled step): the
joint matrix is never multiplied whole, and filter 1's block is filter 1's
own covariance. Each returns a new matrix, never writes into P.
``tests/test_two_stage_workspace.py`` checks them against the dense Joseph
form.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...numerics.small_matrices import mm, mm_sparse, mv, spd_inverse

__all__ = ["add2", "follow1", "innovation2", "joint_covariance", "nis2", "update2"]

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


@njit(**_JIT)
def follow1(P, F1, A, H1, K1, SI, R, T1, P1):
    """The joint covariance after a filter-1 step (predict with ``F1``, its
    predicted covariance ``A = F1 P11 F1^T + Q1`` as filter 1 computed it,
    update with gains ``[K1; K2]`` on ``[H1, 0]`` of noise R and innovation
    covariance ``SI^-1``, renormalisation ``T1``; ``P1`` filter 1's own
    covariance after it) and filter 2's gain K2 (module doc). ``P11``
    mirrors filter 1's own covariance, so A is filter 1's prediction.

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
    :func:`update2` take."""
    d1 = H21.shape[1]
    HP = mm(H21, P[:d1]) + mm(H22, P[d1:])
    return HP, _sym(mm(HP[:, :d1], H21.T) + mm(HP[:, d1:], H22.T) + R)


@njit(**_JIT)
def update2(P, HP, S, K2):
    """The joint covariance after a filter-2 update with gain ``[0; K2]``
    (``HP``, ``S`` of :func:`innovation2`): Joseph's ``P - K H P - (K H P)^T
    + K S K^T``, of which only the cross and filter-2 blocks change."""
    d1 = P.shape[0] - K2.shape[0]
    B_new = P[:d1, d1:] - mm(HP[:, :d1].T, K2.T)
    KHC = mm(K2, HP[:, d1:])                        # and its transpose
    C_new = P[d1:, d1:] - KHC - KHC.T + mm(mm(K2, S), K2.T)
    out = P.copy()
    out[:d1, d1:] = B_new
    out[d1:, :d1] = B_new.T
    out[d1:, d1:] = _sym(C_new)
    return out


@njit(**_JIT)
def nis2(S, y):
    """The NIS of a filter-2 innovation ``y`` in its covariance ``S``
    (:func:`innovation2`)."""
    return y @ mv(spd_inverse(S), y)
