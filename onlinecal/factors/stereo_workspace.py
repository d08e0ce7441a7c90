"""The per-frame hot path of the measurement model: a constant description of
robot, rig and object (pinocchio's Model/Data split) and one compiled kernel
that predicts a frame's image points and their Jacobian rows in a single
kinematics pass.

It computes exactly the model of :func:`onlinecal.model.measurement.predict_images`
with :meth:`onlinecal.ParameterSet.jacobian` (docs/model.md sections 2 and 10;
Kay eqs. (1), (3)-(16)) for the arm ``nominal + e``, but straight from the
raw DH arrays: no :class:`RobotModel` is built or validated per frame, and
the link frames are chained once for both the forward kinematics and the
error twists. ``tests/test_embedding.py`` checks it against the reference
implementation.

Why compiled (numba): the frame is a few hundred multiply-adds spread over
dozens of tiny arrays; as numpy calls their dispatch would cost more than
the filter's update. As loops compiled once (``cache=True``: on disk after
the first run) the kernel costs what its arithmetic costs.

Jacobian columns, per image coordinate: ``(dphi, dp)`` of the object pose
(``R' = Exp(dphi) R``, ``p' = p + dp``), then the errors chosen by
``columns`` (indices into ``ParameterSet.names``: link errors, then the
mount's six when it is estimated, ``RobotModel.mount_jacobian``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..model.chain import JointChain
from ..model.dynamics import MotionLayout, MotionPoint, propagate_state
from ..model.parameters import ParameterSet
from ..model.setup import Setup
from ..numerics.chain_kernels import (
    JOINTS,
    MDH,
    chain_frames,
    chain_record,
    link_size,
    link_twist,
    tip_rotation,
)
from ..numerics.codes import BEHIND, NON_FINITE
from ..numerics.rotations import cross_into, exp_so3, left_jacobian

__all__ = ["FrameWorkspace", "kernel_chain", "whitened"]


def kernel_chain(robot) -> tuple:
    """The compiled chain's record of ``robot``
    (:func:`onlinecal.numerics.chain_kernels.chain_record`): a modified-DH
    arm's nominal parameters, or a URDF chain's joints and tip."""
    if isinstance(robot, JointChain):
        return chain_record(JOINTS, origins=robot.origins, axes=robot.axes,
                            prismatic=robot.prismatic, tip=robot.tip)
    return chain_record(MDH, par=robot.parameter_vector())


@njit(cache=True, error_model="numpy", nogil=True)
def _twists(chain, F, twists, columns, n, mount_rotation_jacobian, delta, lin):
    """The error twists ``(delta, d)`` (``ParameterSet.jacobian``) of the chosen
    columns, each (k, 3): a link's (:func:`onlinecal.numerics.chain_kernels.link_twist`);
    the mount's rotation turns the rig about its origin t by ``R_n J_l
    delta``, its translation shifts it by ``R_n d`` (``R_n`` the frame the
    mount hangs from, :func:`onlinecal.numerics.chain_kernels.tip_rotation`)."""
    links = link_size(chain, n)
    Rn, tipped = np.empty((3, 3)), False
    for k in range(columns.size):
        c = columns[k]
        if c < links:
            link_twist(chain, F, twists, n, c, delta, lin, k)
        else:
            if not tipped:
                Rn, tipped = tip_rotation(chain, F, n), True
            delta[k, :] = 0.0
            j = c - links
            if j < 3:
                for r in range(3):
                    delta[k, r] = (Rn[r, 0] * mount_rotation_jacobian[0, j]
                                   + Rn[r, 1] * mount_rotation_jacobian[1, j]
                                   + Rn[r, 2] * mount_rotation_jacobian[2, j])
                cross_into(F[n + 1, :3, 3], delta[k], lin[k])
            else:
                lin[k, :] = Rn[:, j - 3]


@njit(cache=True, error_model="numpy", nogil=True)
def _project(F, n, W, w, points, f, R, p, delta, lin, offset, uv, depth, H):
    """Image points, depths and Jacobian rows of every point in both cameras
    (the chain of ``predict_images``): ``X = R x + p``, ``Y_c = M_c (X - t_T)
    + w_c`` with ``M_c = W_c R_T^T``, ``uv = f Y_xy / Y_z``. With ``G = duv/dY
    M_c`` a row is ``(Rx x G, G, G . (X x delta - d))`` for (dphi, dp, errors);
    ``G . (X x delta) = (G x X) . delta``. The error columns start at
    ``offset``; H's other columns are left as they are."""
    T = F[n + 1]
    k = delta.shape[0]
    Rx, X, Y, gx, M = np.empty(3), np.empty(3), np.empty(3), np.empty(3), np.empty((3, 3))
    for c in range(2):
        for r in range(3):
            for s in range(3):
                M[r, s] = W[c, r, 0] * T[s, 0] + W[c, r, 1] * T[s, 1] + W[c, r, 2] * T[s, 2]
        for j in range(points.shape[0]):
            for r in range(3):
                Rx[r] = R[r, 0] * points[j, 0] + R[r, 1] * points[j, 1] + R[r, 2] * points[j, 2]
                X[r] = Rx[r] + p[r]
            for r in range(3):
                Y[r] = (M[r, 0] * (X[0] - T[0, 3]) + M[r, 1] * (X[1] - T[1, 3])
                        + M[r, 2] * (X[2] - T[2, 3]) + w[c, r])
            inv_z = 1.0 / Y[2]
            depth[c, j] = Y[2]
            for r in range(2):
                uv[c, j, r] = f * Y[r] * inv_z
                G = (f * M[r] - uv[c, j, r] * M[2]) * inv_z
                row = H[c, j, r]
                cross_into(Rx, G, row[:3])
                row[3:6] = G
                cross_into(G, X, gx)
                for m in range(k):
                    row[offset + m] = (
                        gx[0] * delta[m, 0] + gx[1] * delta[m, 1] + gx[2] * delta[m, 2]
                        - G[0] * lin[m, 0] - G[1] * lin[m, 1] - G[2] * lin[m, 2])


