"""The per-frame hot path of the measurement model: a constant description of
robot, rig and object plus preallocated buffers (pinocchio's Model/Data
split), predicting one frame's image points and their Jacobian rows in a
single kinematics pass.

It computes exactly the model of :func:`onlinecal.measurement.predict_images`
with :meth:`onlinecal.RobotModel.error_jacobian` (MODEL.md sections 2 and
10; Kay eqs. (1), (3)-(16)) for the arm ``nominal + e``, but straight from
the raw DH arrays: no :class:`RobotModel` is built or validated per frame,
the link frames are chained once for both the forward kinematics and the
error twists, and tiny ``einsum`` calls become batched ``matmul`` on
(2, P, ...) stacks. ``tests/test_workspace.py`` checks it against the
reference implementation.

Jacobian columns, per image coordinate: ``(dphi, dp)`` of the object pose
(``R' = Exp(dphi) R``, ``p' = p + dp``), then the errors chosen by
``columns`` (indices into ``ParameterSet.names``: link errors, then the
mount's six when it is estimated, ``RobotModel.mount_jacobian``).
"""

from __future__ import annotations

import numpy as np

from .parameters import ParameterSet
from .rotations import exp_so3, left_jacobian
from .setup import Setup

__all__ = ["FrameWorkspace"]

# skew(v).ravel() == v @ _SKEW: the cross-product matrices of a stack of
# vectors in one matmul.
_SKEW = np.zeros((3, 9))
_SKEW[2, 1], _SKEW[1, 2], _SKEW[2, 3] = -1.0, 1.0, 1.0
_SKEW[0, 5], _SKEW[1, 6], _SKEW[0, 7] = -1.0, -1.0, 1.0


def _skew(v: np.ndarray) -> np.ndarray:
    return (v @ _SKEW).reshape(v.shape[:-1] + (3, 3))


def _link_transform_indices(n: int):
    """Gathers that fill ``A_1..A_n`` (eq. (1)) from the vector
    ``g = [cos theta, cos alpha, sin theta, sin alpha, -sin alpha, a, d, 1, -1]``
    (n each, then the two constants): ``A[i].flat[k] = g[i1] g[i2]``; the
    fixed zeros and the final 1 are set once."""
    ct, ca, st, sa, nsa, a, d = (np.arange(n) + k * n for k in range(7))
    one, neg = np.full(n, 7 * n), np.full(n, 7 * n + 1)
    entries = {0: (ct, one), 1: (st, neg), 3: (a, one),
               4: (st, ca), 5: (ct, ca), 6: (nsa, one), 7: (nsa, d),
               8: (st, sa), 9: (ct, sa), 10: (ca, one), 11: (ca, d)}
    flat = np.concatenate([16 * np.arange(n) + k for k in entries])
    i1 = np.concatenate([u for u, _ in entries.values()])
    i2 = np.concatenate([v for _, v in entries.values()])
    return flat, i1, i2


def _twist_indices(n: int, columns: np.ndarray):
    """Gathers of the error-twist columns (``RobotModel.error_jacobian``)
    from ``buf = [F_0..F_n rows 0-2 (12 each), 1, 0]``: the rotation part
    ``delta = buf[D]`` and the translation part
    ``d = buf[L1] buf[L2] - buf[L3] buf[L4]``, each (3, len(columns))."""
    one, zero = 12 * (n + 1), 12 * (n + 1) + 1

    def entry(frame, row, col):                    # F[frame][row, col]
        return 12 * frame + 4 * row + col

    D, L = np.full((3, 4 * n), zero), np.full((4, 3, 4 * n), zero)
    for i in range(n):
        cur, prev = i + 1, i
        for r in range(3):
            r1, r2 = (r + 1) % 3, (r + 2) % 3
            D[r, i] = entry(cur, r, 2)                                   # z_i
            D[r, n + i] = entry(prev, r, 0)                              # x_{i-1}
            # (o x v)_r = o_r1 v_r2 - o_r2 v_r1 for v = z_i, x_{i-1}
            L[:, r, i] = (entry(cur, r1, 3), entry(cur, r2, 2),
                          entry(cur, r2, 3), entry(cur, r1, 2))
            L[:, r, n + i] = (entry(prev, r1, 3), entry(prev, r2, 0),
                              entry(prev, r2, 3), entry(prev, r1, 0))
            L[:2, r, 2 * n + i] = (entry(prev, r, 0), one)              # x_{i-1}
            L[:2, r, 3 * n + i] = (entry(cur, r, 2), one)               # z_i
    return D[:, columns], L[:, :, columns]


