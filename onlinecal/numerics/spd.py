"""Solves with a symmetric positive-definite matrix (the innovation
covariance ``S`` of every EKF update) through LAPACK ``potrf``/``potrs``
directly: at these sizes (16-32) the argument checks of scipy's
``cho_factor``/``cho_solve`` wrappers take longer than the factorisation."""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dpotrf, dpotrs

__all__ = ["SPDFactor"]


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
