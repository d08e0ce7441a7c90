"""Cameras in pixels: pinhole intrinsics with OpenCV's lens distortion
models, each camera posed in the rig frame (docs/model.md section 10,
docs/formats.md "Cameras").

Camera frame as OpenCV's: x right, y down, z along the optical axis. A
camera-frame point ``Y`` goes to normalised coordinates ``(a, b) = (Y_x,
Y_y) / Y_z``, through the distortion to ``(x', y')`` and to pixels ``u = fx
x' + cx``, ``v = fy y' + cy``. Distortions:

* ``"none"``: ``(x', y') = (a, b)``;
* ``"radtan"`` (OpenCV ``k1 k2 p1 p2 [k3]``): with ``r2 = a^2 + b^2`` and
  ``g = 1 + k1 r2 + k2 r2^2 + k3 r2^3``,
  ``x' = a g + 2 p1 a b + p2 (r2 + 2 a^2)``,
  ``y' = b g + p1 (r2 + 2 b^2) + 2 p2 a b``;
* ``"equidistant"`` (OpenCV fisheye ``k1..k4``): with ``r = |(a, b)|``,
  ``th = atan(r)`` and ``th_d = th (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8)``,
  ``(x', y') = (th_d / r) (a, b)``.

Data are never undistorted: the measurement model projects through the
distortion, so :meth:`Camera.project` returns the pixels with their
Jacobian w.r.t. the camera-frame point.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import SetupError
from ..numerics.rotations import check_transform, invert
from .tables import pose_table

__all__ = ["DISTORTIONS", "Camera", "CameraRig"]

#: distortion model -> the numbers of coefficients it accepts
DISTORTIONS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera: intrinsics in pixels, distortion, pose in the rig frame.

    ``width``, ``height``: the image size in pixels (0 when a calibration
    file does not give it).

    ``coefficients`` are OpenCV's, in its order (radtan ``k1 k2 p1 p2 [k3]``,
    equidistant ``k1 k2 k3 k4``); ``pose`` (4, 4) is the camera frame in the
    rig frame.
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: str
    coefficients: np.ndarray
    pose: np.ndarray

    def __post_init__(self):
        where = f"camera {self.name!r}"
        for key in ("fx", "fy"):
            v = getattr(self, key)
            if not (np.isfinite(v) and v > 0):
                raise SetupError(f"{where} {key}: must be a positive finite number, got {v!r}")
        for key in ("width", "height"):
            if int(getattr(self, key)) < 0:
                raise SetupError(f"{where} {key}: must be a positive integer (0: not known)")
        if not (np.isfinite(self.cx) and np.isfinite(self.cy)):
            raise SetupError(f"{where} cx/cy: must be finite numbers")
        if self.distortion not in DISTORTIONS:
            raise SetupError(f"{where} distortion: {self.distortion!r} is not one of "
                             f"{list(DISTORTIONS)}")
        k = np.array(self.coefficients, dtype=float).ravel()
        if k.size not in DISTORTIONS[self.distortion] or not np.all(np.isfinite(k)):
            raise SetupError(f"{where} coefficients: {self.distortion!r} takes "
                             f"{' or '.join(map(str, DISTORTIONS[self.distortion]))} finite "
                             f"coefficients, got {k.tolist()}")
        if self.distortion == "radtan" and k.size == 4:
            k = np.append(k, 0.0)
        k.setflags(write=False)
        object.__setattr__(self, "coefficients", k)
        T = check_transform(self.pose, f"{where} pose")
        T.setflags(write=False)
        object.__setattr__(self, "pose", T)

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, Y) -> tuple[np.ndarray, np.ndarray]:
        """Pixels of camera-frame points ``Y`` (..., 3): ``(uv (..., 2), J (..., 2, 3))``
        with ``J = d uv / d Y`` (analytic, module doc)."""
        Y = np.asarray(Y, dtype=float)
        inv_z = 1.0 / Y[..., 2]
        ab = Y[..., :2] * inv_z[..., None]
        xy, D = self._distort(ab)                           # D = d(x', y') / d(a, b)
        f = np.array([self.fx, self.fy])
        uv = xy * f + np.array([self.cx, self.cy])
        # d(a, b) / dY = (1 / z) [[1, 0, -a], [0, 1, -b]]
        N = np.zeros(Y.shape[:-1] + (2, 3))
        N[..., 0, 0] = N[..., 1, 1] = inv_z
        N[..., :, 2] = -ab * inv_z[..., None]
        return uv, f[:, None] * (D @ N)

    def normalised(self, uv, iterations: int = 20, tol: float = 1e-12) -> np.ndarray:
        """The normalised coordinates ``(a, b)`` (..., 2) whose projection is
        the pixels ``uv`` (..., 2): the distortion inverted by Newton's
        method on :meth:`_distort`, from the distorted coordinates (NaN where
        it does not converge to ``tol``, normalised units). For pixels taken
        apart from the data (a renderer's map, a line fitted to edge points),
        never for the measurements, which the model projects."""
        xy = (np.asarray(uv, dtype=float) - [self.cx, self.cy]) / [self.fx, self.fy]
        ab = xy.copy()
        for _ in range(iterations):
            d, D = self._distort(ab)
            r = d - xy
            if np.all(np.abs(r) <= tol):
                break
            det = D[..., 0, 0] * D[..., 1, 1] - D[..., 0, 1] * D[..., 1, 0]
            ab = ab - np.stack([D[..., 1, 1] * r[..., 0] - D[..., 0, 1] * r[..., 1],
                                D[..., 0, 0] * r[..., 1] - D[..., 1, 0] * r[..., 0]],
                               axis=-1) / det[..., None]
        return np.where(np.all(np.abs(self._distort(ab)[0] - xy) <= tol, axis=-1)[..., None],
                        ab, np.nan)

    def _distort(self, ab) -> tuple[np.ndarray, np.ndarray]:
        """``(x', y')`` and their Jacobian (..., 2, 2) w.r.t. ``(a, b)``."""
        a, b = ab[..., 0], ab[..., 1]
        D = np.zeros(ab.shape + (2,))
        if self.distortion == "none":
            D[..., 0, 0] = D[..., 1, 1] = 1.0
            return ab.copy(), D
        if self.distortion == "radtan":
            k1, k2, p1, p2, k3 = self.coefficients
            r2 = a * a + b * b
            g = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dg = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)        # dg / d(r2)
            x = a * g + 2.0 * p1 * a * b + p2 * (r2 + 2.0 * a * a)
            y = b * g + p1 * (r2 + 2.0 * b * b) + 2.0 * p2 * a * b
            D[..., 0, 0] = g + 2.0 * a * a * dg + 2.0 * p1 * b + 6.0 * p2 * a
            D[..., 0, 1] = 2.0 * a * b * dg + 2.0 * p1 * a + 2.0 * p2 * b
            D[..., 1, 0] = 2.0 * a * b * dg + 2.0 * p1 * a + 2.0 * p2 * b
            D[..., 1, 1] = g + 2.0 * b * b * dg + 6.0 * p1 * b + 2.0 * p2 * a
            return np.stack([x, y], axis=-1), D
        k1, k2, k3, k4 = self.coefficients
        r = np.hypot(a, b)
        th = np.arctan(r)
        t2 = th * th
        th_d = th * (1.0 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))
        dth_d = 1.0 + t2 * (3.0 * k1 + t2 * (5.0 * k2 + t2 * (7.0 * k3 + 9.0 * t2 * k4)))
        small = r < 1e-8                    # the on-axis limit: th_d / r -> 1, no slope
        rs = np.where(small, 1.0, r)
        s = np.where(small, 1.0, th_d / rs)
        # d s / d r / r, from d th / d r = 1 / (1 + r^2)
        ds = np.where(small, 0.0, (dth_d / (1.0 + rs * rs) - s) / (rs * rs))
        D[..., 0, 0] = s + a * a * ds
        D[..., 0, 1] = D[..., 1, 0] = a * b * ds
        D[..., 1, 1] = s + b * b * ds
        return ab * s[..., None], D


#: every field of a :class:`Camera`, in order (its record)
CAMERA_FIELDS = tuple(f.name for f in dataclasses.fields(Camera))


@dataclass(frozen=True, eq=False)
class CameraRig:
    """One or more cameras on the rig frame, in order, with the white noise
    ``image_sigma`` of each pixel coordinate (``[cameras] pixel_sigma``;
    None for ``"auto"``: the full estimator estimates it from the data)."""

    cameras: tuple
    image_sigma: float | None

    def __post_init__(self):
        if not self.cameras:
            raise SetupError("camera: at least one [[camera]] table is needed")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise SetupError(f"camera name: names must differ, got {names}")
        if self.image_sigma is not None and not (np.isfinite(self.image_sigma)
                                                 and self.image_sigma > 0):
            raise SetupError(f"cameras.pixel_sigma: must be a positive finite number, "
                             f"got {self.image_sigma!r}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        # Rig -> camera maps, stacked (C, 4, 4)
        object.__setattr__(self, "_to_camera",
                           invert(np.stack([c.pose for c in self.cameras])))

    def __len__(self) -> int:
        return len(self.cameras)

    #: its image points are raw pixel coordinates (``Sample.pixels``)
    in_pixels = True

    def tables(self) -> dict:
        """The rig's ``setup.toml`` tables: ``[cameras] pixel_sigma`` and a
        ``[[camera]]`` table per camera."""
        sigma = self.image_sigma
        return {"cameras": {"pixel_sigma": "auto" if sigma is None else sigma},
                "camera": [{"name": c.name, "width": c.width, "height": c.height, "fx": c.fx,
                            "fy": c.fy, "cx": c.cx, "cy": c.cy, "distortion": c.distortion,
                            "coefficients": c.coefficients.tolist(), **pose_table(c.pose)}
                           for c in self.cameras]}

    def record(self) -> dict:
        """The rig's exact contents (every field of each :class:`Camera`; a
        checkpoint's record)."""
        return {"cameras": {"pixel_sigma": self.image_sigma, "camera": [
            {k: getattr(c, k) for k in CAMERA_FIELDS} for c in self.cameras]}}

    def to_cameras(self, X_rig) -> np.ndarray:
        """Points (..., 3) in the rig frame -> (C, ..., 3) in each camera frame."""
        X = np.asarray(X_rig, dtype=float)
        W = self._to_camera
        return (np.einsum("cij,...j->c...i", W[:, :3, :3], X)
                + W[:, :3, 3].reshape((len(self),) + (1,) * (X.ndim - 1) + (3,)))

    def project_cameras(self, Y) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (C, ..., 3) -> pixels (C, ..., 2) and ``d uv / d Y``
        (C, ..., 2, 3), each camera through its own model."""
        out = [c.project(y) for c, y in zip(self.cameras, Y)]
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])

    def project(self, X_rig) -> np.ndarray:
        """Pixels of rig-frame points: (..., 3) -> (C, ..., 2)."""
        return self.project_cameras(self.to_cameras(X_rig))[0]
