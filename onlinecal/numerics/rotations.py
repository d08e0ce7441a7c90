"""Small rigid-body helpers shared by every layer.

Quaternions are Hamilton, scalar last ``[x, y, z, w]``, as
``scipy.spatial.transform.Rotation`` uses; a pose is a (4, 4) homogeneous
transform. The paper's Wertz quaternions (docs/model.md section 0) never appear
outside the two-stage estimator.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.spatial.transform import Rotation

from ..errors import SetupError

__all__ = [
    "check_transform",
    "cross_into",
    "exp_batch",
    "exp_so3",
    "exp_vector",
    "invert",
    "left_jacobian",
    "left_jacobian_vector",
    "log_batch",
    "log_so3",
    "log_vector",
    "skew",
    "transform",
    "transform_parts",
    "twist_between",
]


def skew(v) -> np.ndarray:
    """``[v x]``: the (..., 3, 3) cross-product matrix of (..., 3) vectors."""
    if np.shape(v) == (3,):
        x, y, z = float(v[0]), float(v[1]), float(v[2])
        return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape + (3,))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def transform(translation=(0.0, 0.0, 0.0), quaternion=(0.0, 0.0, 0.0, 1.0),
              field: str = "pose") -> np.ndarray:
    """A (4, 4) transform from a translation and an ``[x, y, z, w]`` quaternion.

    The quaternion must have unit norm to 1e-6 (it is then normalised);
    ``field`` names the input in the error message.
    """
    t = np.asarray(translation, dtype=float)
    qv = np.asarray(quaternion, dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise SetupError(f"{field}.translation: expected 3 finite numbers, got {translation!r}")
    if qv.shape != (4,) or not np.all(np.isfinite(qv)) or abs(np.linalg.norm(qv) - 1) > 1e-6:
        raise SetupError(f"{field}.quaternion: expected a unit quaternion [x, y, z, w], "
                         f"got {quaternion!r}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(qv).as_matrix()
    T[:3, 3] = t
    return T


def transform_parts(T) -> tuple[np.ndarray, np.ndarray]:
    """``(translation, quaternion [x, y, z, w])`` of a (4, 4) transform."""
    T = np.asarray(T, dtype=float)
    return T[:3, 3].copy(), Rotation.from_matrix(T[:3, :3]).as_quat()


def invert(T) -> np.ndarray:
    """Inverse of rigid (..., 4, 4) transforms."""
    T = np.asarray(T, dtype=float)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = R
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def check_transform(T, field: str) -> np.ndarray:
    """``T`` as a float (4, 4) rigid transform, or a SetupError naming ``field``."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise SetupError(f"{field}: expected a finite (4, 4) transform, got shape {T.shape}")
    R = T[:3, :3]
    if (np.abs(R.T @ R - np.eye(3)).max() > 1e-9 or np.linalg.det(R) < 0
            or np.abs(T[3] - [0, 0, 0, 1]).max() > 0):
        raise SetupError(f"{field}: not a rigid transform (rotation not orthonormal, "
                         "or last row not [0, 0, 0, 1])")
    return T.copy()


def twist_between(T_est, T_ref) -> np.ndarray:
    """The left twist ``xi = (delta, d)`` with ``T_est = Exp([xi]) T_ref``
    (the SE(3) logarithm of ``T_est T_ref^-1``), shape (..., 6).

    To first order ``T_est = (I + [[delta x], d; 0, 0]) T_ref``, the error
    model every Jacobian in onlinecal uses. The exact logarithm (not
    ``d = t_est - R_e t_ref``) matters for poses far from the origin: the
    second-order term ``[delta x]^2 t / 2`` would bias ``d``.
    """
    T_est, T_ref = np.asarray(T_est, float), np.asarray(T_ref, float)
    Re = T_est[..., :3, :3] @ np.swapaxes(T_ref[..., :3, :3], -1, -2)
    phi = Rotation.from_matrix(Re).as_rotvec()
    t = T_est[..., :3, 3] - np.einsum("...ij,...j->...i", Re, T_ref[..., :3, 3])
    theta = np.linalg.norm(phi, axis=-1)
    small = theta < 1e-4
    th = np.where(small, 1.0, theta)
    # V^-1 = I - [phi x]/2 + c [phi x]^2, c -> 1/12 as theta -> 0
    c = np.where(small, 1 / 12 + theta ** 2 / 720,
                 (1 - th * np.sin(th) / (2 * (1 - np.cos(th)))) / th ** 2)
    cross = np.cross(phi, t)
    rho = t - 0.5 * cross + c[..., None] * np.cross(phi, cross)
    return np.concatenate([phi, rho], axis=-1)


def exp_so3(phi) -> np.ndarray:
    """``Exp([phi x])`` of (..., 3) rotation vectors as (..., 3, 3) matrices."""
    phi = np.ascontiguousarray(phi, dtype=float)
    if phi.shape == (3,):
        return exp_vector(phi)
    return exp_batch(phi.reshape(-1, 3)).reshape(phi.shape[:-1] + (3, 3))


