"""A board's pose in one camera from its corners, with the pose's
covariance under the corner noise: the measurement a camera fixed in the
world (eye-to-hand) or riding on the flange (eye-in-hand) gives of the
board, as a pose device's (:mod:`.devices`, docs/formats.md "Boards,
fixed cameras, flange poses").

The pose starts from the perspective-n-point solution
(:func:`.reconstruction.pnp_pose`) and is refined by Gauss-Newton to the
maximum-likelihood pose under independent Gaussian corner noise of 1-sigma
``sigma_j`` per pixel coordinate: the raw (distorted) corners against the
camera's projection of the board's points, never undistorted. The pose
error is the device factor's residual convention
(:class:`onlinecal.factors.device.DeviceFactor`): rotation first, a left
perturbation in the camera frame, then the translation, ``Z = [Exp(delta)
R, t + d]``. A board point ``p`` then moves in the camera by ``-[R p]x
delta + d``, which gives the whitened Jacobian ``A`` of the pixels and the
covariance ``(A^T A)^-1`` (first order; the Monte Carlo test of
tests/test_board_poses.py checks it).

A corner far off the fit (a drawing over the board, a corner taken for
its neighbour) would pull the pose and leave its covariance too small:
with a ``gate``, the corners whose whitened squared residual exceeds it
are dropped, the worst first, and the pose fitted again from the others
(until none exceeds it; at most ``MOST_DROPPED`` of the corners, so that a
stated noise far below the real one does not strip a frame, and at least
``MIN_CORNERS`` kept).

For a camera seeing a fixed board from the flange, or a board carried by
the arm, the board's pose in the camera is a function of the arm and the
two poses alone, so to first order this pose with its covariance carries
all that the frame's corners say about them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..numerics.rotations import exp_so3, skew
from .cameras import Camera, CameraRig
from .reconstruction import pnp_pose

__all__ = ["GATE", "MIN_CORNERS", "MOST_DROPPED", "BoardPose", "board_pose"]

#: Gauss-Newton iterations at most, and the step (rad, or length over the
#: board's distance) below which the fit has converged
ITERATIONS, CONVERGED = 20, 1e-12
#: the corner gate: chi-square(2) at 1 - 1e-4, the whitened squared
#: residual of one corner (two coordinates) a right model exceeds that rarely
GATE = 18.42
#: the fewest corners a pose is fitted from (a plane's homography needs 4)
MIN_CORNERS = 4
#: the largest share of a view's corners the gate drops
MOST_DROPPED = 0.25


@dataclass(frozen=True, eq=False)
class BoardPose:
    """One frame's board pose in the camera: ``pose`` (4, 4), its ``cov``
    (6, 6; rotation first, module doc), the whitened squared residual
    ``chi2`` of the fit and its degrees of freedom ``dof`` (2 per corner
    used less 6); ``dropped`` the corners the gate left out."""

    pose: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int
    dropped: int = 0


def _pixels_and_jacobian(camera: Camera, points, R, t):
    """The corners' predicted pixels (P, 2) and their Jacobian (P, 2, 6)
    over the pose error ``(delta, d)`` (module doc)."""
    Rp = points @ R.T
    uv, J = camera.project(Rp + t)
    A = np.concatenate([-skew(Rp), np.broadcast_to(np.eye(3), Rp.shape + (3,))], axis=2)
    return uv, J @ A


def board_pose(camera: Camera, points, pixels, sigma,
               gate: float | None = None) -> BoardPose | None:
    """The maximum-likelihood pose of the board whose object ``points`` (P,
    3) the ``camera`` (its own frame) saw at ``pixels`` (P, 2; NaN: not
    seen), each corner with the 1-sigma ``sigma`` (scalar or (P,)) per
    coordinate, with its covariance (module doc); with a ``gate`` (e.g.
    ``GATE``), without the corners beyond it. None when PnP finds no pose
    (fewer than ``MIN_CORNERS`` corners, collinear ones, or one behind the
    camera)."""
    pixels = np.asarray(pixels, float)
    seen = np.all(np.isfinite(pixels), axis=-1)
    if seen.sum() < MIN_CORNERS:
        return None
    local = dataclasses.replace(camera, pose=np.eye(4))
    start = pnp_pose(CameraRig((local,), 1.0), points, pixels[None])
    if start is None:
        return None
    sigma = np.broadcast_to(np.asarray(sigma, float), seen.shape)
    fit, dropped = _fitted(local, points, pixels, sigma, seen, start), 0
    most = min(int(MOST_DROPPED * seen.sum()), int(seen.sum()) - MIN_CORNERS)
    while gate is not None and fit is not None and dropped < most:
        worst = np.argmax(np.where(seen, fit[1], -np.inf))
        if fit[1][worst] <= gate:
            break
        seen = seen.copy()
        seen[worst] = False         # the worst first: one blunder pulls its neighbours
        fit, dropped = _fitted(local, points, pixels, sigma, seen, fit[0]), dropped + 1
    return None if fit is None else dataclasses.replace(fit[2], dropped=dropped)


def _fitted(camera: Camera, points, pixels, sigma, seen, start):
    """``(pose, squared whitened residual per corner (P,), BoardPose)`` of
    the Gauss-Newton fit of the corners ``seen`` from ``start`` (module
    doc); None when it puts a corner behind the camera."""
    P = np.asarray(points, float)[seen]
    uv = pixels[seen]
    w = 1.0 / sigma[seen]
    R, t = start[:3, :3].copy(), start[:3, 3].copy()
    for _ in range(ITERATIONS):
        pred, A = _pixels_and_jacobian(camera, P, R, t)
        r = ((uv - pred) * w[:, None]).ravel()
        Aw = (A * w[:, None, None]).reshape(-1, 6)
        step = np.linalg.lstsq(Aw, r, rcond=None)[0]
        R, t = exp_so3(step[:3]) @ R, t + step[3:]
        if np.abs(step[:3]).max() + np.abs(step[3:]).max() / np.linalg.norm(t) < CONVERGED:
            break
    pred, A = _pixels_and_jacobian(camera, P, R, t)
    if np.any(P @ R[2] + t[2] <= 0):
        return None
    r = (uv - pred) * w[:, None]
    Aw = (A * w[:, None, None]).reshape(-1, 6)
    cov = np.linalg.inv(Aw.T @ Aw)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    each = np.zeros(seen.shape)
    each[seen] = (r ** 2).sum(axis=1)
    return T, each, BoardPose(T, 0.5 * (cov + cov.T), float(each.sum()),
                              2 * int(seen.sum()) - 6)