@njit(cache=True, error_model="numpy", nogil=True)
def _predict(chain, q, e, mount, mount_rotation_jacobian, W, w, points, f, R, p, columns, F,
             offset, width):
    """``(uv, depth, H)`` with H (2, P, 2, width): pose columns 0-5, the
    errors' from ``offset``, zeros elsewhere."""
    n = q.size
    twists = np.empty((n, 8, 3))
    chain_frames(chain, q, e, mount, F, twists)
    k = columns.size
    delta, lin = np.empty((k, 3)), np.empty((k, 3))
    _twists(chain, F, twists, columns, n, mount_rotation_jacobian, delta, lin)
    P = points.shape[0]
    uv, depth, H = np.empty((2, P, 2)), np.empty((2, P)), np.zeros((2, P, 2, width))
    _project(F, n, W, w, points, f, R, p, delta, lin, offset, uv, depth, H)
    return uv, depth, H


@njit(cache=True, error_model="numpy", nogil=True)
def _innovation(uv, depth, H, uv_left, uv_right, use):
    """Pack the rows of the points in ``use`` seen in both images (all four
    coordinates finite), ordered (camera, point, coordinate) as
    ``z[:, seen].ravel()``: ``(y = z - uv, H rows, seen, status)``, status
    ``BEHIND`` when a seen point's predicted depth is <= 0 in either camera,
    ``NON_FINITE`` when its prediction or Jacobian overflowed, else 0."""
    P = uv.shape[1]
    seen = np.zeros(P, dtype=np.bool_)
    for j in range(P):
        seen[j] = use[j] and np.isfinite(uv_left[j, 0]) and np.isfinite(uv_left[j, 1]) \
            and np.isfinite(uv_right[j, 0]) and np.isfinite(uv_right[j, 1])
    m = seen.sum()
    y, Hs = np.empty(4 * m), np.empty((4 * m, H.shape[3]))
    status = 0
    row = 0
    for c in range(2):
        z = uv_left if c == 0 else uv_right
        for j in range(P):
            if not seen[j]:
                continue
            if not depth[c, j] > 0.0 and status != NON_FINITE:
                status = BEHIND
            for r in range(2):
                y[row] = z[j, r] - uv[c, j, r]
                Hs[row] = H[c, j, r]
                if not (np.isfinite(y[row]) and np.isfinite(Hs[row]).all()):
                    status = NON_FINITE
                row += 1
    return y, Hs, seen, status


