"""Stage 1 of Kay's calibrator: an extended Kalman filter on eq. (33)
(docs/model.md sections 4-6), one compiled step per frame.

State ``[k (4), theta/alpha errors (identifiable), n_prev (3), n_new (3)]``:
the per-interval rotation quaternion (eq. (30), Hamilton, unit norm, its
covariance kept tangent), the joint-offset and twist errors, and the
rig-frame rotation errors of the reconstructions of the previous and the
current frame.

Why the reconstruction errors are states (the "augment" choice for the
MA(1) noise of docs/model.md section 6(a)): eq. (33) differences two measured
attitudes, so consecutive equations share one frame's noise. Carried as a
state, that noise is exact: the filter is the Kalman filter of the
linearised stacked model, the recursive form of the block-tridiagonal GLS
of :func:`onlinecal.estimators.two_stage.batch.solve_rotation`. Inflating a white
noise leaves the correlation in (the filter is then over- or
under-confident depending on the geometry); decorrelating by differencing
needs the whole history. ``tests/test_two_stage.py`` checks the NEES this
buys.

Why compiled: the textbook EKF of :func:`step_kernel` (predict with F, Q;
update with H, R in Joseph form, :mod:`..ekf_kernels`) is little
arithmetic at these sizes; as filterpy's ``ExtendedKalmanFilter`` calls
(``predict`` and ``update``, its deepcopy of z and scipy's inverse) the
Python dispatch would dominate each step. filterpy stays the reference:
``tests/test_two_stage_workspace.py`` checks one step against it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...model.config import FilterConfig
from ...model.parameters import ParameterSet
from ...model.setup import Setup
from ...numerics.small_matrices import mv, outer
from ..ekf_kernels import ekf_predict, ekf_update
from .equations import Frame, frame_from, frame_record, intervals
from .kernels import frame_attitude, normalise_quaternion, rotation_step
from .workspace import TwoStageWorkspace

__all__ = ["RotationStage", "prev_attitude", "step_kernel", "with_angle_errors"]

_JIT = {"cache": True, "error_model": "numpy", "nogil": True}


@njit(**_JIT)
def _step_from_frames(x, P, F, q_k, q_u, par, mount, cols, prev_q, prev_H, q, H, C, m):
    """:func:`step_kernel` with the previous frame's attitude computed first."""
    return step_kernel(x, P, F, q_k, q_u, par, mount, cols,
                       prev_attitude(x, par, mount, cols, prev_q, prev_H), q, H, C, m)


@njit(**_JIT)
def with_angle_errors(par, cols, x):
    """The arm parameters ``par`` (4n) with the theta/alpha errors of the
    stage-1 state ``x`` (``x[4 + j]`` for parameter ``cols[j]``) added; the
    a/d errors stay nominal (eq. (38) is exactly linear in them)."""
    out = par.copy()
    for j in range(cols.size):
        out[cols[j]] += x[4 + j]
    return out


@njit(**_JIT)
def prev_attitude(x, par, mount, cols, prev_q, prev_H):
    """The previous frame's ``(qm, A, Du)`` (joint angles, rig-frame pose)
    at the theta/alpha errors of the stage-1 state ``x``
    (:func:`.kernels.frame_attitude`), as :func:`step_kernel`
    takes it."""
    return frame_attitude(with_angle_errors(par, cols, x), prev_q, mount, prev_H)


@njit(**_JIT)
def step_kernel(x, P, F, q_k, q_u, par, mount, cols, prev, q, H, C, m):
    """One stage-1 step between the previous frame (its attitude ``prev``
    at x's theta/alpha errors, :func:`prev_attitude`) and the current
    ``(q, H, C)`` (joint angles, rig-frame pose, its 6x6 covariance), ``m``
    sample intervals apart.

    Predict (eq. (30): k constant, the link errors random walks): ``F``
    moves ``n_new`` to ``n_prev``; ``Q`` holds ``q_k (I - k k^T)`` on k
    (tangent), ``q_u I`` on the link errors and the current frame's
    rotation covariance on the fresh ``n_new``. Update on eq. (33) (z = 0,
    :func:`.kernels.rotation_step`) relinearised at the arm
    ``par`` with the state's theta/alpha errors and the predicted k; then k
    back to unit norm (``T`` the linear map of that on the state error).

    Returns ``(x, P, nis, P_pred, H, R, K, S^-1, y, T)``: the state after
    the step, the NIS (dof 3) and the matrices :func:`.joint.follow1`
    needs (the predicted covariance among them).
    """
    d, nu = x.size, cols.size
    k = x[:4]
    Q = np.zeros((d, d))
    Q[:4, :4] = q_k * (np.eye(4) - outer(k, k))
    for j in range(nu):
        Q[4 + j, 4 + j] = q_u
    Q[7 + nu:, 7 + nu:] = C[:3, :3]
    x, P_pred = ekf_predict(x, P, F, Q)
    # Eq. (33) (equations.rotation_equation). It has four rows for
    # three degrees of freedom (docs/model.md 6(c)): its component along
    # q(k+1) is second order. Giving that row the tangential noise level
    # keeps S regular and adds nothing to the NIS.
    h, Hm, R = rotation_step(with_angle_errors(par, cols, x), mount, prev, q, H, C, x[:4], m,
                             x[4 + nu:7 + nu], x[7 + nu:], cols, d)
    y = -h
    x, P, K, SI = ekf_update(x, P_pred, Hm, y, R)
    nis = y @ mv(SI, y)
    x, P, T = normalise_quaternion(x, P)
    return x, P, nis, P_pred, Hm, R, K, SI, y, T


