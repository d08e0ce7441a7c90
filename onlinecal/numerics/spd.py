"""Solves with a symmetric positive-definite matrix: the innovation
covariance ``S`` of every EKF update through LAPACK ``potrf``/``potrs``
directly (at these sizes, 16-32, the argument checks of scipy's
``cho_factor``/``cho_solve`` wrappers take longer than the factorisation),
and a window fit's information matrix inverted in one compiled call."""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg.lapack import dpotrf, dpotrs

from .kernel_cache import loads_kernels
from .small_matrices import spd_inverse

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
    A = np.ascontiguousarray(A, dtype=float)
    if not np.all(np.diag(A) > 0):
        raise np.linalg.LinAlgError("information matrix with a non-positive diagonal")
    return _scaled_inverse(A)


@njit(cache=True, error_model="numpy", nogil=True)
def _scaled_inverse(A):
    """:func:`scaled_inverse` compiled (a window fit's solve, several a
    step; numpy's calls cost more than the arithmetic at these sizes)."""
    s = 1.0 / np.sqrt(np.diag(A).copy())
    D = np.outer(s, s)
    inv = spd_inverse(A * D) * D
    return 0.5 * (inv + inv.T)


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel here now, not in the
    step of a window fit's first solve."""
    _scaled_inverse(np.eye(2))
