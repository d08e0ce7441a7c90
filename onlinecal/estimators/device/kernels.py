"""The device filter's per-step arithmetic, compiled: the MAP solve of the
information with its variance-component update (:func:`solve_information`,
:meth:`.information.DeviceInformation._solve`) and the change test's
search of the last frames (:func:`find_jump`: the hypotheses of
:func:`onlinecal.estimators.change.jump_statistics` and the choice of
:func:`~onlinecal.estimators.change.best_jump`, its thresholds given).

Why compiled (numba): at 30-40 unknowns and ten frames of six rows the
arithmetic is a few hundred thousand multiply-adds, but as numpy calls
(per-frame products, cumulative sums, the masks of the choice) their
dispatch costs several times that. ``tests/test_device_kernels.py``
checks both kernels against their numpy references.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ...numerics.kernel_cache import loads_kernels
from ...numerics.small_matrices import spd_inverse

__all__ = ["find_jump", "solve_information"]


@njit(cache=True, error_model="numpy", nogil=True)
def solve_information(L, b, c, m, sigmas, unknown, precision):
    """``(x, P, sigmas)``: the MAP estimate and covariance of the information
    per noise group (``L`` (G, K, K), ``b`` (G, K), ``c`` (G,), rows ``m``
    (G,)) at the groups' ``sigmas`` (G,; a frame's own ``cov``'s group has
    1) and the prior ``precision`` (K,); with any group ``unknown`` (G,
    bools), one variance-component update of their sigmas first (``sigma
    *= sqrt(RSS / redundancy)``, :mod:`.fit`), then the solve at the new
    ones (returned)."""
    G, K = b.shape
    sigmas = sigmas.copy()
    estimate = unknown.any()
    x, P = np.empty(K), np.empty((K, K))
    for _ in range(2 if estimate else 1):
        A = np.diag(precision)
        rhs = np.zeros(K)
        w = np.empty(G)
        for g in range(G):
            w[g] = 1.0 / sigmas[g] ** 2
            A += w[g] * L[g]
            rhs += w[g] * b[g]
        Pi = spd_inverse(A)
        P = 0.5 * (Pi + Pi.T)
        x = P @ rhs
        if not estimate:
            break
        for g in range(G):
            if not unknown[g]:
                continue
            Lx = L[g] @ x
            rss = (c[g] - 2.0 * (b[g] @ x) + x @ Lx) * w[g]
            redundancy = m[g] - w[g] * np.sum(P * L[g])
            if redundancy > 0 and rss > 0:
                sigmas[g] = sigmas[g] * math.sqrt(rss / redundancy)
    return x, P, sigmas


@njit(cache=True, error_model="numpy", nogil=True)
def _hypotheses(H, y, weight, starts, x0, P, candidates):
    """``(l, size, std, shift, left)``, each (W, candidates): the jump
    hypotheses of :func:`onlinecal.estimators.change.jump_statistics` for
    the frames whose unweighted rows ``H`` (R, K), ``y`` (R,) are
    ``starts[i]:starts[i + 1]``, whitened by ``weight`` (R,), residuals at
    ``x0``."""
    W, K = starts.size - 1, x0.size
    A = H * weight[:, None]
    r = (y - H @ x0) * weight
    l, size, std, shift = (np.zeros((W, candidates)), np.zeros((W, candidates)),
                           np.empty((W, candidates)), np.zeros((W, candidates)))
    # from the newest frame back: G and M of the frames from onset i on, and
    # M's candidate columns through P, P M = sum_i (P A_i^T) A_i
    g, M, PM = np.zeros(K), np.zeros((K, K)), np.zeros((K, candidates))
    for i in range(W - 1, -1, -1):
        Ai = A[starts[i]:starts[i + 1]]
        g += Ai.T @ r[starts[i]:starts[i + 1]]
        M += Ai.T @ Ai
        PM += (P @ Ai.T) @ np.ascontiguousarray(Ai[:, :candidates])
        for j in range(candidates):
            diag = M[j, j]
            C = diag
            for a in range(K):
                C -= PM[a, j] * M[a, j]
            if C > 1e-9 * max(diag, 1e-300):
                size[i, j] = g[j] / C
                l[i, j] = g[j] ** 2 / C
                std[i, j] = 1.0 / math.sqrt(C)
                shift[i, j] = -PM[j, j] * size[i, j]
            else:
                std[i, j] = np.inf
    return l, size, std, shift, r @ r - l


@njit(cache=True, error_model="numpy", nogil=True)
def find_jump(H, y, weight, starts, x0, P, candidates, limit, threshold, confirm, separation):
    """``(onset, parameter, statistic, size, std, shift, separated)`` of the
    jump :func:`onlinecal.estimators.change.best_jump` picks among the
    hypotheses (:func:`_hypotheses`; ``limit`` its gate on what a jump
    leaves, ``threshold`` the test's on ``l``, ``confirm`` the frames a
    jump must change, ``separation`` the margin over every other
    parameter), onset -1 when none fires."""
    l, size, std, shift, left = _hypotheses(H, y, weight, starts, x0, P, candidates)
    W = l.shape[0]
    best, o, j = 0.0, 0, 0
    for a in range(W):
        for c in range(candidates):
            v = l[a, c] if (left[a, c] <= limit and W - a >= confirm) else 0.0
            if v > best:
                best, o, j = v, a, c
    if not best > threshold:
        return -1, 0, 0.0, 0.0, 0.0, 0.0, False
    runner_up = 0.0
    for c in range(candidates):
        if c != j:
            for a in range(W):
                runner_up = max(runner_up, l[a, c])
    return o, j, best, size[o, j], std[o, j], shift[o, j], best - runner_up >= separation


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels with the argument
    types of real calls."""
    K = 2
    eye = np.eye(K)
    solve_information(eye[None], np.zeros((1, K)), np.zeros(1), np.ones(1), np.ones(1),
                      np.ones(1, dtype=np.bool_), np.ones(K))
    find_jump(eye, np.zeros(K), np.ones(K), np.array([0, 1, 2]), np.zeros(K), eye, K, 1.0, 1.0,
              2, 1.0)
