"""The object's motion pattern: constant rotation (Kay eqs. (29)-(31), (34)-(37)),
constant precession (Young & Chellappa 1990) or a static object.

Object pose in the base frame, ``O(t) = (R(t), p(t))``, maps a model point
``x`` to ``R(t) x + p(t)``::

    R(t) = Exp([omega x] t) R0 Exp([omega_body x] t)
    p(t) = Exp([omega x] t) (p0 - c0) + c0 + b1 t + ... + bm t^m

``omega`` is in base coordinates, ``omega_body`` in object coordinates (zero
unless ``constant_precession``), ``c0`` the point of the rotation axis at
t = 0 nearest the object's feature centroid, ``p0`` the object-frame origin
at t = 0 and ``b1..bm`` the translation polynomial of the centre's path.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import SetupError

__all__ = ["MOTION_MODELS", "ObjectMotion"]

MOTION_MODELS = ("constant_rotation", "constant_precession", "static")


def _vec3(x, field) -> np.ndarray:
    v = np.asarray(x, dtype=float)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise SetupError(f"{field}: expected 3 finite numbers, got {x!r}")
    return v


@dataclass(frozen=True, eq=False)
class ObjectMotion:
    """A motion pattern of the class the calibrator estimates (see module doc)."""

    model: str
    omega: np.ndarray
    orientation0: np.ndarray
    position0: np.ndarray
    centre0: np.ndarray
    translation: np.ndarray          # (m, 3): b_1..b_m
    omega_body: np.ndarray

    @classmethod
    def create(cls, model, *, omega=(0, 0, 0), orientation0=(0, 0, 0, 1), position0=(0, 0, 0),
               centre0=None, translation=(), omega_body=(0, 0, 0), feature_centroid=None):
        """Validate and build. ``centre0`` defaults to ``position0`` (the axis
        through the object-frame origin); it is then replaced by the axis point
        nearest ``feature_centroid`` (base frame, t = 0) when that is given."""
        if model not in MOTION_MODELS:
            raise SetupError(f"motion.model: {model!r} is not one of {list(MOTION_MODELS)}")
        omega, position0 = _vec3(omega, "motion.omega"), _vec3(position0, "motion.position0")
        omega_body = _vec3(omega_body, "motion.omega_body")
        q0 = np.asarray(orientation0, float)
        if q0.shape != (4,) or not np.all(np.isfinite(q0)) or abs(np.linalg.norm(q0) - 1) > 1e-6:
            raise SetupError(f"motion.orientation0: expected a unit quaternion [x, y, z, w], "
                             f"got {orientation0!r}")
        b = np.asarray(translation, float).reshape(-1, 3) if len(translation) else np.zeros((0, 3))
        if not np.all(np.isfinite(b)):
            raise SetupError("motion.translation: coefficients must be finite")
        c0 = position0 if centre0 is None else _vec3(centre0, "motion.centre0")
        if model == "static" and (np.any(omega) or np.any(omega_body) or b.size):
            raise SetupError("motion: a static object has zero omega, omega_body and translation")
        if model != "constant_precession" and np.any(omega_body):
            raise SetupError(f"motion.omega_body: only constant_precession has a body rate, "
                             f"model is {model!r}")
        w2 = omega @ omega
        if feature_centroid is not None and w2 > 0:
            g = _vec3(feature_centroid, "feature centroid") - c0
            c0 = c0 + omega * (omega @ g) / w2
        return cls(model, omega, q0 / np.linalg.norm(q0), position0, c0, b, omega_body)

    @property
    def translation_degree(self) -> int:
        return self.translation.shape[0]

    def rotation(self, t) -> Rotation:
        """R(t) for scalar or (N,) times."""
        t = np.asarray(t, float)
        R = (Rotation.from_rotvec(np.multiply.outer(t, self.omega))
             * Rotation.from_quat(self.orientation0))
        if self.model == "constant_precession":
            R = R * Rotation.from_rotvec(np.multiply.outer(t, self.omega_body))
        return R

    def pose(self, t) -> np.ndarray:
        """Object pose(s) in the base frame: (4, 4) for scalar t, (N, 4, 4) for (N,)."""
        t = np.asarray(t, float)
        spin = Rotation.from_rotvec(np.multiply.outer(t, self.omega))
        p = spin.apply(self.position0 - self.centre0) + self.centre0
        for k, b in enumerate(self.translation, start=1):
            p = p + np.multiply.outer(t ** k, b)
        T = np.zeros(t.shape + (4, 4))
        T[..., :3, :3] = self.rotation(t).as_matrix()
        T[..., :3, 3] = p
        T[..., 3, 3] = 1.0
        return T

    def transformed(self, M) -> ObjectMotion:
        """The same motion seen from another base frame: ``O'(t) = M O(t)``.

        A constant rigid M maps the class onto itself: ``omega' = R_M omega``,
        ``R0' = R_M R0``, points map by M, translation vectors by ``R_M``.
        """
        M = np.asarray(M, float)
        R, t = M[:3, :3], M[:3, 3]
        q0 = (Rotation.from_matrix(R) * Rotation.from_quat(self.orientation0)).as_quat()
        return ObjectMotion(self.model, R @ self.omega, q0, R @ self.position0 + t,
                            R @ self.centre0 + t, self.translation @ R.T, self.omega_body.copy())

    def as_dict(self) -> dict:
        """The ``[motion]`` table of ``truth.toml`` / ``result.json``."""
        d = {"model": self.model, "omega": self.omega.tolist(),
             "orientation0": self.orientation0.tolist(), "position0": self.position0.tolist(),
             "centre0": self.centre0.tolist(), "translation": self.translation.tolist()}
        if self.model == "constant_precession":
            d["omega_body"] = self.omega_body.tolist()
        return d