def log_so3(R) -> np.ndarray:
    """The rotation vector of a rotation matrix (``exp_so3``'s inverse, angle
    in [0, pi]), through its unit quaternion taken from the largest of its
    trace and diagonal (Shepperd's choice: accurate at every angle).
    ``Rotation.from_matrix`` computes the same, after an orthogonalisation
    and argument checks that the early window's steps cannot afford.
    (..., 3, 3) matrices give (..., 3) vectors."""
    R = np.ascontiguousarray(R, dtype=float)
    if R.shape == (3, 3):
        return log_vector(R)
    return log_batch(R.reshape(-1, 3, 3)).reshape(R.shape[:-1])


# The single-vector forms are compiled (numba): the filters' hot paths call
# them every frame, from Python (far cheaper than a scipy ``Rotation`` per
# vector) and from their own compiled kernels.

@njit(cache=True, error_model="numpy", nogil=True)
def cross_into(a, b, out) -> None:
    """``out = a x b`` of 3-vectors, for compiled kernels (no allocation)."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True, error_model="numpy", nogil=True)
def _rodrigues(phi, a: float, b: float) -> np.ndarray:
    """``I + a [phi x] + b [phi x]^2`` of one (3,) vector."""
    x, y, z = phi[0], phi[1], phi[2]
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    out = np.empty((3, 3))
    out[0, 0], out[0, 1], out[0, 2] = 1 - b * (yy + zz), b * xy - a * z, b * xz + a * y
    out[1, 0], out[1, 1], out[1, 2] = b * xy + a * z, 1 - b * (xx + zz), b * yz - a * x
    out[2, 0], out[2, 1], out[2, 2] = b * xz - a * y, b * yz + a * x, 1 - b * (xx + yy)
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def exp_vector(phi) -> np.ndarray:
    """``Exp([phi x])`` of one (3,) float vector: Rodrigues with
    ``(sin t / t, (1 - cos t) / t^2)``, t = |phi|; Taylor series below
    t = 1e-2 (truncation error < 1e-16 there, where the closed forms cancel)."""
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if t2 < 1e-4:
        return _rodrigues(phi, 1 - t2 / 6 * (1 - t2 / 20), 0.5 - t2 / 24 * (1 - t2 / 30))
    t = math.sqrt(t2)
    return _rodrigues(phi, math.sin(t) / t, (1 - math.cos(t)) / t2)


@njit(cache=True, error_model="numpy", nogil=True)
def exp_batch(phi) -> np.ndarray:
    """:func:`exp_so3` of (m, 3) float vectors."""
    out = np.empty((phi.shape[0], 3, 3))
    for k in range(phi.shape[0]):
        out[k] = exp_vector(phi[k])
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def log_vector(R) -> np.ndarray:
    """:func:`log_so3` of one (3, 3) float matrix."""
    d0, d1, d2 = R[0, 0], R[1, 1], R[2, 2]
    tr = d0 + d1 + d2
    v = np.empty(3)
    if tr >= max(d0, d1, d2):
        w = 0.5 * math.sqrt(1.0 + tr)
        v[0], v[1], v[2] = R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]
        v /= 4.0 * w
    else:
        i = 0 if d0 >= d1 and d0 >= d2 else (1 if d1 >= d2 else 2)
        j, k = (i + 1) % 3, (i + 2) % 3
        v[i] = 0.5 * math.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k])
        v[j] = (R[j, i] + R[i, j]) / (4.0 * v[i])
        v[k] = (R[k, i] + R[i, k]) / (4.0 * v[i])
        w = (R[k, j] - R[j, k]) / (4.0 * v[i])
    if w < 0:
        w, v = -w, -v
    s = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return v * (2.0 * math.atan2(s, w) / s if s > 1e-8 else 2.0 / w)


@njit(cache=True, error_model="numpy", nogil=True)
def log_batch(R) -> np.ndarray:
    """:func:`log_so3` of (m, 3, 3) float matrices."""
    out = np.empty((R.shape[0], 3))
    for k in range(R.shape[0]):
        out[k] = log_vector(R[k])
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def left_jacobian_vector(phi) -> np.ndarray:
    """:func:`left_jacobian` of one (3,) float vector (series to t^4 below
    t = 1e-2: error < 1e-17)."""
    t2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]
    if t2 < 1e-4:
        return _rodrigues(phi, 0.5 - t2 / 24 * (1 - t2 / 30), 1 / 6 - t2 / 120 * (1 - t2 / 42))
    t = math.sqrt(t2)
    return _rodrigues(phi, (1 - math.cos(t)) / t2, (t - math.sin(t)) / (t2 * t))


def left_jacobian(phi) -> np.ndarray:
    """Left Jacobian of SO(3): ``Exp(phi + e) = Exp(J_l(phi) e) Exp(phi)`` to first order.

    ``J_l = I + (1 - cos t) / t^2 [phi x] + (t - sin t) / t^3 [phi x]^2``, t = |phi|.
    """
    if np.shape(phi) == (3,):
        return left_jacobian_vector(np.ascontiguousarray(phi, dtype=float))
    phi = np.asarray(phi, float)
    t = np.linalg.norm(phi, axis=-1)[..., None, None]
    small = t < 1e-5
    ts = np.where(small, 1.0, t)
    a = np.where(small, 0.5 - t ** 2 / 24, (1 - np.cos(ts)) / ts ** 2)
    b = np.where(small, 1 / 6 - t ** 2 / 120, (ts - np.sin(ts)) / ts ** 3)
    S = skew(phi)
    return np.eye(3) + a * S + b * (S @ S)
