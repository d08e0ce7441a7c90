"""The device factor's residuals and Jacobians, compiled: the model of
:meth:`onlinecal.factors.device.DeviceFactor.linearise` and
:meth:`~onlinecal.factors.device.DeviceFactor.residual` (its module doc)
in one kinematics pass a frame, on the shared compiled chain
(:mod:`onlinecal.numerics.chain_kernels`, its error twists as the camera
factors take them, :func:`onlinecal.factors.stereo_workspace._twists`).

Why compiled (numba): the device filter linearises five frames a step
(the new one and four relinearised), a few hundred multiply-adds each
spread over dozens of tiny arrays; as numpy calls their dispatch costs
tens of times the arithmetic. ``tests/test_device_kernels.py`` checks
the kernel against the numpy factor for both sensors, both measurement
kinds and both chain kinds.

Also the check that a measured pose is rigid (:func:`rigid`, every
frame's validation).

The arguments are constant arrays built once per factor
(:class:`DeviceArm`): the chain record, the nominal pose on the flange
``X`` and in the world ``W``, and the flags of the sensor's place and the
measurement's kind; the errors ``e`` are the factor's parameter vector
(link errors, ``X``'s six, ``W``'s six), one row a frame: the frames of
a change's earlier era see other values than the later ones.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

from ..numerics.chain_kernels import chain_frames, link_size
from ..numerics.kernel_cache import loads_kernels
from ..numerics.rotations import exp_vector, left_jacobian_vector, log_vector
from .stereo_workspace import _twists

__all__ = ["DeviceArm", "device_rows", "rigid"]


class DeviceArm(NamedTuple):
    """The constant arguments of :func:`device_rows` (module doc): ``chain``
    the arm's record, ``mount`` (4, 4) ``X``, ``world`` (4, 4) ``W``,
    ``flange`` the sensor on the flange (else in the world), ``pose`` a pose
    measurement (else a position)."""

    chain: np.ndarray
    mount: np.ndarray
    world: np.ndarray
    flange: bool
    pose: bool


@njit(cache=True, error_model="numpy", nogil=True)
def _perturbed(T, e):
    """``[Exp(e[:3]) R_T, t_T + e[3:]]`` of a (4, 4) pose and its six errors
    (``mount_with_error``, ``DeviceFactor.world_pose``)."""
    out = np.zeros((4, 4))
    out[:3, :3] = exp_vector(np.ascontiguousarray(e[:3])) @ np.ascontiguousarray(T[:3, :3])
    out[:3, 3] = T[:3, 3] + e[3:]
    out[3, 3] = 1.0
    return out


@njit(cache=True, error_model="numpy", nogil=True)
def _world_twists(W, jacobian, k, tau):
    """Rows ``k..k+5`` of ``tau`` (size, 6): the base-frame left twists
    ``(w, v)`` of the world pose ``W`` per unit of its errors: ``w = J_l
    dgamma``, ``v = dg + t_W x w``."""
    for j in range(6):
        tau[k + j, :] = 0.0
    for j in range(3):
        w0, w1, w2 = jacobian[0, j], jacobian[1, j], jacobian[2, j]
        tau[k + j, 0], tau[k + j, 1], tau[k + j, 2] = w0, w1, w2
        tau[k + j, 3] = W[1, 3] * w2 - W[2, 3] * w1
        tau[k + j, 4] = W[2, 3] * w0 - W[0, 3] * w2
        tau[k + j, 5] = W[0, 3] * w1 - W[1, 3] * w0
        tau[k + 3 + j, 3 + j] = 1.0


@njit(cache=True, error_model="numpy", nogil=True)
def _frame_rows(A, B, tau, sign, pose, z, r, H):
    """One frame's residual ``r`` (m,) and Jacobian ``H`` (m, size): the
    target ``Z = A^-1 B`` in the sensor frame, its rotation ``Log(R_z
    R_Z^T)`` and position residuals; per column the relative twist ``sign
    tau`` (target minus sensor) in the sensor frame, ``R_A^T w`` and ``R_A^T
    (v - t_B x w)``. ``z`` is the measured pose's 16 entries, row by row, or
    the position."""
    RZ, tZ = np.empty((3, 3)), np.empty(3)
    for i in range(3):
        tZ[i] = (A[0, i] * (B[0, 3] - A[0, 3]) + A[1, i] * (B[1, 3] - A[1, 3])
                 + A[2, i] * (B[2, 3] - A[2, 3]))
        for j in range(3):
            RZ[i, j] = A[0, i] * B[0, j] + A[1, i] * B[1, j] + A[2, i] * B[2, j]
    rows = 0
    if pose:
        D = np.empty((3, 3))
        for i in range(3):
            for j in range(3):
                D[i, j] = (z[4 * i] * RZ[j, 0] + z[4 * i + 1] * RZ[j, 1]
                           + z[4 * i + 2] * RZ[j, 2])
        r[:3] = log_vector(D)
        for i in range(3):
            r[3 + i] = z[4 * i + 3] - tZ[i]
        rows = 3
    else:
        for i in range(3):
            r[i] = z[i] - tZ[i]
    for c in range(tau.shape[0]):
        w0, w1, w2 = sign * tau[c, 0], sign * tau[c, 1], sign * tau[c, 2]
        u0 = sign * tau[c, 3] - (B[1, 3] * w2 - B[2, 3] * w1)
        u1 = sign * tau[c, 4] - (B[2, 3] * w0 - B[0, 3] * w2)
        u2 = sign * tau[c, 5] - (B[0, 3] * w1 - B[1, 3] * w0)
        for i in range(3):
            if pose:
                H[i, c] = A[0, i] * w0 + A[1, i] * w1 + A[2, i] * w2
            H[rows + i, c] = A[0, i] * u0 + A[1, i] * u1 + A[2, i] * u2


@njit(cache=True, error_model="numpy", nogil=True)
def device_rows(chain, mount, world, flange, pose, E, q, z):
    """``(r, H)``: residuals (N, m) and Jacobians (N, m, size) of the frames
    ``q`` (N, n), ``z`` (N, 16) poses (row by row) or (N, 3) positions, each
    at its errors ``E[i]`` (N, size) (module doc; rows as
    ``DeviceFactor.residual``, columns as ``DeviceFactor.linearise``)."""
    N, n = q.shape
    size = E.shape[1]
    links = link_size(chain, n)
    arm = links + 6
    columns = np.arange(arm)
    F, twists = np.empty((n + 2, 4, 4)), np.empty((n, 8, 3))
    delta, lin = np.empty((arm, 3)), np.empty((arm, 3))
    tau = np.empty((size, 6))
    m = 6 if pose else 3
    r, H = np.empty((N, m)), np.empty((N, m, size))
    sign = 1.0 if flange else -1.0         # tau is the world's twist less the arm's
    for f in range(N):
        e = E[f]
        X = _perturbed(mount, e[links:arm])
        W = _perturbed(world, e[arm:arm + 6])
        mount_jacobian = left_jacobian_vector(np.ascontiguousarray(e[links:links + 3]))
        _world_twists(W, left_jacobian_vector(np.ascontiguousarray(e[arm:arm + 3])), arm, tau)
        chain_frames(chain, np.ascontiguousarray(q[f]), e, X, F, twists)
        _twists(chain, F, twists, columns, n, mount_jacobian, delta, lin)
        for c in range(arm):
            for i in range(3):
                tau[c, i], tau[c, 3 + i] = -delta[c, i], -lin[c, i]
        T = F[n + 1]
        if flange:
            _frame_rows(T, W, tau, sign, pose, z[f], r[f], H[f])
        else:
            _frame_rows(W, T, tau, sign, pose, z[f], r[f], H[f])
    return r, H


@njit(cache=True, error_model="numpy", nogil=True)
def rigid(T) -> bool:
    """Whether the (4, 4) float ``T`` is a rigid transform: ``R^T R`` within
    ``np.allclose``'s tolerance of the identity (``1e-6 + 1e-5 |I|``), ``det
    R > 0``, last row exactly ``0 0 0 1`` (a NaN fails)."""
    for i in range(3):
        for j in range(3):
            v = T[0, i] * T[0, j] + T[1, i] * T[1, j] + T[2, i] * T[2, j]
            one = 1.0 if i == j else 0.0
            if not abs(v - one) <= 1e-6 + 1e-5 * one:
                return False
    det = (T[0, 0] * (T[1, 1] * T[2, 2] - T[1, 2] * T[2, 1])
           - T[0, 1] * (T[1, 0] * T[2, 2] - T[1, 2] * T[2, 0])
           + T[0, 2] * (T[1, 0] * T[2, 1] - T[1, 1] * T[2, 0]))
    return det > 0 and T[3, 0] == 0.0 and T[3, 1] == 0.0 and T[3, 2] == 0.0 and T[3, 3] == 1.0


@loads_kernels
def warm_up() -> None:
    """Compile (or load from numba's cache) the kernel for both chain kinds
    and both measurement kinds, with the argument types of real calls."""
    from ..numerics.chain_kernels import JOINTS, MDH, chain_record
    eye = np.eye(4)
    chains = (chain_record(MDH, par=np.zeros(4)),
              chain_record(JOINTS, origins=eye[None], axes=[[0.0, 0.0, 1.0]], prismatic=[0],
                           tip=eye))
    for chain in chains:
        size = (4 if chain[0] == MDH else 7) + 12
        for pose, z in ((True, eye.reshape(1, 16)), (False, np.zeros((1, 3)))):
            device_rows(chain, eye, eye, True, pose, np.zeros((1, size)), np.zeros((1, 1)), z)
    rigid(eye)
