"""A starting point for the motion from the first few frames, sign-free
(docs/model.md section 10): the frames' poses through the nominal arm, the
angular velocity from their averaged relative rotations (never the -omega
local minimum; for precession, a least-squares split of each relative rate
into the space and body rates), then the rotation-centre lever and the translation
polynomial from a linear least-squares fit of the positions (the structure
of Kay's eq. (38)); with an estimated image noise, the buffered frames
screened at their robust noise first."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numba import njit

from ...model.dynamics import MotionLayout, MotionPoint
from ...model.noise import NoiseModel
from ...numerics.finite import non_finite
from ...numerics.kernel_cache import loads_kernels
from ...numerics.rotations import exp_vector, log_vector
from ..frame_check import check_frame_pose, pose_residuals
from ..gating import threshold
from .variance import robust_sigma

__all__ = ["initial_motion", "screen_at_robust_noise"]


def initial_motion(layout: MotionLayout, poses: Sequence[np.ndarray], times) -> MotionPoint:
    """Motion state at the last frame's time, from the frames' object poses
    (4x4, base frame; their pose tests', ``frame_check.check_frame_pose``)
    at ``times``."""
    T = np.array(poses, dtype=float)
    t = np.array(times, dtype=float)
    x = np.zeros(layout.dim)
    x[layout.p] = T[0, :3, 3]
    if layout.rotating and len(poses) > 1:
        w, w_body, sol, finite = _rotating_start(
            np.ascontiguousarray(T[:, :3, :3]), np.ascontiguousarray(T[:, :3, 3]), t,
            layout.precessing, layout.degree)
        if not finite:
            raise non_finite("initial_motion")
        x[layout.omega] = w
        if layout.precessing:
            x[layout.omega_body] = w_body
        x[layout.u] = sol[:3]
        for i in range(1, layout.degree + 1):
            x[layout.b(i)] = sol[3 * i:3 * i + 3]
    R, x, _ = layout.propagate(T[0, :3, :3], x, t[0], t[-1] - t[0])
    return MotionPoint(t[-1], R, x)


def screen_at_robust_noise(setup, window, poses, gate_probability: float, pose_test):
    """``(noise, window, poses)`` at the first fit's start with an estimated
    noise: the robust noise of the buffered frames' pose-test residuals
    (:func:`.variance.robust_sigma`), and each frame's pose test again at
    it (``pose_test``, ``frame_check.check_frame_pose``): the points and
    frames it rejects leave the window. None (nothing changes) when there
    is no robust noise or it would leave fewer than two frames."""
    res = [pose_residuals(setup, s, T) for s, T in zip(window, poses)]
    sigma = robust_sigma(res, 6)
    if sigma is None:
        return None
    noise = NoiseModel(sigma, estimated=True)
    kept = []
    for s, T, r in zip(window, poses, res):
        # the pose fit does not depend on the noise: a frame within the
        # gate at the new noise stays as it is, only one beyond it is tested
        if r @ r <= sigma ** 2 * threshold(r.size - 6, gate_probability):
            kept.append((s, T))
            continue
        c, reason, _, pose = check_frame_pose(setup, s, gate_probability, noise, pose_test)
        if reason is None:
            kept.append((c, pose))
    if len(kept) < 2:
        return None
    return noise, [c for c, _ in kept], [pose for _, pose in kept]


@njit(cache=True, error_model="numpy", nogil=True)
def _rotating_start(R, p, t, precessing, degree):
    """``(omega, omega_body, sol, finite)`` at ``t[0]`` from the attitudes
    ``R`` (m, 3, 3) and positions ``p`` (m, 3) at ``t``: the rates (the
    body rate zero unless ``precessing``), ``sol`` the lever ``u`` then
    ``b_1 .. b_degree``, and whether the least-squares systems were finite
    (else the rest is not solved; LAPACK's least squares may never return
    on a non-finite input, ``numerics.finite``). Compiled: as numpy calls
    its small products cost a step's budget."""
    m = R.shape[0]
    w_body = np.zeros(3)
    sol = np.zeros(3 * (1 + degree))
    rel = np.empty((m - 1, 3))
    for k in range(m - 1):
        rel[k] = log_vector(R[k + 1] @ R[k].T) / (t[k + 1] - t[k])
    if precessing:
        # each relative rate is omega + R_k omega_body to first order
        A = np.zeros((3 * (m - 1), 6))
        for k in range(m - 1):
            A[3 * k:3 * k + 3, :3] = np.eye(3)
            A[3 * k:3 * k + 3, 3:] = R[k]
        b = rel.ravel().copy()
        if not (np.isfinite(A).all() and np.isfinite(b).all()):
            return np.zeros(3), w_body, sol, False
        rates = np.linalg.lstsq(A, b, rcond=1e-8)[0]
        w = rates[:3].copy()
        w_body = rates[3:].copy()
    else:
        w = np.zeros(3)
        for k in range(m - 1):
            w += rel[k]
        w /= m - 1
    A = np.zeros((3 * (m - 1), 3 * (1 + degree)))
    for k in range(1, m):
        dt = t[k] - t[0]
        A[3 * k - 3:3 * k, :3] = exp_vector(w * dt) - np.eye(3)
        for i in range(1, degree + 1):
            A[3 * k - 3:3 * k, 3 * i:3 * i + 3] = (t[k] ** i - t[0] ** i) * np.eye(3)
    b = (p[1:] - p[0]).ravel().copy()
    if not (np.isfinite(A).all() and np.isfinite(b).all()):
        return w, w_body, sol, False
    sol = np.linalg.lstsq(A, b, rcond=1e-8)[0]
    return w, w_body, sol, True


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the start's kernel now, for both
    rotating models, not in the step of the first fit."""
    R, p, t = np.tile(np.eye(3), (3, 1, 1)), np.zeros((3, 3)), np.arange(3.0)
    for precessing in (False, True):
        _rotating_start(R, p + t[:, None], t, precessing, 1)
