"""Solves with a symmetric positive-definite matrix (the innovation
covariance ``S`` of every EKF update) through LAPACK ``potrf``/``potrs``
directly: at these sizes (16-32) the argument checks of scipy's
``cho_factor``/``cho_solve`` wrappers take longer than the factorisation."""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["SPDFactor", "scaled_inverse"]


class SPDFactor:
    """Cholesky factor of ``S`` (upper, as ``cho_factor``); raises
    ``numpy.linalg.LinAlgError`` when S is not positive definite."""

    def __init__(self, S: np.ndarray):
        self._c, info = dpotrf(S, lower=0, clean=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"innovation covariance not positive definite "
                                        f"(potrf info {info})")

    def solve(self, B: np.ndarray) -> np.ndarray:
        """``S^-1 B`` for B of shape (m,) or (m, k)."""
        x, _ = dpotrs(self._c, B, lower=0)
        return x


def scaled_inverse(A: np.ndarray) -> np.ndarray:
    """The inverse of a symmetric positive-definite ``A`` through the
    Cholesky factor of its unit-diagonal scaling ``D A D``, ``D =
    diag(A)^-1/2``: an information matrix over radians, lengths and rates
    owes most of its condition number to those scales, which the scaling
    removes (a plain inverse of one over lever arms of 100 and angles of
    1e-4 returned negative variances). Symmetric; raises
    ``numpy.linalg.LinAlgError`` unless A is positive definite."""
    d = np.diag(A)
    if not np.all(d > 0):
        raise np.linalg.LinAlgError("information matrix with a non-positive diagonal")
    s = 1.0 / np.sqrt(d)
    inv = SPDFactor(A * np.outer(s, s)).solve(np.eye(d.size)) * np.outer(s, s)
    return 0.5 * (inv + inv.T)