class RotationStage:
    """The EKF on eq. (33) (module doc): state ``x``, covariance ``P``,
    transition ``F``; ``cols`` index the 2n theta/alpha errors it estimates
    (the rank test's identifiable ones); ``ws`` the hot path's constant
    description. A step assigns new ``x``/``P`` arrays, never writes into
    them."""

    def __init__(self, setup: Setup, cfg: FilterConfig, k0, cols, ws: TwoStageWorkspace):
        self.setup, self.cfg, self.ws = setup, cfg, ws
        self.cols = np.asarray(cols, np.int64)
        nu = self.cols.size
        self.u = slice(4, 4 + nu)
        self.n_prev, self.n_new = slice(4 + nu, 7 + nu), slice(7 + nu, 10 + nu)
        k0 = np.asarray(k0, float) / np.linalg.norm(k0)
        P = np.zeros((10 + nu, 10 + nu))
        P[:4, :4] = (cfg.std_omega * setup.sample_interval / 2) ** 2 * (np.eye(4)
                                                                        - np.outer(k0, k0))
        std = ParameterSet(setup.robot).prior_std(cfg)[self.cols]
        P[self.u, self.u] = np.diag(std ** 2)
        self.x, self.P = np.concatenate([k0, np.zeros(nu + 6)]), P
        # the transition (module doc): n_prev <- n_new, a fresh n_new
        self.F = np.eye(10 + nu)
        self.F[self.n_prev] = 0.0
        self.F[self.n_prev, self.n_new] = np.eye(3)
        self.F[self.n_new] = 0.0
        self.prev: Frame | None = None

    @property
    def dim(self) -> int:
        return self.x.size

    @property
    def k(self) -> np.ndarray:
        return self.x[:4]

    def angle_errors(self) -> np.ndarray:
        """All 2n theta/alpha errors (0 where not estimated)."""
        e = np.zeros(2 * self.setup.robot.n)
        e[self.cols] = self.x[self.u]
        return e

    def first(self, frame: Frame):
        """The first frame only starts ``n_new`` (its reconstruction error)."""
        P = self.P.copy()
        P[self.n_new, :] = P[:, self.n_new] = 0.0
        P[self.n_new, self.n_new] = frame.C[:3, :3]
        self.P, self.prev = P, frame

    def arguments(self, frame: Frame, *prev) -> tuple:
        """:func:`step_kernel`'s arguments for a step to ``frame``: the
        process noise of the elapsed time (``[filter.process_noise]``
        ``omega``, ``link_angle``), the arm, the previous frame's attitude
        ``prev`` (or, for :func:`_step_from_frames`, its ``(q, H)``), the
        current frame."""
        c, tau, t_prev = self.cfg, self.setup.sample_interval, self.prev.t
        dt = abs(frame.t - t_prev)
        return (self.x, self.P, self.F, c.q_omega * dt * (tau / 2) ** 2, c.q_link_angle * dt,
                self.ws.parameters, self.ws.mount, self.cols, *prev, frame.q, frame.H, frame.C,
                float(intervals(self.setup, t_prev, frame.t)))

    def step(self, frame: Frame) -> float:
        """Predict, update on eq. (33) between the previous frame and
        ``frame``, renormalise k (:func:`step_kernel`); returns the NIS (dof 3)."""
        prev = self.prev
        self.x, self.P, nis = _step_from_frames(*self.arguments(frame, prev.q, prev.H))[:3]
        self.prev = frame
        return nis

    def attitude_of_prev(self):
        """:func:`prev_attitude` of the previous frame now."""
        ws = self.ws
        return prev_attitude(self.x, ws.parameters, ws.mount, self.cols, self.prev.q, self.prev.H)

    def state(self) -> dict:
        """What a step depends on besides the constructor's arguments."""
        return {"x": self.x, "P": self.P, "prev": frame_record(self.prev)}

    def load_state(self, st: dict) -> None:
        self.x, self.P = st["x"], np.ascontiguousarray(st["P"])
        self.prev = frame_from(st["prev"])

