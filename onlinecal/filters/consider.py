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
"""

from __future__ import annotations

import numpy as np

__all__ = ["JointCovariance", "joseph"]


def joseph(P, K, H, R) -> np.ndarray:
    """``(I - K H) P (I - K H)^T + K R K^T``, symmetrised."""
    A = np.eye(P.shape[0]) - K @ H
    out = A @ P @ A.T + K @ R @ K.T
    return 0.5 * (out + out.T)


class JointCovariance:
    """Covariance of ``[e1 (d1); e2 (d2)]``; ``P[:d1, :d1]`` mirrors filter 1's own."""

    def __init__(self, P1, P2):
        d1, d2 = P1.shape[0], P2.shape[0]
        self.d1 = d1
        self.P = np.zeros((d1 + d2, d1 + d2))
        self.P[:d1, :d1], self.P[d1:, d1:] = P1, P2

    def follow1(self, step, P1) -> np.ndarray:
        """A filter-1 step (:class:`.rotation_stage.StepMatrices`: predict,
        update, renormalisation); ``P1`` is filter 1's covariance after it.
        Returns filter 2's gain (module doc)."""
        d1, D = self.d1, self.P.shape[0]
        F, Q, T = np.eye(D), np.zeros((D, D)), np.eye(D)
        F[:d1, :d1], Q[:d1, :d1], T[:d1, :d1] = step.F, step.Q, step.T
        P = F @ self.P @ F.T + Q
        K2 = P[d1:, :d1] @ step.H.T @ step.SI
        H = np.hstack([step.H, np.zeros((step.H.shape[0], D - d1))])
        P = T @ joseph(P, np.vstack([step.K, K2]), H, step.R) @ T.T
        P[:d1, :d1] = P1                      # the same numbers, filter 1's own copy
        self.P = 0.5 * (P + P.T)
        return K2

    def add2(self, Q2):
        """Filter 2's process noise."""
        d1 = self.d1
        self.P[d1:, d1:] += Q2

    def innovation2(self, H21, H22, R2) -> np.ndarray:
        """Covariance of a filter-2 innovation: both stages' errors and the noise."""
        H = np.hstack([H21, H22])
        return H @ self.P @ H.T + R2

    def update2(self, H21, H22, K2, R2):
        """A filter-2 update with its gain K2; filter 1 is unchanged."""
        H = np.hstack([H21, H22])
        K = np.vstack([np.zeros((self.d1, K2.shape[1])), K2])
        self.P = joseph(self.P, K, H, R2)
