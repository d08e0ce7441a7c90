"""The arm of a log that gives the flange's pose per frame instead of the
joint angles (``samples.npz`` ``flange_pose``, docs/formats.md "Flange
poses instead of joints"): the arm is taken as exact, so it has no link
errors and only what hangs from it (the mount) and what stands in the
world are estimated, hand-eye calibration.

:class:`FlangePoseArm` stands in for a :class:`.kinematics.RobotModel`
wherever the estimators reach the arm: its "joint vector" is the flange
pose itself, six numbers ``(phi, p)``, the rotation vector and the
position of frame {n} in the base frame (:func:`flange_joints`), so the
flange pose is ``T_n = [Exp(phi), p]`` and ``fk`` is ``T_n`` followed by
the mount, exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import LogError
from .kinematics import mount_twist_jacobian, mount_with_error

__all__ = ["FLANGE_JOINTS", "FlangePoseArm", "flange_joints", "rigid_frames"]

#: the six numbers a flange pose is carried as (:func:`flange_joints`)
FLANGE_JOINTS = 6


def rigid_frames(T, tolerance: float = 1e-6) -> np.ndarray:
    """(N,) whether each of the (N, 4, 4) poses ``T`` is rigid: finite, a
    rotation to ``tolerance`` (``R^T R = I``, det +1) and last row 0 0 0 1."""
    T = np.asarray(T, float)
    R = T[:, :3, :3]
    finite = np.isfinite(T).all(axis=(1, 2))
    Rf = np.where(finite[:, None, None], R, np.eye(3))
    orthogonal = np.abs(np.swapaxes(Rf, -1, -2) @ Rf - np.eye(3)).max(axis=(1, 2)) <= tolerance
    bottom = np.all(np.where(finite[:, None], T[:, 3], 0.0) == [0.0, 0.0, 0.0, 1.0], axis=1)
    return finite & orthogonal & (np.linalg.det(Rf) > 0) & bottom


def flange_joints(flange_pose, where: str = "flange_pose") -> np.ndarray:
    """(N, 6) ``(phi, p)`` of the (N, 4, 4) flange poses (module doc);
    :class:`LogError` naming ``where`` and the first frame that is not a
    rigid transform."""
    T = np.asarray(flange_pose, float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise LogError(f"{where}: expected shape [N, 4, 4], got {list(T.shape)}")
    bad = np.flatnonzero(~rigid_frames(T))
    if bad.size:
        raise LogError(f"{where}: frame {bad[0]} is not a rigid transform (a rotation to 1e-6 "
                       f"and last row 0 0 0 1; {bad.size} such frames): give the flange pose "
                       "of frame {n} in the base frame")
    phi = Rotation.from_matrix(T[:, :3, :3]).as_rotvec() if len(T) else np.zeros((0, 3))
    return np.concatenate([phi, T[:, :3, 3]], axis=1)


@dataclass(frozen=True, eq=False)
class FlangePoseArm:
    """An exact arm whose joint vector is its flange pose (module doc), with
    ``mount`` (4, 4) in frame {n} and ``length`` the scale of its positions
    (the prior 1-sigma of a device pose's position: the arm's reach)."""

    mount: np.ndarray
    length: float = 1.0

    n = FLANGE_JOINTS
    parameter_names: tuple = ()
    parameter_groups: tuple = ()
    additive_errors = True
    offset_columns = slice(0, 0)

    def flange(self, q) -> np.ndarray:
        """(..., 4, 4) frame {n} of the joint vectors ``q`` (..., 6)."""
        q = np.asarray(q, float)
        T = np.zeros(q.shape[:-1] + (4, 4))
        T[..., :3, :3] = Rotation.from_rotvec(q[..., :3].reshape(-1, 3)).as_matrix().reshape(
            q.shape[:-1] + (3, 3))
        T[..., :3, 3] = q[..., 3:]
        T[..., 3, 3] = 1.0
        return T

    def fk(self, q) -> np.ndarray:
        """(..., 4, 4) the mounted frame: the flange pose, then the mount."""
        return self.flange(q) @ self.mount

    def frames(self, q) -> np.ndarray:
        """(..., 3, 4, 4): the base, frame {n} and the mounted frame."""
        T = self.flange(q)
        base = np.broadcast_to(np.eye(4), T.shape)
        return np.stack([base, T, T @ self.mount], axis=-3)

    def with_errors(self, errors) -> FlangePoseArm:
        """The arm itself: it has no link errors (``errors`` empty)."""
        if np.asarray(errors).size:
            raise ValueError("a flange-pose arm has no link errors")
        return self

    def with_mount(self, mount) -> FlangePoseArm:
        return FlangePoseArm(np.asarray(mount, float), self.length)

    def with_mount_error(self, error) -> FlangePoseArm:
        """The mount perturbed by ``error = (delta, d)`` in frame {n}
        (:func:`.kinematics.mount_with_error`)."""
        return self.with_mount(mount_with_error(self.mount, error))

    def error_jacobian(self, q, errors=None) -> np.ndarray:
        """(..., 6, 0): no link errors."""
        return np.zeros(np.shape(q)[:-1] + (6, 0))

    def mount_jacobian(self, q) -> np.ndarray:
        """The base-frame left twist of the mounted frame per unit mount error."""
        T = self.flange(q)
        return mount_twist_jacobian(T[..., :3, :3], (T @ self.mount)[..., :3, 3])

    def reach(self) -> float:
        return float(self.length + np.linalg.norm(self.mount[:3, 3]))

    def record(self) -> dict:
        return {"flange_poses": True, "mount": self.mount, "length": self.length}