@njit(cache=True, error_model="numpy", nogil=True)
def whitened(y, H, F6, sigma, A, g):
    """``(r, J)``: ``r = y / sigma`` and ``J = [H_pose F6, H_links] / sigma``
    (the pose columns of ``H`` through the propagation's rows ``F6``), and
    ``A += J^T J``, ``g += J^T r`` in place: a frame's rows in a window fit's
    normal equations (:mod:`.window_fit`). Compiled: as numpy calls the
    small products and the concatenation cost more than a frame's
    kinematics."""
    rows, k = H.shape
    d = F6.shape[1]
    J = np.empty((rows, d + k - 6))
    r = y / sigma
    for i in range(rows):
        for c in range(d):
            v = 0.0
            for j in range(6):
                v += H[i, j] * F6[j, c]
            J[i, c] = v / sigma
        for c in range(6, k):
            J[i, d + c - 6] = H[i, c] / sigma
    n = J.shape[1]
    for a in range(n):
        for i in range(rows):
            g[a] += J[i, a] * r[i]
        for b in range(a, n):
            v = 0.0
            for i in range(rows):
                v += J[i, a] * J[i, b]
            A[a, b] += v
            if b != a:
                A[b, a] += v
    return r, J


@njit(cache=True, error_model="numpy", nogil=True)
def _fit_rows(R, x, t, dt, rotating, precessing, degree, chain, q, e, mount, mount_jacobian, W,
              w, points, f, columns, F, uv_left, uv_right, use, sigma, A, g, offset):
    """:meth:`FrameWorkspace.fit_rows` in one compiled call: the motion
    propagated by ``dt`` (``dynamics.propagate_state``), the frame's rows
    (:func:`_predict`, :func:`_innovation`; the errors' columns from
    ``offset``, after the pose's six) and their whitened normal equations
    (:func:`whitened`)."""
    Rk, xk, Fp = propagate_state(R, x, t, dt, rotating, precessing, degree)
    uv, depth, H = _predict(chain, q, e, mount, mount_jacobian, W, w, points, f, Rk,
                            np.ascontiguousarray(xk[3:6]), columns, F, offset,
                            offset + columns.size)
    y, Hs = _innovation(uv, depth, H, uv_left, uv_right, use)[:2]
    return whitened(y, Hs, np.ascontiguousarray(Fp[:6, :]), sigma, A, g)


def _c(a) -> np.ndarray:
    """C-contiguous float64 (each other layout would compile the kernel again)."""
    return np.ascontiguousarray(a, dtype=np.float64)


