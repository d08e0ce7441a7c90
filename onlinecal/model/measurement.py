"""The image-point measurement model (docs/model.md section 10): the predicted
image coordinates of every feature point in both cameras, with their
Jacobians, GTSAM style — one function returning prediction and Jacobian;
its noise model (white, one ``sigma`` per coordinate) is
:class:`onlinecal.model.noise.NoiseModel`.

Perturbations (the conventions of the whole package):

* object pose ``(R, p)`` in the base frame: ``R' = Exp(dphi) R``, ``p' = p + dp``;
* kinematic errors: the rig frame moves by the left twist ``xi = J(q) de``
  (``ParameterSet.jacobian``, i.e. ``RobotModel.error_jacobian`` and, with
  an unknown mount, ``mount_jacobian``, at the arm the prediction uses).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..numerics.rotations import skew
from .cameras import CameraRig
from .kinematics import RobotModel
from .stereo import StereoRig

__all__ = ["ImagePrediction", "predict_images"]


@dataclass(frozen=True, eq=False)
class ImagePrediction:
    """``uv`` (C, P, 2): image points in each camera (stereo: left, right);
    ``depth`` (C, P) in each camera; ``H_pose`` (C, P, 2, 6) w.r.t. ``(dphi,
    dp)``; ``H_link`` (C, P, 2, k) w.r.t. the k estimated errors (``None``
    unless asked for)."""

    uv: np.ndarray
    depth: np.ndarray
    H_pose: np.ndarray
    H_link: np.ndarray | None


def predict_images(robot: RobotModel, rig: StereoRig | CameraRig, object_points, R, p, q,
                   twist_jacobian=None) -> ImagePrediction:
    """Predict the images of ``object_points`` (P, 3) at object pose (R, p)
    seen from joint angles q through ``robot`` (nominal + current errors).
    ``twist_jacobian`` (6, k): the rig twist per unit error of the estimated
    parameters at this q (``ParameterSet.jacobian``); ``H_link`` is its
    image (None when not given).

    Chain: ``X = R x + p`` (base), ``X_rig = T(q)^-1 X``, ``Y_c = W_c X_rig``
    (camera c), ``uv = f Y_xy / Y_z`` (stereo) or through camera c's
    intrinsics and distortion (:class:`onlinecal.model.cameras.Camera`). Derivatives::

        dX / (dphi, dp)      = [-[R x]x, I]
        dX_rig / xi          = R_T^T [[X]x, -I]
        duv / dY             = (1 / Y_z) [[f, 0, -u], [0, f, -v]]   (stereo;
                               ``Camera.project``'s Jacobian for pixels)
    """
    x = np.asarray(object_points, float)
    T = robot.fk(q)
    RT, tT = T[:3, :3], T[:3, 3]
    Rx = x @ R.T
    X = Rx + p                                             # (P, 3) base
    X_rig = (X - tT) @ RT                                  # R_T^T (X - t)
    W = rig._to_camera                                     # (C, 4, 4) rig -> camera
    Y = np.einsum("cij,pj->cpi", W[:, :3, :3], X_rig) + W[:, None, :3, 3]
    uv, D = rig.project_cameras(Y)                         # D = duv/dY, (C, P, 2, 3)
    DW = np.einsum("cpkj,cji->cpki", D, W[:, :3, :3])      # duv/dX_rig
    DB = DW @ RT.T                                         # duv/dX_base (R_T^T then inverse)
    H_pose = np.concatenate([np.einsum("cpki,pij->cpkj", DB, -skew(Rx)), DB], axis=-1)
    H_link = None
    if twist_jacobian is not None:
        # duv/dxi = DW R_T^T [[X]x, -I] = DB [[X]x, -I]
        G = np.concatenate([np.einsum("cpki,pij->cpkj", DB, skew(X)),
                            -np.broadcast_to(DB, DB.shape)], axis=-1)
        H_link = G @ twist_jacobian
    return ImagePrediction(uv, Y[..., 2], H_pose, H_link)