class FrameWorkspace:
    """Predict the stereo images of the object points and their Jacobian.

    Built once per filter from the nominal :class:`onlinecal.Setup`; not
    thread-safe (it owns scratch buffers), like pinocchio's ``Data``. The
    gathers for ``columns`` are rebuilt when another array object is passed
    (callers keep one array per active set and must not mutate it).
    """

    def __init__(self, setup: Setup, params: ParameterSet | None = None):
        robot, rig = setup.robot, setup.rig
        n = self.n = robot.n
        self.estimate_mount = params is not None and params.mount
        self.parameters = robot.parameter_vector()        # theta_offset, alpha, a, d
        self.mount = np.array(robot.mount)
        self.focal_length = rig.focal_length
        self.points = np.array(setup.object_points)
        P = self.points.shape[0]
        self._W = np.array(rig._to_camera[:, :3, :3])       # rig -> camera rotations
        self._w = np.array(rig._to_camera[:, None, :3, 3])  # (2, 1, 3) offsets
        self._A = np.zeros((n, 4, 4))
        self._A[:, 3, 3] = 1.0
        self._A_flat, self._g1, self._g2 = _link_transform_indices(n)
        self._g = np.empty(7 * n + 2)
        self._g[7 * n:] = 1.0, -1.0
        self._F = np.empty((n + 2, 4, 4))
        self._F[0] = np.eye(4)
        self._rows = np.empty(12 * (n + 1) + 2)             # F_0..F_n rows 0-2, then 1, 0
        self._rows[-2:] = 1.0, 0.0
        self._D = np.zeros((2, P, 2, 3))                    # duv/dY per camera and point
        k = 4 * n + (6 if self.estimate_mount else 0)
        self._ext = np.empty((P, 3, 6 + k))                 # dX / (dphi, dp, de)
        self._ext[:, :, 3:6] = np.eye(3)
        self._columns = None

    def frames(self, q, errors) -> np.ndarray:
        """Frames ``{0}..{n}`` and the rig frame (``RobotModel.frames``) of the
        arm ``nominal + errors`` at joint angles q: a view of a buffer that the
        next call overwrites."""
        n, g = self.n, self._g
        par = self.parameters + errors[:4 * n]
        angles = par[:2 * n].copy()
        angles[:n] += q
        np.cos(angles, out=g[:2 * n])
        np.sin(angles, out=g[2 * n:4 * n])
        np.negative(g[3 * n:4 * n], out=g[4 * n:5 * n])
        g[5 * n:7 * n] = par[2 * n:]
        self._A.reshape(-1)[self._A_flat] = g[self._g1] * g[self._g2]
        F, A = self._F, self._A
        for i in range(n):
            np.matmul(F[i], A[i], out=F[i + 1])
        np.matmul(F[n], self._mount(errors), out=F[n + 1])
        return F

    def _mount(self, errors) -> np.ndarray:
        """``A_{n+1}`` with the mount error applied (``RobotModel.with_mount_error``)."""
        if not self.estimate_mount:
            return self.mount
        e = errors[4 * self.n:]
        M = self.mount.copy()
        M[:3, :3] = exp_so3(e[:3]) @ M[:3, :3]
        M[:3, 3] += e[3:]
        return M

    def error_twists(self, F, columns, errors) -> tuple[np.ndarray, np.ndarray]:
        """``(delta, d)``, each (3, k): the chosen columns of the error
        Jacobian (``ParameterSet.jacobian``) from ``frames``'s output."""
        n = self.n
        if columns is not self._columns:           # the filter's active set changed
            self._columns = columns
            c = np.asarray(columns)
            self._mount_columns = c[c >= 4 * n] - 4 * n
            self._D_idx, self._L_idx = _twist_indices(n, c[c < 4 * n])
        rows = self._rows
        rows[:-2] = F[:n + 1, :3, :].reshape(-1)
        L = rows[self._L_idx]
        delta, lin = rows[self._D_idx], L[0] * L[1] - L[2] * L[3]
        if not self._mount_columns.size:
            return delta, lin
        # mount columns: delta turns the rig about its origin t by R_n J_l delta,
        # d shifts it by R_n d (RobotModel.mount_jacobian)
        Rn, t = F[n, :3, :3], F[n + 1, :3, 3]
        Jm = np.zeros((6, 6))
        Jm[:3, :3] = Rn @ left_jacobian(errors[4 * n:4 * n + 3])
        Jm[3:, :3] = np.cross(t, Jm[:3, :3].T).T
        Jm[3:, 3:] = Rn
        Jm = Jm[:, self._mount_columns]
        return np.hstack([delta, Jm[:3]]), np.hstack([lin, Jm[3:]])

    def predict(self, R, p, q, errors, columns):
        """Image points, depths and Jacobian of one frame.

        Returns ``uv`` (2, P, 2), ``depth`` (2, P) and ``H`` (2, P, 2, 6 + k):
        d uv / (dphi, dp, link errors[columns]). The chain is that of
        ``predict_images``: ``X = R x + p``, ``X_rig = R_T^T (X - t_T)``,
        ``Y_c = W_c X_rig + w_c``, ``uv = f Y_xy / Y_z``; a link-error twist
        ``(delta, d)`` moves the rig so that X_rig changes by
        ``R_T^T ([X]x delta - d)``.
        """
        F = self.frames(q, errors)
        T = F[self.n + 1]
        Rx = self.points @ R.T
        X = Rx + p                                          # (P, 3) base
        M = self._W @ T[:3, :3].T                           # (2, 3, 3) base -> camera
        Y = (X - T[:3, 3]) @ np.swapaxes(M, 1, 2) + self._w  # (2, P, 3)
        f = self.focal_length
        inv_z = 1.0 / Y[..., 2]
        uv = Y[..., :2] * (f * inv_z)[..., None]
        D = self._D
        D[..., 0, 0] = D[..., 1, 1] = f * inv_z
        D[..., :, 2] = -uv * inv_z[..., None]
        delta, lin = self.error_twists(F, columns, errors)
        P = X.shape[0]
        S = _skew(np.concatenate([Rx, X]))
        ext = self._ext[:, :, :6 + delta.shape[1]]
        ext[:, :, :3] = -S[:P]
        ext[:, :, 6:] = S[P:] @ delta - lin
        return uv, Y[..., 2], (D @ M[:, None]) @ ext
