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

A chain is passed to kernels as one constant float array,
:func:`chain_record`'s: ``[kind, par]`` (``MDH``) or ``[kind, origins
(16n), axes (3n), prismatic flags (n), tip (16)]`` (``JOINTS``), read by
the accessors below. One array, not a tuple of them: a kernel call
unboxes each array argument, and the steady step calls the prediction
kernel once a frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .rotations import _rodrigues

__all__ = ["JOINTS", "MDH", "chain_frames", "chain_record", "link_size", "link_twist",
           "mdh_frames", "mdh_link_twist", "mul4", "tip_rotation"]

#: the chain kinds (module doc)
MDH, JOINTS = 0, 1


def chain_record(kind: int, par=None, origins=None, axes=None, prismatic=None,
                 tip=None) -> np.ndarray:
    """The kernels' record of a chain (module doc): ``MDH`` with its nominal
    ``par`` (4n), or ``JOINTS`` with the joints' ``origins`` (n, 4, 4), unit
    ``axes`` (n, 3), ``prismatic`` (n,) flags and the ``tip`` (4, 4)."""
    if kind == MDH:
        parts = [par]
    else:
        parts = [origins, axes, np.asarray(prismatic, dtype=float), tip]
    return np.concatenate([[float(kind)]] + [np.ravel(np.asarray(x, dtype=float))
                                              for x in parts])


@njit(cache=True, error_model="numpy", nogil=True)
def _origin(chain, i):
    """Joint i's origin (4, 4) of a ``JOINTS`` record."""
    return chain[1 + 16 * i:17 + 16 * i].reshape(4, 4)


@njit(cache=True, error_model="numpy", nogil=True)
def _axis(chain, n, i):
    return chain[1 + 16 * n + 3 * i:4 + 16 * n + 3 * i]


@njit(cache=True, error_model="numpy", nogil=True)
def _prismatic(chain, n, i) -> bool:
    return chain[1 + 19 * n + i] > 0.5


@njit(cache=True, error_model="numpy", nogil=True)
def _tip(chain, n):
    return chain[1 + 20 * n:17 + 20 * n].reshape(4, 4)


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
def mdh_frames(par, q, mount, F, e=None):
    """``F[0..n]``: frames ``{0}..{n}`` of the arm ``par`` (with the link
    errors ``e`` added, when given) at joint angles ``q``; ``F[n+1]`` the
    rig frame ``F[n] mount``. ``F`` is (n + 2, 4, 4)."""
    n = q.size
    A = np.zeros((4, 4))
    A[3, 3] = 1.0
    F[0] = np.eye(4)
    for i in range(n):
        if e is None:
            th = par[i] + q[i]
            al, a, d = par[n + i], par[2 * n + i], par[3 * n + i]
        else:
            th = par[i] + e[i] + q[i]
            al, a, d = par[n + i] + e[n + i], par[2 * n + i] + e[2 * n + i], \
                par[3 * n + i] + e[3 * n + i]
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        A[0, 0], A[0, 1], A[0, 3] = ct, -st, a
        A[1, 0], A[1, 1], A[1, 2], A[1, 3] = st * ca, ct * ca, -sa, -sa * d
        A[2, 0], A[2, 1], A[2, 2], A[2, 3] = st * sa, ct * sa, ca, ca * d
        mul4(F[i], A, F[i + 1])
    mul4(F[n], mount, F[n + 1])


@njit(cache=True, error_model="numpy", nogil=True)
def mdh_link_twist(F, n, c, delta, lin, k):
    """The error twist of link parameter ``c`` (< 4n, ``par`` order) on the
    frames ``F`` of :func:`mdh_frames`, into row k of ``delta`` and ``lin``
    (each (m, 3); rows, not views: a view per column costs more than the
    column's arithmetic): theta_i turns about z_i through o_i, alpha_{i-1}
    about x_{i-1} through o_{i-1}; a_{i-1} shifts along x_{i-1}, d_i along z_i."""
    group, i = c // n, c % n
    frame, axis = (i + 1, 2) if group == 0 or group == 3 else (i, 0)
    if group < 2:
        _turn(F[frame], axis, delta, lin, k)
    else:
        for r in range(3):
            delta[k, r] = 0.0
            lin[k, r] = F[frame, r, axis]


@njit(cache=True, error_model="numpy", nogil=True)
def _turn(T, axis, delta, lin, k):
    """Row k of a turn about the frame ``T``'s ``axis`` through its origin:
    ``delta = v``, ``lin = o x v``."""
    v0, v1, v2 = T[0, axis], T[1, axis], T[2, axis]
    o0, o1, o2 = T[0, 3], T[1, 3], T[2, 3]
    delta[k, 0], delta[k, 1], delta[k, 2] = v0, v1, v2
    lin[k, 0] = o1 * v2 - o2 * v1
    lin[k, 1] = o2 * v0 - o0 * v2
    lin[k, 2] = o0 * v1 - o1 * v0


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
    # contiguous copies: numba's matrix product takes its fast path only on them
    o = P[:3, 3] + Rp @ np.ascontiguousarray(e[:3])
    for k in range(3):
        twist[k] = Rp[:, k]
    twist[3] = Rp @ np.ascontiguousarray(Rzy[:, 0])
    twist[4] = Rp @ np.ascontiguousarray(Rz[:, 1])
    twist[5] = Rp[:, 2]
    for r in range(3):
        twist[6, r] = Rq[r, 0] * axis[0] + Rq[r, 1] * axis[1] + Rq[r, 2] * axis[2]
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
        mdh_frames(chain[1:1 + 4 * n], q, mount, F, e)
        return
    F[0] = np.eye(4)
    for i in range(n):
        _joint(F[i], _origin(chain, i), _axis(chain, n, i), _prismatic(chain, n, i),
               e[7 * i:7 * i + 7], q[i], twists[i], F[i + 1])
    tm = np.empty((4, 4))
    mul4(_tip(chain, n), mount, tm)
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
    return np.ascontiguousarray(F[n, :3, :3]) @ np.ascontiguousarray(_tip(chain, n)[:3, :3])


@njit(cache=True, error_model="numpy", nogil=True)
def link_twist(chain, F, twists, n, c, delta, lin, k):
    """The error twist of link parameter ``c`` (< :func:`link_size`) on
    :func:`chain_frames`' output, into row k of ``delta`` and ``lin``: ``MDH``'s
    (:func:`mdh_link_twist`); for ``JOINTS``, joint ``c // 7``'s x, y, z
    shift along its origin's axes, roll, pitch and yaw turn about theirs
    through the corrected origin, and the offset turns about the joint
    axis (a prismatic joint's shifts along it)."""
    if chain[0] == MDH:
        mdh_link_twist(F, n, c, delta, lin, k)
        return
    i, j = c // 7, c % 7
    t = twists[i]
    if j < 3 or (j == 6 and _prismatic(chain, n, i)):
        for r in range(3):
            delta[k, r] = 0.0
            lin[k, r] = t[j, r]
    else:
        for r in range(3):
            delta[k, r] = t[j, r]
        lin[k, 0] = t[7, 1] * t[j, 2] - t[7, 2] * t[j, 1]
        lin[k, 1] = t[7, 2] * t[j, 0] - t[7, 0] * t[j, 2]
        lin[k, 2] = t[7, 0] * t[j, 1] - t[7, 1] * t[j, 0]
