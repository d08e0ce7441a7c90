"""Stage 2 of Kay's calibrator: a filterpy ``ExtendedKalmanFilter`` on
eq. (38) for the object's feature centroid (MODEL.md section 7).

State ``[a/d errors (identifiable), rho (2), b_1..b_m (3 each), e_r (3)]``:
the rotation centre at t = 0 as ``Q0 = E rho`` with ``E`` a basis
orthogonal to the rotation axis (the component along the axis is a gauge;
"Q0_z fixed" would fail for an axis perpendicular to z), the translation
polynomial in absolute time, and the reference frame's rig-frame centroid
error (sample 0 enters every equation, so its noise is a state, not white).

Eq. (38) is exactly linear in this state for given k and theta/alpha, so
with the measurement noise of the current centroid alone this filter is the
recursive (regularised) least squares of eq. (38) that
:func:`onlinecal.two_stage_batch.solve_translation` solves in one go. A
frame's centroid error is correlated with its rotation error (the 6x6 pose
covariance; canonical correlation ~0.19 on the paper scenario), which
stage 1 has just estimated as its ``n_new``: for the current frame the
centroid is taken conditioned on it (``dx = B n + w``, the ``B n`` part a
stage-1 term of the joint covariance, ``w`` the noise here), so that the
correlation is not lost; the frames replayed at the switch, whose ``n``
stage 1 no longer holds, keep the unconditioned noise. Its
own ``P`` is that least-squares covariance and sets the gain; the honest
covariance, with stage 1's errors, is :class:`.consider.JointCovariance`'s.

The centroid carries all the a/d information of a frame: the a/d errors
move the rig without rotating it, so every feature point gets the same
``D(t) v``; the other points only add orientation noise.
"""

from __future__ import annotations

import numpy as np

from ..config import FilterConfig
from ..setup import Setup
from ..two_stage_model import Attitude, Frame, translation_point
from ..two_stage_workspace import TwoStageWorkspace
from .rotation_stage import new_ekf

__all__ = ["TranslationStage", "axis_basis"]


def axis_basis(k) -> np.ndarray:
    """A (3, 2) orthonormal basis orthogonal to the rotation axis of k."""
    w = k[:3] if np.linalg.norm(k[:3]) > 1e-12 else np.array([0.0, 0.0, 1.0])
    return np.linalg.svd(w[None, :])[2][1:].T


class TranslationStage:
    """The EKF on eq. (38) (module doc). ``cols`` index the 2n a/d errors it
    estimates; ``ref`` is the reference frame (the paper's t = 0); ``ws``
    the hot path's constant description."""

    def __init__(self, setup: Setup, cfg: FilterConfig, ref: Frame, att_ref: Attitude, k,
                 cols, ws: TwoStageWorkspace):
        self.setup, self.cfg, self.ref, self.ws = setup, cfg, ref, ws
        self.E = axis_basis(k)
        self.cols = np.asarray(cols, np.int64)
        n, m, nv = setup.robot.n, setup.translation_degree, self.cols.size
        P_ref, C_ref = translation_point(setup, ref, att_ref)
        std = np.where(self.cols < n, cfg.std_a, cfg.std_d)
        # a priori the centre is near the object (the lever prior of [filter.initial_std])
        x0 = np.concatenate([np.zeros(nv), self.E.T @ P_ref, np.zeros(3 * m + 3)])
        P0 = np.diag(np.concatenate([std ** 2, np.full(2, cfg.std_centre ** 2),
                                     np.full(3 * m, cfg.std_translation ** 2), np.zeros(3)]))
        P0[-3:, -3:] = C_ref
        self.ekf = new_ekf(x0, P0, 3)
        self.prior = (x0.copy(), P0.copy())
        self.t = ref.t
        self._z = np.zeros(3)
        self._F = np.eye(x0.size)                # random walks only

    @property
    def dim(self) -> int:
        return self.ekf.dim_x

    @property
    def nv(self) -> int:
        return self.cols.size

    def polynomial(self) -> np.ndarray:
        """The translation polynomial's ``b_1..b_m`` (m, 3) of the state."""
        m, nv = self.setup.translation_degree, self.nv
        return self.ekf.x[nv + 2:nv + 2 + 3 * m].reshape(m, 3)

    def centre(self, t: float) -> np.ndarray:
        """A point of the rotation axis at time t: ``E rho + sum b_i t^i``."""
        b, nv = self.polynomial(), self.nv
        return self.E @ self.ekf.x[nv:nv + 2] + sum(t ** i * b[i - 1]
                                                    for i in range(1, len(b) + 1))

    def predict(self, t: float) -> np.ndarray:
        """Random walks of the a/d errors and of b_1 (``[filter.process_noise]``
        ``link_length``, ``translation``); returns the process noise Q."""
        f, c, nv = self.ekf, self.cfg, self.nv
        dt = abs(t - self.t)
        q = np.zeros(f.dim_x)
        q[:nv] = c.q_link_length * dt
        if self.setup.translation_degree:
            q[nv + 2:nv + 5] = c.q_translation * dt
        f.F, f.Q = self._F, np.diag(q)
        f.predict()
        self.t = t
        return f.Q

    def equation(self, frame: Frame, errors, k, cols1, slots1, d1, n_hat=None, n_slot=-1):
        """Eq. (38) at the current state and link ``errors``
        (``two_stage_model.translation_equation``): ``(h, H22, R, H21)``,
        H21 over the rotation stage's state of size d1 (``slots1``: where
        its theta/alpha ``cols1`` sit; k occupies its first four slots;
        ``n_hat``/``n_slot``: the frame's rotation error in stage 1,
        :meth:`.TwoStageWorkspace.translation_rows`)."""
        return self.ws.translation_rows(frame, self.ref, errors, k, self.E, self.ekf.x, self.cols,
                                        cols1, slots1, d1, n_hat, n_slot)

    def update(self, h, H, R):
        """The least-squares update (module doc); filterpy keeps K."""
        self.ekf.update(self._z, lambda _: H, lambda _: h, R=R)
