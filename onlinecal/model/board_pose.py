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

__all__ = ["BoardPose", "board_pose"]

#: Gauss-Newton iterations at most, and the step (rad, or length over the
#: board's distance) below which the fit has converged
ITERATIONS, CONVERGED = 20, 1e-12


@dataclass(frozen=True, eq=False)
class BoardPose:
    """One frame's board pose in the camera: ``pose`` (4, 4), its ``cov``
    (6, 6; rotation first, module doc), the whitened squared residual
    ``chi2`` of the fit and its degrees of freedom ``dof`` (2 per corner
    less 6)."""

    pose: np.ndarray
    cov: np.ndarray
    chi2: float
    dof: int


def _pixels_and_jacobian(camera: Camera, points, R, t):
    """The corners' predicted pixels (P, 2) and their Jacobian (P, 2, 6)
    over the pose error ``(delta, d)`` (module doc)."""
    Rp = points @ R.T
    uv, J = camera.project(Rp + t)
    A = np.concatenate([-skew(Rp), np.broadcast_to(np.eye(3), Rp.shape + (3,))], axis=2)
    return uv, J @ A


def board_pose(camera: Camera, points, pixels, sigma) -> BoardPose | None:
    """The maximum-likelihood pose of the board whose object ``points`` (P,
    3) the ``camera`` (its own frame) saw at ``pixels`` (P, 2; NaN: not
    seen), each corner with the 1-sigma ``sigma`` (scalar or (P,)) per
    coordinate, with its covariance (module doc); None when PnP finds no
    pose (fewer than four corners, collinear ones, or one behind the
    camera)."""
    pixels = np.asarray(pixels, float)
    seen = np.all(np.isfinite(pixels), axis=-1)
    if seen.sum() < 4:
        return None
    local = dataclasses.replace(camera, pose=np.eye(4))
    start = pnp_pose(CameraRig((local,), 1.0), points, pixels[None])
    if start is None:
        return None
    P = np.asarray(points, float)[seen]
    uv = pixels[seen]
    w = 1.0 / np.broadcast_to(np.asarray(sigma, float), seen.shape)[seen]
    R, t = start[:3, :3].copy(), start[:3, 3].copy()
    for _ in range(ITERATIONS):
        pred, A = _pixels_and_jacobian(local, P, R, t)
        r = ((uv - pred) * w[:, None]).ravel()
        Aw = (A * w[:, None, None]).reshape(-1, 6)
        step = np.linalg.lstsq(Aw, r, rcond=None)[0]
        R, t = exp_so3(step[:3]) @ R, t + step[3:]
        if np.abs(step[:3]).max() + np.abs(step[3:]).max() / np.linalg.norm(t) < CONVERGED:
            break
    pred, A = _pixels_and_jacobian(local, P, R, t)
    if np.any(P @ R[2] + t[2] <= 0):
        return None
    r = ((uv - pred) * w[:, None]).ravel()
    Aw = (A * w[:, None, None]).reshape(-1, 6)
    cov = np.linalg.inv(Aw.T @ Aw)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return BoardPose(T, 0.5 * (cov + cov.T), float(r @ r), 2 * int(seen.sum()) - 6)
