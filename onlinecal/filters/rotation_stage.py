"""Stage 1 of Kay's calibrator: a filterpy ``ExtendedKalmanFilter`` on eq. (33)
(MODEL.md sections 4-6).

State ``[k (4), theta/alpha errors (identifiable), n_prev (3), n_new (3)]``:
the per-interval rotation quaternion (eq. (30), Hamilton, unit norm, its
covariance kept tangent), the joint-offset and twist errors, and the
rig-frame rotation errors of the reconstructions of the previous and the
current frame.

Why the reconstruction errors are states (the "augment" choice for the
MA(1) noise of MODEL.md section 6(a)): eq. (33) differences two measured
attitudes, so consecutive equations share one frame's noise. Carried as a
state, that noise is exact: the filter is the Kalman filter of the
linearised stacked model, the recursive form of the block-tridiagonal GLS
of :func:`onlinecal.two_stage_batch.solve_rotation`. Inflating a white
noise leaves the correlation in (the filter is then over- or
under-confident depending on the geometry); decorrelating by differencing
needs the whole history. ``tests/test_two_stage.py`` checks the NEES this
buys.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from ..config import FilterConfig
from ..setup import Setup
from ..two_stage_kernels import normalise_quaternion
from ..two_stage_model import Frame, intervals
from ..two_stage_workspace import TwoStageWorkspace

__all__ = ["RotationStage", "StepMatrices", "new_ekf"]


@dataclass(frozen=True, eq=False)
class StepMatrices:
    """One stage-1 step: transition F and process noise Q, the update's
    H, R, gain K, S^-1 and innovation y, the renormalisation T."""

    F: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: np.ndarray
    K: np.ndarray
    SI: np.ndarray
    y: np.ndarray
    T: np.ndarray


def new_ekf(x0, P0, dim_z) -> ExtendedKalmanFilter:
    """A filterpy EKF with a 1-D state (its column default broadcasts a 1-D z)."""
    f = ExtendedKalmanFilter(dim_x=x0.size, dim_z=dim_z)
    f.x = np.asarray(x0, float).copy()
    f.P = np.asarray(P0, float).copy()
    return f


class RotationStage:
    """The EKF on eq. (33) (module doc); ``cols`` index the 2n theta/alpha
    errors it estimates (the rank test's identifiable ones); ``ws`` the
    hot path's constant description."""

    def __init__(self, setup: Setup, cfg: FilterConfig, k0, cols, ws: TwoStageWorkspace):
        self.setup, self.cfg, self.ws = setup, cfg, ws
        self.cols = np.asarray(cols, np.int64)
        n, nu = setup.robot.n, self.cols.size
        self.u = slice(4, 4 + nu)
        self.n_prev, self.n_new = slice(4 + nu, 7 + nu), slice(7 + nu, 10 + nu)
        k0 = np.asarray(k0, float) / np.linalg.norm(k0)
        P = np.zeros((10 + nu, 10 + nu))
        P[:4, :4] = (cfg.std_omega * setup.sample_interval / 2) ** 2 * (np.eye(4)
                                                                        - np.outer(k0, k0))
        std = np.where(self.cols < n, cfg.std_theta, cfg.std_alpha)
        P[self.u, self.u] = np.diag(std ** 2)
        self.ekf = new_ekf(np.concatenate([k0, np.zeros(nu + 6)]), P, 4)
        # the transition (module doc): n_prev <- n_new, a fresh n_new
        self._F = np.eye(10 + nu)
        self._F[self.n_prev] = 0.0
        self._F[self.n_prev, self.n_new] = np.eye(3)
        self._F[self.n_new] = 0.0
        self._z = np.zeros(4)
        self.prev: Frame | None = None
        self.last: StepMatrices | None = None

    @property
    def dim(self) -> int:
        return self.ekf.dim_x

    @property
    def k(self) -> np.ndarray:
        return self.ekf.x[:4]

    def angle_errors(self) -> np.ndarray:
        """All 2n theta/alpha errors (0 where not estimated)."""
        e = np.zeros(2 * self.setup.robot.n)
        e[self.cols] = self.ekf.x[self.u]
        return e

    def first(self, frame: Frame):
        """The first frame only starts ``n_new`` (its reconstruction error)."""
        f = self.ekf
        f.P[self.n_new, :] = f.P[:, self.n_new] = 0.0
        f.P[self.n_new, self.n_new] = frame.C[:3, :3]
        self.prev = frame

    def step(self, frame: Frame, errors) -> float:
        """Predict, update on eq. (33) between the previous frame and
        ``frame``, renormalise k; returns the NIS (dof 3).

        Predict: the previous frame's n moves to ``n_prev``, a fresh ``n_new``
        gets this frame's reconstruction covariance. Update: both attitudes
        relinearised at the current link ``errors`` (4n) and k. ``last`` keeps the matrices
        of the step (:class:`.consider.JointCovariance` follows them)."""
        F, Q = self._transition(frame)
        f = self.ekf
        f.F, f.Q = F, Q
        f.predict()
        m = intervals(self.setup, self.prev.t, frame.t)
        x = f.x
        # Eq. (33) (two_stage_model.rotation_equation). It has four rows for
        # three degrees of freedom (MODEL.md 6(c)): its component along
        # q(k+1) is second order. Giving that row the tangential noise level
        # keeps S regular and adds nothing to the NIS.
        h, H, R = self.ws.rotation_rows(self.prev, frame, errors, x[:4], m, x[self.n_prev],
                                        x[self.n_new], self.cols, f.dim_x)
        f.update(self._z, lambda _: H, lambda _: h, R=R)
        nis = float(f.y @ f.SI @ f.y)
        T = self._normalise()
        self.last = StepMatrices(F, Q, H, R, f.K.copy(), f.SI.copy(), f.y.copy(), T)
        self.prev = frame
        return nis

    def _transition(self, frame: Frame):
        c = self.cfg
        dt = abs(frame.t - self.prev.t)
        tau = self.setup.sample_interval
        F = self._F
        Q = np.zeros_like(F)
        Q[self.n_new, self.n_new] = frame.C[:3, :3]
        k = self.k
        Q[:4, :4] = c.q_omega * dt * (tau / 2) ** 2 * (np.eye(4) - np.outer(k, k))
        Q[self.u, self.u] = c.q_link_angle * dt * np.eye(self.cols.size)
        return F, Q

    def _normalise(self) -> np.ndarray:
        """k back to unit norm (w >= 0: a step below 180 degrees, so this is
        also sign continuity), covariance projected on its tangent. Returns
        the linear map applied to the state error."""
        f = self.ekf
        f.x, f.P, T = normalise_quaternion(f.x, f.P)
        return T
