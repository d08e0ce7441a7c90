"""The compiled kinematic chain of an arm: its link frames and the error
twists of its parameters, shared by every compiled kernel that needs
forward kinematics (the camera factors' predictions and window-fit rows,
their pose test, the two-stage estimator's arm attitude).

Two chain kinds, each checked against its reference model
(``tests/test_chain_kernels.py``, ``tests/test_embedding.py``,
``tests/test_two_stage_workspace.py``); error twists ``(delta, d)`` act on
the left in base coordinates for both:

* ``MDH`` (:class:`onlinecal.model.kinematics.RobotModel`, docs/model.md
  section 2, Kay eq. (1)): ``A_i = Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i)
  Tz(d_i)``, parameters packed as ``par = [theta offsets, alphas, a, d]``
  (4n, nominal plus errors);
* ``JOINTS`` (:class:`onlinecal.model.chain.JointChain`, a URDF's joints):
  ``F_i = F_{i-1} origin_i Trans(x, y, z) Rz(yaw) Ry(pitch) Rx(roll)
  M_i(q_i + offset)``, seven errors per joint in that record's order
  (``x y z roll pitch yaw offset``), the rig frame ``F_n tip mount``.

A chain is passed to kernels as one record, :func:`chain_record`'s tuple
``(kind, par, origins, axes, prismatic, tip)``: the fields the other kind
does not use are empty.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .rotations import _rodrigues, cross_into

__all__ = ["JOINTS", "MDH", "chain_frames", "chain_record", "link_size", "link_twist",
           "mdh_frames", "mdh_link_twist", "mul4", "tip_rotation"]

#: the chain kinds (module doc)
MDH, JOINTS = 0, 1


def chain_record(kind: int, par=None, origins=None, axes=None, prismatic=None,
                 tip=None) -> tuple:
    """The kernels' record of a chain (module doc): ``MDH`` with its nominal
    ``par`` (4n), or ``JOINTS`` with the joints' ``origins`` (n, 4, 4), unit
    ``axes`` (n, 3), ``prismatic`` (n,) flags and the ``tip`` (4, 4).
    Arrays are own contiguous float64 copies."""
    def own(x, shape):
        return np.zeros(shape) if x is None else np.array(x, dtype=float, order="C")
    return (int(kind), own(par, 0), own(origins, (0, 4, 4)), own(axes, (0, 3)),
            own(prismatic, 0), own(tip, (4, 4)) if tip is not None else np.eye(4))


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


@njit(cache=True, error_model="numpy", nogil=True)
def _joint(F, origin, axis, prismatic, e, q, twist, out):
    """Frame ``out`` of a ``JOINTS`` joint after frame ``F`` (module doc), its
    errors ``e`` (7,) and angle ``q``, and its ``twist`` record (8, 3): the
    rows of ``P = F origin`` (its axes, the x y z errors' shifts), the
    roll, pitch, yaw and offset axes in base coordinates, and the
    corrected origin's position."""
    P = np.empty((4, 4))
    mul4(F, origin, P)
    Rp = np.ascontiguousarray(P[:3, :3])
    cy, sy = np.cos(e[5]), np.sin(e[5])
    cp, sp = np.cos(e[4]), np.sin(e[4])
    cr, sr = np.cos(e[3]), np.sin(e[3])
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    Rzy = Rz @ Ry
    Rq = Rp @ (Rzy @ Rx)
    o = P[:3, 3] + Rp @ e[:3]
    for k in range(3):
        twist[k] = Rp[:, k]
    twist[3] = Rp @ Rzy[:, 0]
    twist[4] = Rp @ Rz[:, 1]
    twist[5] = Rp[:, 2]
    twist[6] = Rq @ axis
    twist[7] = o
    M = np.eye(4)
    angle = q + e[6]
    if prismatic:
        M[:3, 3] = axis * angle
    else:
        M[:3, :3] = _rodrigues(axis, np.sin(angle), 1.0 - np.cos(angle))
    Q = np.eye(4)
    Q[:3, :3] = Rq
    Q[:3, 3] = o
    mul4(Q, M, out)


@njit(cache=True, error_model="numpy", nogil=True)
def chain_frames(chain, q, e, mount, F, twists):
    """``F[0..n]``: frames ``{0}..{n}`` of the chain record ``chain`` with the
    link errors ``e`` at joint angles ``q``; ``F[n+1]`` the rig frame
    (``F[n] tip mount``); ``twists`` (n, 8, 3) the ``JOINTS`` joints'
    twist records (:func:`_joint`; untouched for ``MDH``)."""
    n = q.size
    if chain[0] == MDH:
        mdh_frames(chain[1] + e[:4 * n], q, mount, F)
        return
    F[0] = np.eye(4)
    for i in range(n):
        _joint(F[i], chain[2][i], chain[3][i], chain[4][i] > 0.5, e[7 * i:7 * i + 7], q[i],
               twists[i], F[i + 1])
    tm = np.empty((4, 4))
    mul4(chain[5], mount, tm)
    mul4(F[n], tm, F[n + 1])


@njit(cache=True, error_model="numpy", nogil=True)
def link_size(chain, n):
    """The chain's link error parameters: 4n (``MDH``) or 7n (``JOINTS``)."""
    return 4 * n if chain[0] == MDH else 7 * n


@njit(cache=True, error_model="numpy", nogil=True)
def tip_rotation(chain, F, n):
    """The rotation of the frame the mount hangs from: ``F[n]``'s (``MDH``)
    or the tip link's, ``F[n] tip`` (``JOINTS``)."""
    if chain[0] == MDH:
        return np.ascontiguousarray(F[n, :3, :3])
    return np.ascontiguousarray(F[n, :3, :3]) @ np.ascontiguousarray(chain[5][:3, :3])


@njit(cache=True, error_model="numpy", nogil=True)
def link_twist(chain, F, twists, n, c, delta, lin):
    """The error twist ``(delta, lin)`` of link parameter ``c`` (<
    :func:`link_size`) on :func:`chain_frames`' output: ``MDH``'s
    (:func:`mdh_link_twist`); for ``JOINTS``, joint ``c // 7``'s x, y, z
    shift along its origin's axes, roll, pitch and yaw turn about theirs
    through the corrected origin, and the offset turns about the joint
    axis (a prismatic joint's shifts along it)."""
    if chain[0] == MDH:
        mdh_link_twist(F, n, c, delta, lin)
        return
    i, k = c // 7, c % 7
    t = twists[i]
    if k < 3 or (k == 6 and chain[4][i] > 0.5):
        delta[:] = 0.0
        lin[:] = t[k]
    else:
        delta[:] = t[k]
        cross_into(t[7], t[k], lin)
