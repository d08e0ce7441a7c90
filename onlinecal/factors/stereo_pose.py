"""The early window's per-frame pose test (:mod:`..frame_check`) of a stereo
frame in compiled kernels: the triangulated points, the Kabsch start and
the Gauss-Newton pose fit through the nominal arm, each one kernel call.

It computes what :class:`onlinecal.estimators.frame_check.ReferencePoseTest` computes in numpy
(``tests/test_embedding.py`` checks it), in a few tens of microseconds
instead of most of a millisecond: as numpy calls, the dozens of tiny
arrays of a frame's triangulation and its pose fit cost their dispatch,
many times a filter step. The arm is chained once per fit (the joints are
fixed), and each Gauss-Newton iteration only projects the points
(:func:`.stereo_workspace._project`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..model.reconstruction import COLLINEAR_TOL
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.chain_kernels import chain_frames
from ..numerics.rotations import exp_vector
from ..numerics.small_matrices import cholesky_into, substitute
from .stereo_workspace import _project

__all__ = ["CONVERGED", "GAUSS_NEWTON_STEPS", "StereoPoseTest"]

#: Gauss-Newton iterations of a frame's pose fit
GAUSS_NEWTON_STEPS = 5
#: a pose step below this (radians, and relative to the position's scale)
#: ends the pose fit (its chi-square then moves by far less than the gate resolves)
CONVERGED = 1e-6


@njit(cache=True, error_model="numpy", nogil=True)
def _stereo_points(axes, centres, W, w, f, uv_left, uv_right):
    """``(X, front)``: each point's linear least-squares triangulation (P, 3)
    (``StereoRig.triangulate``; NaN unless seen in both images) and whether
    it is finite and in front of both cameras. ``axes[c, k]`` is camera c's
    k-th axis and ``centres[c]`` its centre in the rig frame; ``W``/``w``
    the rig -> camera maps."""
    P = uv_left.shape[0]
    X = np.full((P, 3), np.nan)
    front = np.zeros(P, dtype=np.bool_)
    N, b, a = np.empty((3, 3)), np.empty(3), np.empty(3)
    for j in range(P):
        if not (np.isfinite(uv_left[j, 0]) and np.isfinite(uv_left[j, 1])
                and np.isfinite(uv_right[j, 0]) and np.isfinite(uv_right[j, 1])):
            continue
        N[:] = 0.0
        b[:] = 0.0
        for c in range(2):
            uv = uv_left[j] if c == 0 else uv_right[j]
            for k in range(2):
                # a . (X - C) = 0 with a = f r_k - u_k r_3
                for i in range(3):
                    a[i] = f * axes[c, k, i] - uv[k] * axes[c, 2, i]
                ac = a[0] * centres[c, 0] + a[1] * centres[c, 1] + a[2] * centres[c, 2]
                for r in range(3):
                    b[r] += a[r] * ac
                    for s in range(3):
                        N[r, s] += a[r] * a[s]
        L = np.zeros((3, 3))
        if not cholesky_into(N, L):
            continue
        x = b.reshape(3, 1).copy()
        substitute(L, x, False)
        substitute(L, x, True)
        ok = True
        for c in range(2):
            depth = W[c, 2, 0] * x[0, 0] + W[c, 2, 1] * x[1, 0] + W[c, 2, 2] * x[2, 0] + w[c, 2]
            ok = ok and depth > 0.0
        X[j] = x[:, 0]
        front[j] = ok and np.isfinite(X[j]).all()
    return X, front


@njit(cache=True, error_model="numpy", nogil=True)
def _kabsch(model, measured):
    """``(R, t, ok)``: the rigid transform ``measured ~ R model + t``
    (``reconstruction.absolute_orientation``); not ok when the model points
    are collinear (``COLLINEAR_TOL``). ``FloatingPointError`` if their
    cross-covariance overflows, as there."""
    mc, Mc = np.zeros(3), np.zeros(3)
    m = model.shape[0]
    for j in range(m):
        mc += model[j]
        Mc += measured[j]
    mc /= m
    Mc /= m
    A, B = model - mc, measured - Mc
    sv = np.linalg.svd(A)[1]
    R = np.eye(3)
    if not sv[1] > COLLINEAR_TOL * sv[0]:
        return R, Mc, False
    cross = A.T @ B
    if not np.isfinite(cross).all():
        raise FloatingPointError("absolute_orientation: non-finite input to a LAPACK solve")
    U, _, Vt = np.linalg.svd(cross)
    V = Vt.T.copy()
    if np.linalg.det(V @ U.T) < 0:
        V[:, 2] = -V[:, 2]
    R = V @ U.T
    return R, Mc - R @ mc, True


@njit(cache=True, error_model="numpy", nogil=True)
def _pose_fit(chain, q, mount, W, w, f, points, X, z, use, sigma, steps, converged):
    """``(chi2, R, p, ok)``: the ML object pose (base frame) of the points
    ``use`` seen in both images ``z`` (2, P, 2) under noise ``sigma``,
    started at the Kabsch pose of their triangulated points ``X`` through
    the nominal arm at joints ``q``, and its chi-square (not ok: no pose,
    or a non-finite or singular fit; ``frame_check.ReferencePoseTest.fit``)."""
    n = q.size
    F = np.empty((n + 2, 4, 4))
    chain_frames(chain, q, np.zeros(7 * n), mount, F, np.empty((n, 8, 3)))
    T = F[n + 1]
    idx = np.flatnonzero(use)
    Rs, ts, ok = _kabsch(points[idx], X[idx])
    R, p = np.eye(3), np.zeros(3)
    if not ok:
        return np.inf, R, p, False
    R = np.ascontiguousarray(T[:3, :3]) @ Rs
    p = np.ascontiguousarray(T[:3, :3]) @ ts + T[:3, 3]
    scale, moved = 1.0 + np.abs(p).max(), np.inf
    P = points.shape[0]
    none = np.empty((0, 3))
    uv, depth, H = np.empty((2, P, 2)), np.empty((2, P)), np.zeros((2, P, 2, 6))
    A, g, L, chi2 = np.empty((6, 6)), np.empty((6, 1)), np.zeros((6, 6)), 0.0
    for it in range(steps + 1):
        _project(F, n, W, w, points, f, R, p, none, none, 6, uv, depth, H)
        A[:] = 0.0
        g[:] = 0.0
        chi2, finite = 0.0, True
        for c in range(2):
            for j in idx:
                for k in range(2):
                    r = (z[c, j, k] - uv[c, j, k]) / sigma
                    chi2 += r * r
                    row = H[c, j, k] / sigma
                    finite = finite and np.isfinite(r) and np.isfinite(row).all()
                    for a in range(6):
                        g[a, 0] += row[a] * r
                        for b in range(6):
                            A[a, b] += row[a] * row[b]
        if it == steps or moved < converged:
            break
        if not finite or not cholesky_into(A, L):
            return np.inf, R, p, False
        substitute(L, g, False)
        substitute(L, g, True)
        d = g[:, 0].copy()          # a C-contiguous vector: exp_vector keeps one signature
        R, p = exp_vector(d[:3]) @ R, p + d[3:]
        moved = np.abs(d[:3]).max() + np.abs(d[3:]).max() / scale
    if not math.isfinite(chi2):
        return np.inf, R, p, False
    return chi2, R, p, True


class StereoPoseTest:
    """The pose test's model of a stereo rig, compiled (the contract of
    :class:`onlinecal.estimators.frame_check.ReferencePoseTest`); built once
    per filter, loads its kernels when built."""

    def __init__(self, setup: Setup, workspace):
        rig = setup.rig
        cams = np.stack([rig.left, rig.right])
        self._axes = np.ascontiguousarray(np.swapaxes(cams[:, :3, :3], 1, 2))
        self._centres = np.ascontiguousarray(cams[:, :3, 3])
        self._ws = workspace
        P = workspace._points.shape[0]
        # compile (or load from numba's cache) now, not in a control loop's first frames
        self.fit(Sample(0.0, np.zeros(workspace.n), np.zeros((P, 2)), np.zeros((P, 2))),
                 np.zeros((2, P, 2)), None, np.ones(P, dtype=bool), 1.0,
                 self.points(Sample(0.0, np.zeros(workspace.n), np.ones((P, 2)),
                                    np.ones((P, 2))))[0])

    def points(self, s: Sample):
        """``(X, front)``: the frame's triangulated points and which are in
        front of both cameras."""
        ws = self._ws
        return _stereo_points(self._axes, self._centres, ws._W, ws._w, ws._focal_length,
                              np.ascontiguousarray(s.uv_left, dtype=float),
                              np.ascontiguousarray(s.uv_right, dtype=float))

    def fit(self, s: Sample, z, observed, use, sigma: float, X):
        """``(chi2, pose)`` of the points ``use`` (``ReferencePoseTest.fit``)."""
        ws = self._ws
        chi2, R, p, ok = _pose_fit(ws._chain, np.ascontiguousarray(s.q, dtype=float), ws._mount,
                                   ws._W, ws._w, ws._focal_length, ws._points, X,
                                   np.ascontiguousarray(z, dtype=float), use, float(sigma),
                                   GAUSS_NEWTON_STEPS, CONVERGED)
        if not ok:
            return np.inf, None
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p
        return chi2, pose
