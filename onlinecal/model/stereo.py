"""A calibrated stereo pair of pinhole cameras on the rig frame.

Camera frames: z along the optical axis, x right, y down; an image point is
``f * (x / z, y / z)`` with the principal point at 0, in image-plane units.
Camera poses are given in the rig frame (the frame ``A_{n+1}`` reaches).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import check_transform, invert
from .tables import pose_table

__all__ = ["StereoRig"]


@dataclass(frozen=True, eq=False)
class StereoRig:
    """Two pinhole cameras of one focal length with known poses in the rig frame.

    Attributes
    ----------
    focal_length : float
    left, right : (4, 4) arrays
        Pose of each camera frame in the rig frame.
    image_sigma : float
        Standard deviation of each image coordinate, image-plane units.
    """

    focal_length: float
    left: np.ndarray
    right: np.ndarray
    image_sigma: float

    def __post_init__(self):
        for name in ("focal_length", "image_sigma"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise SetupError(f"stereo.{name}: must be a positive finite number, got {v!r}")
        for name in ("left", "right"):
            T = check_transform(getattr(self, name), f"stereo.{name}")
            T.setflags(write=False)
            object.__setattr__(self, name, T)
        if np.linalg.norm(self.left[:3, 3] - self.right[:3, 3]) == 0:
            raise SetupError("stereo.left/right: the two cameras share one centre (zero baseline)")
        # Rig -> camera maps, stacked (2, 4, 4): the per-frame hot path uses them.
        object.__setattr__(self, "_to_camera", invert(np.stack([self.left, self.right])))

    #: its image points are in image-plane units (``Sample.uv_left``/``uv_right``)
    in_pixels = False

    def tables(self) -> dict:
        """The rig's ``setup.toml`` table, ``[stereo]``."""
        return {"stereo": {"focal_length": self.focal_length, "image_sigma": self.image_sigma,
                           "left": pose_table(self.left), "right": pose_table(self.right)}}

    def record(self) -> dict:
        """The rig's exact contents (arrays as given; a checkpoint's record)."""
        return {"stereo": {"focal_length": self.focal_length, "image_sigma": self.image_sigma,
                           "left": self.left, "right": self.right}}

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.left[:3, 3] - self.right[:3, 3]))

    def to_cameras(self, X_rig) -> np.ndarray:
        """Points (..., 3) in the rig frame -> (2, ..., 3) in the left/right camera frames."""
        X = np.asarray(X_rig, dtype=float)
        W = self._to_camera
        return (np.einsum("cij,...j->c...i", W[:, :3, :3], X)
                + W[:, None, :3, 3].reshape((2,) + (1,) * (X.ndim - 1) + (3,)))

    def project(self, X_rig) -> np.ndarray:
        """Image points of rig-frame points: (..., 3) -> (2, ..., 2), left then right."""
        Y = self.to_cameras(X_rig)
        return self.focal_length * Y[..., :2] / Y[..., 2:3]

    def project_cameras(self, Y) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (2, ..., 3) -> image points (2, ..., 2) and
        ``d uv / d Y = (1 / Y_z) [[f, 0, -u], [0, f, -v]]`` (2, ..., 2, 3)
        (:meth:`onlinecal.model.cameras.CameraRig.project_cameras` of two
        undistorted cameras, principal point 0)."""
        f = self.focal_length
        z = Y[..., 2]
        uv = f * Y[..., :2] / z[..., None]
        D = np.zeros(Y.shape[:-1] + (2, 3))
        D[..., 0, 0] = D[..., 1, 1] = f / z
        D[..., :, 2] = -uv / z[..., None]
        return uv, D

    def triangulate(self, uv_left, uv_right) -> tuple[np.ndarray, np.ndarray]:
        """Triangulate P points seen by both cameras (linear least squares).

        Each camera gives two linear constraints on the rig-frame point X:
        ``(f r1 - u r3) . (X - C) = 0`` and ``(f r2 - v r3) . (X - C) = 0``
        (r_k the camera axes, C its centre, in the rig frame); the four rows
        are solved in the least-squares sense. Exact on noise-free data.

        Returns ``X`` (P, 3) and ``J`` (P, 3, 4) = dX / d(u_l, v_l, u_r, v_r),
        from the normal equations ``N dX = a_j z_j - r3 res_j`` (row j's
        coefficient a_j, depth z_j and residual res_j). Points with a
        non-finite coordinate come back as NaN.
        """
        uv = np.stack([np.asarray(uv_left, float), np.asarray(uv_right, float)])  # (2, P, 2)
        P = uv.shape[1]
        X = np.full((P, 3), np.nan)
        J = np.full((P, 3, 4), np.nan)
        good = np.all(np.isfinite(uv), axis=(0, 2))
        if not good.any():
            return X, J
        uv = uv[:, good]
        f = self.focal_length
        cams = np.stack([self.left, self.right])
        axes = np.swapaxes(cams[:, :3, :3], 1, 2)          # (2, 3 rows r1 r2 r3, 3)
        centres = cams[:, :3, 3]                            # (2, 3)
        # a[c, p, k] = f r_k - uv[c, p, k] r3, k in (u, v)
        a = f * axes[:, None, :2, :] - uv[..., :, None] * axes[:, None, 2:3, :]   # (2,P,2,3)
        b = np.einsum("cpki,ci->cpk", a, centres)
        Ag = np.swapaxes(a, 0, 1).reshape(-1, 4, 3)         # (Pg, 4, 3)
        Bg = np.swapaxes(b, 0, 1).reshape(-1, 4)
        N = np.einsum("pri,prj->pij", Ag, Ag)
        Ninv = np.linalg.inv(N)
        Xg = np.einsum("pij,pj->pi", Ninv, np.einsum("pri,pr->pi", Ag, Bg))
        res = Bg - np.einsum("pri,pi->pr", Ag, Xg)          # (Pg, 4)
        r3 = np.repeat(axes[:, 2, :], 2, axis=0)            # (4, 3) row -> camera optical axis
        C = np.repeat(centres, 2, axis=0)                   # (4, 3)
        depth = np.einsum("ri,pri->pr", r3, Xg[:, None, :] - C[None])            # (Pg, 4)
        rhs = Ag * depth[..., None] - r3[None] * res[..., None]                  # (Pg, 4, 3)
        X[good] = Xg
        J[good] = np.einsum("pij,prj->pir", Ninv, rhs)
        return X, J
