"""The compiled kinematic chain of a modified-DH arm: its link frames and the
error twists of its parameters, shared by every compiled kernel that needs
forward kinematics (the camera factors' predictions and window-fit rows,
their pose test, the two-stage estimator's arm attitude).

Conventions are those of :class:`onlinecal.model.kinematics.RobotModel`
(docs/model.md section 2, Kay eq. (1)), which is the reference these
kernels are checked against (``tests/test_embedding.py``,
``tests/test_two_stage_workspace.py``): ``A_i = Rx(alpha_{i-1})
Tx(a_{i-1}) Rz(theta_i) Tz(d_i)``, parameters packed as ``par = [theta
offsets, alphas, a, d]`` (4n, nominal plus errors), error twists ``(delta,
d)`` on the left in base coordinates.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .rotations import cross_into

__all__ = ["mdh_frames", "mdh_link_twist", "mul4"]


@njit(cache=True, error_model="numpy", nogil=True)
def mul4(X, Y, out):
    """``out = X Y`` of homogeneous 4x4 transforms (last rows 0 0 0 1)."""
    for r in range(3):
        for c in range(4):
            out[r, c] = X[r, 0] * Y[0, c] + X[r, 1] * Y[1, c] + X[r, 2] * Y[2, c]
        out[r, 3] += X[r, 3]
    out[3, :3] = 0.0
    out[3, 3] = 1.0


@njit(cache=True, error_model="numpy", nogil=True)
def mdh_frames(par, q, mount, F):
    """``F[0..n]``: frames ``{0}..{n}`` of the arm ``par`` at joint angles
    ``q``; ``F[n+1]`` the rig frame ``F[n] mount``. ``F`` is (n + 2, 4, 4)."""
    n = q.size
    A = np.zeros((4, 4))
    A[3, 3] = 1.0
    F[0] = np.eye(4)
    for i in range(n):
        th = par[i] + q[i]
        al, a, d = par[n + i], par[2 * n + i], par[3 * n + i]
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        A[0, 0], A[0, 1], A[0, 3] = ct, -st, a
        A[1, 0], A[1, 1], A[1, 2], A[1, 3] = st * ca, ct * ca, -sa, -sa * d
        A[2, 0], A[2, 1], A[2, 2], A[2, 3] = st * sa, ct * sa, ca, ca * d
        mul4(F[i], A, F[i + 1])
    mul4(F[n], mount, F[n + 1])


@njit(cache=True, error_model="numpy", nogil=True)
def mdh_link_twist(F, n, c, delta, lin):
    """The error twist ``(delta, lin)`` (each 3,) of link parameter ``c``
    (< 4n, ``par`` order) on the frames ``F`` of :func:`mdh_frames`:
    theta_i turns about z_i through o_i, alpha_{i-1} about x_{i-1} through
    o_{i-1}; a_{i-1} shifts along x_{i-1}, d_i along z_i."""
    group, i = c // n, c % n
    frame, axis = (i + 1, 2) if group == 0 or group == 3 else (i, 0)
    v = F[frame, :3, axis]
    if group < 2:
        delta[:] = v
        cross_into(F[frame, :3, 3], v, lin)
    else:
        delta[:] = 0.0
        lin[:] = v