class FrameWorkspace:
    """Predict the stereo images of the object points and their Jacobian.

    Built once per filter from the nominal :class:`onlinecal.Setup`; not
    thread-safe (it owns a scratch buffer of link frames), like pinocchio's
    ``Data``.
    """

    def __init__(self, setup: Setup, params: ParameterSet | None = None):
        robot, rig = setup.robot, setup.rig
        self.n = robot.n
        self.estimate_mount = params is not None and params.mount
        #: the arm for the compiled chain (:mod:`onlinecal.numerics.chain_kernels`)
        self._chain = kernel_chain(robot)
        self._links = len(robot.parameter_names)
        self._mount = np.array(robot.mount)
        self._focal_length = float(rig.focal_length)
        # an own writable copy: a read-only constant comes back writable from a
        # deepcopy, a new type for the kernels (a compile inside a later step)
        self._points = np.array(setup.object_points, dtype=float)
        self._W = np.ascontiguousarray(rig._to_camera[:, :3, :3])   # rig -> camera rotations
        self._w = np.ascontiguousarray(rig._to_camera[:, :3, 3])    # (2, 3) offsets
        self._F = np.empty((self.n + 2, 4, 4))
        self._no_mount_jacobian = np.eye(3)
        # compile (or load from numba's cache) now, not in a control loop's first frames
        P = self._points.shape[0]
        errors = np.zeros(params.size if params is not None else self._links)
        uv, use = np.zeros((P, 2)), np.ones(P, dtype=bool)
        uv_, depth, H = self._predict(np.eye(3), np.zeros(3), np.zeros(self.n), errors,
                                      np.arange(0), 6, 6)
        _innovation(uv_, depth, H, uv, uv, use)
        # fit_rows' kernel: its types, whatever the motion model's flags
        _fit_rows(np.eye(3), np.zeros(9), 0.0, 0.0, False, False, 0, self._chain, np.zeros(self.n),
                  errors, *self._mount_with(errors), self._W, self._w, self._points,
                  self._focal_length, np.arange(0), self._F, uv, uv, use, 1.0, np.zeros((9, 9)),
                  np.zeros(9), 6)

    def _mount_with(self, errors):
        """``A_{n+1}`` with the mount error applied (``RobotModel.with_mount_error``)
        and the left Jacobian of its rotation error."""
        if not self.estimate_mount:
            return self._mount, self._no_mount_jacobian
        e = errors[self._links:]
        M = self._mount.copy()
        M[:3, :3] = exp_so3(e[:3]) @ M[:3, :3]
        M[:3, 3] += e[3:]
        return M, left_jacobian(e[:3])

    def predict(self, R, p, q, errors, columns):
        """Image points, depths and Jacobian of one frame.

        Returns ``uv`` (2, P, 2), ``depth`` (2, P) and ``H`` (2, P, 2, 6 + k):
        d uv / (dphi, dp, errors[columns]) for the arm ``nominal + errors``
        at joint angles q and the object pose (R, p). ``columns`` is an
        integer array (indices into ``ParameterSet.names``).
        """
        return self._predict(R, p, q, errors, columns, 6, 6 + columns.size)

    def _predict(self, R, p, q, errors, columns, offset, width):
        mount, jacobian = self._mount_with(errors)
        return _predict(self._chain, q, errors, mount, jacobian, self._W, self._w, self._points,
                        self._focal_length, _c(R), _c(p), columns, self._F, offset, width)

    def innovation(self, R, p, s, errors, columns, use, offset, width):
        """One frame's innovation and Jacobian rows for a filter (``predict``
        packed): ``(y, H, seen, status)`` over the points in ``use`` (P,) of
        the stereo frame ``s`` seen in both images, H (4m, width) with the
        pose columns 0-5 and the errors' from ``offset``; ``status`` 0,
        ``BEHIND`` (a seen point predicted at depth <= 0) or ``NON_FINITE``
        (:mod:`onlinecal.numerics.codes`)."""
        uv, depth, H = self._predict(R, p, s.q, errors, columns, offset, width)
        return _innovation(uv, depth, H, s.uv_left, s.uv_right, use)

    def fit_rows(self, layout: MotionLayout, point: MotionPoint, s, errors, columns, use,
                 sigma: float, normal):
        """A window fit's rows of frame ``s`` (:mod:`.window_fit`): the
        motion ``point`` propagated to the frame, its innovation over the
        points in ``use`` whitened by ``sigma``, with the Jacobian over that
        motion and the errors ``columns``; ``(r, J)``, their normal
        equations added to ``normal = (A, g)`` (:func:`whitened`). One
        compiled call a frame."""
        mount, jacobian = self._mount_with(errors)
        R, x, t = point.R, point.x, point.t
        A, g = normal
        return _fit_rows(_c(R), _c(x), float(t), float(s.t - t), layout.rotating, layout.precessing,
                         int(layout.degree), self._chain, s.q, errors, mount, jacobian, self._W,
                         self._w, self._points, self._focal_length, columns, self._F,
                         s.uv_left, s.uv_right, use, float(sigma), A, g, 6)
