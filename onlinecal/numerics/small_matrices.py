"""Compiled dense linear algebra at the hot paths' sizes (3-40), for numba
kernels.

numba compiles ``@`` on arrays to a BLAS call and ``np.linalg.inv`` /
``solve`` to LAPACK with argument copies: a fixed cost per call many times
the arithmetic at these sizes; a nested-list ``np.array([[...]])`` literal
is built through lists. Plain loops here cost what the arithmetic costs.
Products of larger matrices (14 and up) stay BLAS calls in the kernels:
there BLAS wins.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["cholesky_into", "det3", "inv3", "matrix", "mm", "mm_into", "mm_sparse", "mv", "outer",
           "spd_inverse", "substitute"]

#: inlined into the calling kernel (numba IR): no call boundary, so the
#: arrays passed and returned are not reference-counted through atomic
#: increments (~a quarter of the two-stage step's compiled time before)
_JIT = {"cache": True, "error_model": "numpy", "nogil": True, "inline": "always"}


@njit(**_JIT)
def matrix(shape, values):
    """An array of ``shape`` filled row-major from a tuple of floats: numba
    builds a nested-list literal ``np.array([[...], ...])`` element by
    element through lists (~350 ns for a 4x3, against ~50 ns here)."""
    out = np.empty(shape)
    flat = out.reshape(-1)
    for i in range(len(values)):
        flat[i] = values[i]
    return out


@njit(**_JIT)
def mm(a, b):
    """``a @ b`` (small matrices: the loops beat a BLAS call below ~10x10)."""
    out = np.empty((a.shape[0], b.shape[1]))
    mm_into(a, b, out)
    return out


@njit(**_JIT)
def mm_into(a, b, out):
    """:func:`mm` into ``out`` (no allocation)."""
    n, k = a.shape
    m = b.shape[1]
    out[:] = 0.0
    for i in range(n):
        for l in range(k):
            x = a[i, l]
            for j in range(m):
                out[i, j] += x * b[l, j]


@njit(**_JIT)
def mm_sparse(a, b):
    """``a @ b`` skipping ``a``'s zero entries: for an ``a`` that is the
    identity but for a few rows (a transition that shifts a block, a
    renormalisation of a leading block) it costs ``b``'s size per nonzero,
    not a dense product."""
    n, k = a.shape
    m = b.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for l in range(k):
            x = a[i, l]
            if x != 0.0:
                for j in range(m):
                    out[i, j] += x * b[l, j]
    return out


@njit(**_JIT)
def mv(a, v):
    """``a @ v`` (matrix times vector), as :func:`mm`."""
    n, k = a.shape
    out = np.zeros(n)
    for i in range(n):
        acc = 0.0
        for l in range(k):
            acc += a[i, l] * v[l]
        out[i] = acc
    return out


@njit(**_JIT)
def outer(a, b):
    """``np.outer(a, b)`` of two vectors (numba's: ~300 ns at 4x4)."""
    out = np.empty((a.size, b.size))
    for i in range(a.size):
        for j in range(b.size):
            out[i, j] = a[i] * b[j]
    return out


@njit(**_JIT)
def det3(M) -> float:
    """Determinant of a 3x3 matrix (closed form; numba's ``np.linalg.det`` is a LAPACK LU)."""
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
            - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@njit(**_JIT)
def inv3(M):
    """Inverse of a 3x3 matrix by cofactors."""
    c = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            i1, i2, j1, j2 = (j + 1) % 3, (j + 2) % 3, (i + 1) % 3, (i + 2) % 3
            c[i, j] = M[i1, j1] * M[i2, j2] - M[i1, j2] * M[i2, j1]
    return c / (M[0, 0] * c[0, 0] + M[0, 1] * c[1, 0] + M[0, 2] * c[2, 0])


@njit(**_JIT)
def cholesky_into(A, L) -> bool:
    """Lower Cholesky factor of A into L (False unless A is positive definite)."""
    m = A.shape[0]
    for j in range(m):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:                     # also NaN
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, m):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return True


@njit(**_JIT)
def substitute(L, B, transposed):
    """``L^-1 B`` (forward substitution) or, ``transposed``, ``L^-T B``
    (backward), in place, for lower-triangular L and B (m, k)."""
    m, n = B.shape
    for step in range(m):
        i = m - 1 - step if transposed else step
        lo, hi = (i + 1, m) if transposed else (0, i)
        for k in range(lo, hi):
            f = L[k, i] if transposed else L[i, k]
            for j in range(n):
                B[i, j] -= f * B[k, j]
        f = 1.0 / L[i, i]
        for j in range(n):
            B[i, j] *= f


@njit(**_JIT)
def spd_inverse(S):
    """``S^-1`` of a symmetric positive-definite S, ``L^-T L^-1`` from its
    Cholesky factor L; ``np.linalg.LinAlgError`` unless S is positive
    definite (also for a NaN)."""
    m = S.shape[0]
    L = np.zeros((m, m))
    if not cholesky_into(S, L):
        raise np.linalg.LinAlgError("innovation covariance not positive definite")
    X = np.eye(m)
    substitute(L, X, False)
    substitute(L, X, True)
    return X
