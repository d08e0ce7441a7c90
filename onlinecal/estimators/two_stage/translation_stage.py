"""Stage 2 of Kay's calibrator: eq. (38) for the object's feature centroid
(docs/model.md section 7), one compiled call per frame
(:func:`equation_kernel`; why compiled: :mod:`.rotation_stage`), and the
stage-2 block of the joint filter's state.

State ``[a/d errors (identifiable), rho (2), b_1..b_m (3 each), e_r (3)]``:
the rotation centre at t = 0 as ``Q0 = E rho`` with ``E`` a basis
orthogonal to the rotation axis (the component along the axis is a gauge;
"Q0_z fixed" would fail for an axis perpendicular to z), the translation
polynomial in absolute time, and the reference frame's rig-frame centroid
error (sample 0 enters every equation, so its noise is a state, not white).

Eq. (38) is exactly linear in this state for given k and theta/alpha and
nonlinear in those; its update is the joint one of both stages
(:func:`onlinecal.estimators.two_stage.filter._translate`). A frame's
centroid error is correlated with its rotation error (the 6x6 pose
covariance; canonical correlation ~0.19 on the paper scenario), which
stage 1 has just estimated as its ``n_new``: for the current frame the
centroid is taken conditioned on it (``dx = B n + w``, the ``B n`` part a
stage-1 term of the joint covariance, ``w`` the noise here), so that the
correlation is not lost; the frames replayed at the switch, whose ``n``
stage 1 no longer holds, keep the unconditioned noise. ``P`` is the
stage-2 block of the joint covariance.

The centroid carries all the a/d information of a frame: the a/d errors
move the rig without rotating it, so every feature point gets the same
``D(t) v``; the other points only add orientation noise.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ...model.config import FilterConfig
from ...model.parameters import ParameterSet
from ...model.setup import Setup
from ...numerics.small_matrices import mv
from .equations import Attitude, Frame, frame_from, frame_record, translation_point
from .kernels import translation_step
from .workspace import TwoStageWorkspace

__all__ = ["TranslationStage", "axis_basis", "equation_kernel"]


def axis_basis(k) -> np.ndarray:
    """A (3, 2) orthonormal basis orthogonal to the rotation axis of k."""
    w = k[:3] if np.linalg.norm(k[:3]) > 1e-12 else np.array([0.0, 0.0, 1.0])
    return np.linalg.svd(w[None, :])[2][1:].T


@njit(cache=True, error_model="numpy", nogil=True)
def equation_kernel(x, x_lin, par, k, n_hat, n_slot, cols1, slots1, d1, q_v, q_b, mount, c, q,
                    H, C, q_ref, H_ref, m, t, tr, E, cols_ad, degree):
    """Stage 2's predict and eq. (38) for the current frame ``(q, H, C)``
    against the reference ``(q_ref, H_ref)`` (its centroid's error is the
    state's ``e_r``), ``m = (t - tr) / tau`` sample intervals later, at
    stage 1's arm ``par`` (theta/alpha estimated, a/d nominal) and k;
    ``n_hat``/``n_slot``: the frame's rotation error in stage 1
    (``n_slot = -1``: not held there), ``cols1``/``slots1``/``d1`` its
    theta/alpha columns, their slots and its size
    (:func:`.kernels.translation_step`); the cross-stage Jacobian H21,
    whose lever arms depend on the stage-2 state, is taken at ``x_lin``
    (the live path: ``x``; h is the same either way, eq. (38) being linear
    in the stage-2 state).

    Predict: ``F = I`` (random walks of the a/d errors, ``q_v``, and of
    b_1, ``q_b``). Returns ``(q, h, H22, R, H21)``: the diagonal of Q and
    the equation at ``x`` (z = 0; rows over this state, H21 over stage 1's
    of size d1); the update is the joint one of
    :func:`onlinecal.estimators.two_stage.filter._translate`."""
    nv = cols_ad.size
    q_diag = np.zeros(x.size)
    q_diag[:nv] = q_v
    if degree:
        q_diag[nv + 2:nv + 5] = q_b
    h, H22, R, H21 = translation_step(par, mount, c, q, H, C, q_ref, H_ref, k, m, t, tr, E, x_lin,
                                      cols_ad, cols1, slots1, d1, degree, n_hat, n_slot)
    return q_diag, h + mv(H22, x - x_lin), H22, R, H21


class TranslationStage:
    """Stage 2 (module doc): state ``x``, its block ``P`` of the joint covariance.
    ``cols`` index the 2n a/d errors it estimates; ``ref`` is the reference
    frame (the paper's t = 0); ``ws`` the hot path's constant description.
    A step assigns new ``x``/``P`` arrays, never writes into them."""

    def __init__(self, setup: Setup, cfg: FilterConfig, ws: TwoStageWorkspace, cols, ref: Frame,
                 E, prior):
        self.setup, self.cfg, self.ws, self.ref = setup, cfg, ws, ref
        self.cols = np.asarray(cols, np.int64)
        self.E = np.ascontiguousarray(E)
        self.prior = prior
        self.x, self.P = prior[0].copy(), prior[1].copy()
        self.t = ref.t

    @classmethod
    def start(cls, setup: Setup, cfg: FilterConfig, ws: TwoStageWorkspace, cols, ref: Frame,
              att_ref: Attitude, k) -> TranslationStage:
        """The stage at its prior, on the gauge basis of k: a/d errors 0
        (``[filter.initial_std]`` ``a``/``d``), the centre near the object
        (``centre``), b 0 (``translation``), the reference centroid's error
        with its reconstruction covariance."""
        E = axis_basis(k)
        cols = np.asarray(cols, np.int64)
        n, m, nv = setup.robot.n, setup.translation_degree, cols.size
        P_ref, C_ref = translation_point(setup, ref, att_ref)
        std = ParameterSet(setup.robot).prior_std(cfg)[2 * n + cols]
        x0 = np.concatenate([np.zeros(nv), E.T @ P_ref, np.zeros(3 * m + 3)])
        P0 = np.diag(np.concatenate([std ** 2, np.full(2, cfg.std_centre ** 2),
                                     np.full(3 * m, cfg.std_translation ** 2), np.zeros(3)]))
        P0[-3:, -3:] = C_ref
        return cls(setup, cfg, ws, cols, ref, E, (x0, P0))

    @property
    def dim(self) -> int:
        return self.x.size

    @property
    def nv(self) -> int:
        return self.cols.size

    def polynomial(self, x) -> np.ndarray:
        """The translation polynomial's ``b_1..b_m`` (m, 3) of a state ``x``."""
        m, nv = self.setup.translation_degree, self.nv
        return x[nv + 2:nv + 2 + 3 * m].reshape(m, 3)

    def centre(self, x, t: float) -> np.ndarray:
        """A point of the rotation axis at time t of a state ``x``: ``E rho + sum b_i t^i``."""
        b, nv = self.polynomial(x), self.nv
        return self.E @ x[nv:nv + 2] + sum(t ** i * b[i - 1] for i in range(1, len(b) + 1))

    def arguments(self, frame: Frame) -> tuple:
        """:func:`equation_kernel`'s arguments after stage 1's seven for a step to
        ``frame``: the process noise of the elapsed time
        (``[filter.process_noise]`` ``link_length``, ``translation``), the
        frames, the gauge basis, the a/d columns."""
        c, ws, ref = self.cfg, self.ws, self.ref
        dt = abs(frame.t - self.t)
        return (c.q_link_length * dt, c.q_translation * dt, ws.mount, ws.centroid, frame.q,
                frame.H, frame.C, ref.q, ref.H, (frame.t - ref.t) / ws.tau, frame.t,
                ref.t, self.E, self.cols, self.setup.translation_degree)

    def state(self) -> dict:
        """Everything but setup, config and workspace (:meth:`from_state`)."""
        return {"cols": self.cols, "ref": frame_record(self.ref), "E": self.E,
                "prior": list(self.prior), "x": self.x, "P": self.P, "t": self.t}

    @classmethod
    def from_state(cls, setup: Setup, cfg: FilterConfig, ws: TwoStageWorkspace,
                   st: dict) -> TranslationStage:
        s = cls(setup, cfg, ws, st["cols"], frame_from(st["ref"]), st["E"], tuple(st["prior"]))
        s.x, s.P, s.t = st["x"], np.ascontiguousarray(st["P"]), st["t"]
        return s
