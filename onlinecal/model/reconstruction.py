"""Object pose in the rig frame from one stereo frame: triangulation, then
absolute orientation (Horn 1987 / Kabsch) against the known object model,
with the first-order covariance of the pose propagated from the image noise
of the noise model (the paper's ``Q_c(k) N(k)`` term, eq. (28)). From one
frame of pixel cameras: the perspective-n-point pose of the camera that saw
the most points (OpenCV's SQPnP on its undistorted points), a starting
point for the estimators' maximum-likelihood fits over every camera.

The pose error is the left twist ``(delta, d)`` in the rig frame,
``H' = (I + [[delta x], d; 0, 0]) H`` (eq. (9), corrected in docs/model.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..numerics.finite import require_finite
from ..numerics.rotations import skew
from .cameras import CameraRig
from .noise import NoiseModel
from .stereo import StereoRig

__all__ = ["PoseMeasurement", "absolute_orientation", "pnp_pose",
           "reconstruct_pose"]

#: Relative second singular value below which seen points count as collinear.
COLLINEAR_TOL = 1e-6


@dataclass(frozen=True, eq=False)
class PoseMeasurement:
    """One reconstructed object pose.

    ``ok`` is False with ``reason`` one of ``too_few_points`` or
    ``behind_camera`` when no pose could be formed; ``pose`` and ``cov``
    are then None. ``points`` (P, 3) are the triangulated rig-frame points,
    NaN where not seen by both cameras; ``seen`` marks the points used.
    """

    ok: bool
    reason: str | None
    pose: np.ndarray | None
    cov: np.ndarray | None
    points: np.ndarray
    seen: np.ndarray


def absolute_orientation(model, measured) -> np.ndarray:
    """The rigid transform H minimising ``sum |measured_j - H model_j|^2`` (Kabsch).
    ``FloatingPointError`` if their cross-covariance overflows (``onlinecal.numerics.finite``)."""
    mc, Mc = model.mean(axis=0), measured.mean(axis=0)
    cross = (model - mc).T @ (measured - Mc)
    require_finite("absolute_orientation", cross)
    U, _, Vt = np.linalg.svd(cross)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = R, Mc - R @ mc
    return H


def reconstruct_pose(rig: StereoRig, object_points, uv_left, uv_right,
                     noise: NoiseModel | None = None) -> PoseMeasurement:
    """Reconstruct the object pose in the rig frame with its 6x6 covariance
    under the image noise ``noise`` (:class:`onlinecal.model.noise.NoiseModel`;
    None: the rig's own ``image_sigma``).

    ``object_points`` (P, 3) is the object model; ``uv_left``/``uv_right``
    (P, 2) its image points, NaN rows for points not seen. Needs at least
    three non-collinear points seen by both cameras, in front of both.

    Covariance: each triangulated point has ``C_j = sigma^2 J_j J_j^T``
    (``StereoRig.triangulate``); the pose twist is, to first order, the
    least-squares solution of ``e_j = -[X_j x] delta + d``, so
    ``cov = H^-1 (sum A_j^T C_j A_j) H^-1`` with ``A_j = [-[X_j x], I]``,
    ``H = sum A_j^T A_j``.
    """
    model = np.asarray(object_points, float)
    X, J = rig.triangulate(uv_left, uv_right)
    seen = np.all(np.isfinite(X), axis=1)
    if seen.sum() < 3:
        return PoseMeasurement(False, "too_few_points", None, None, X, seen)
    s = np.linalg.svd(model[seen] - model[seen].mean(axis=0), compute_uv=False)
    if s[1] <= COLLINEAR_TOL * s[0]:
        return PoseMeasurement(False, "too_few_points", None, None, X, seen)
    depths = rig.to_cameras(X[seen])[..., 2]
    if np.any(depths <= 0):
        return PoseMeasurement(False, "behind_camera", None, None, X, seen)
    H = absolute_orientation(model[seen], X[seen])
    fitted = model[seen] @ H[:3, :3].T + H[:3, 3]
    A = np.concatenate([-skew(fitted), np.broadcast_to(np.eye(3), fitted.shape + (3,))], axis=2)
    sigma = rig.image_sigma if noise is None else noise.sigma
    C = sigma ** 2 * np.einsum("pik,pjk->pij", J[seen], J[seen])
    Hinv = np.linalg.inv(np.einsum("pki,pkj->ij", A, A))
    cov = Hinv @ np.einsum("pki,pkl,plj->ij", A, C, A) @ Hinv
    return PoseMeasurement(True, None, H, 0.5 * (cov + cov.T), X, seen)


def pnp_pose(rig: CameraRig, object_points, pixels) -> np.ndarray | None:
    """The object pose in the rig frame from the camera of ``rig`` that saw
    the most points of ``pixels`` (C, P, 2) (NaN: not seen): its points are
    undistorted to normalised coordinates and posed by SQPnP (three or more
    non-collinear points). None when no camera saw three points or the pose
    puts a point behind that camera."""
    seen = np.all(np.isfinite(pixels), axis=-1)
    c = int(np.argmax(seen.sum(axis=1)))
    use = seen[c]
    model = np.asarray(object_points, float)[use]
    if use.sum() < 3 or np.linalg.svd(model - model.mean(0), compute_uv=False)[1] \
            <= COLLINEAR_TOL * np.abs(model).max():
        return None
    cam = rig.cameras[c]
    uv = pixels[c, use].reshape(-1, 1, 2)
    if cam.distortion == "equidistant":
        ab = cv2.fisheye.undistortPoints(uv, cam.matrix, cam.coefficients)
    else:
        ab = cv2.undistortPoints(uv, cam.matrix, cam.coefficients if cam.coefficients.size
                                 else None)
    ok, rvec, tvec = cv2.solvePnP(model, ab, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    if not ok:
        return None
    H = np.eye(4)
    H[:3, :3], H[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    if np.any(model @ H[2, :3] + H[2, 3] <= 0):
        return None
    return cam.pose @ H
