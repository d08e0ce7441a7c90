"""Batch least-squares solves of the two-stage equations (Kay 1995, eqs. (33)
and (38)): the paper's "iterative least squares", the reference the online
two-stage filter (:mod:`onlinecal.estimators.two_stage.filter`) must converge to.

Stage 1 is the maximum-likelihood fit of the attitudes whose consecutive
differences eq. (33) takes (equivalent to the generalised least squares of
eq. (33) with its block-tridiagonal MA(1) covariance, docs/model.md section
6(a), without that objective's parameter-dependent weights). Stage 2 is
the least squares of eq. (38) at fixed stage-1 values; eq. (38) is linear
in its unknowns, so one solve is exact. The joint fit minimises both at
once over every unknown: what the filter's joint update
(:mod:`.joint`) converges to once stage 2 runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lstsq
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from ...model.setup import Setup
from ...numerics.rotations import skew
from .equations import Frame, TranslationLayout, attitude, translation_equation

__all__ = ["RotationSolution", "TranslationProblem", "solve_joint", "solve_rotation",
           "solve_translation"]


@dataclass(frozen=True, eq=False)
class RotationSolution:
    """``k`` (Hamilton, unit), ``angles`` (2n theta/alpha errors, 0 where not
    estimated), ``cov`` over ``[rotation vector of k (3), cols]``,
    ``chi2`` of the whitened residuals."""

    k: np.ndarray
    angles: np.ndarray
    cov: np.ndarray
    chi2: float


@dataclass(frozen=True, eq=False)
class TranslationProblem:
    """Stage 2's fixed inputs to the batch solves: the reference frame
    ``ref`` (the paper's t = 0), the ``layout`` of the stage-2 state
    (:class:`.equations.TranslationLayout`) and its Gaussian prior
    ``(prior_mean, prior_cov)`` (the filter's initial stage-2 state)."""

    ref: Frame
    layout: TranslationLayout
    prior_mean: np.ndarray
    prior_cov: np.ndarray

    @classmethod
    def of(cls, stage) -> TranslationProblem:
        """The problem the filter's stage 2 ``stage``
        (:class:`.translation_stage.TranslationStage`) solves online: its
        reference frame, gauge basis, a/d columns and prior."""
        return cls(stage.ref, TranslationLayout(stage.E, stage.cols), *stage.prior)


def _rotation_residuals(setup: Setup, frames, cols, prior_std):
    """:func:`solve_rotation`'s whitened residuals as a function of
    ``[rotation vector of k (3), of the first attitude's correction (3),
    theta/alpha errors (cols)]``, prior rows included, and the frames'
    rig-frame rotation errors (N, 3) before whitening."""
    n = setup.robot.n
    prior = np.zeros(cols.size) if prior_std is None else 1.0 / np.asarray(prior_std, float)
    whiten = np.array([np.linalg.inv(np.linalg.cholesky(f.C[:3, :3])) for f in frames])
    steps = [(f.t - frames[0].t) / setup.sample_interval for f in frames]
    R00 = setup.robot.fk(frames[0].q)[:3, :3] @ frames[0].H[:3, :3]
    qs, RH = np.array([f.q for f in frames]), np.array([f.H[:3, :3] for f in frames])

    def fun(th):
        e = np.zeros(4 * n)
        e[cols] = th[6:]
        R0 = Rotation.from_rotvec(th[3:6]).as_matrix() @ R00
        Rp = Rotation.from_rotvec(np.multiply.outer(steps, th[:3])).as_matrix() @ R0
        RT = setup.robot.with_errors(e).fk(qs)[:, :3, :3]
        err = Rotation.from_matrix(RT @ RH @ np.swapaxes(Rp, 1, 2)).as_rotvec()
        rig = np.einsum("jcb,jc->jb", RT, err)
        return np.concatenate([np.einsum("jab,jb->ja", whiten, rig).ravel(),
                               prior * th[6:]]), rig

    return fun


def solve_rotation(setup: Setup, frames, cols, k0, prior_std=None) -> RotationSolution:
    """Maximum-likelihood fit of the orientations behind eq. (33) over
    ``frames`` (:class:`~onlinecal.estimators.two_stage.equations.Frame`) for k, the
    attitude at the first frame and the theta/alpha errors ``cols``
    (indices into the 2n), from ``k0`` and zero errors, with an optional
    Gaussian prior on the errors (std per col, centred at 0: the filter's).

    Eq. (33) differences consecutive measured attitudes; its generalised
    least squares with the block-tridiagonal MA(1) covariance is this fit
    of the undifferenced attitudes ``q(j) = K^j q(0)`` with q(0) unknown
    (docs/model.md section 7's advice for sample 0). The level form is used
    because the differenced weights depend on the parameters and, whitened
    near their smallest eigenvalues, make that objective fragile. Residual
    per frame: the rig-frame rotation error of the reconstruction,
    ``R_T^T Log(R_T R_H R_pred^T)``, whitened by its covariance; the
    Jacobian is scipy's three-point difference (a reference, not a hot path)."""
    cols = np.asarray(cols, int)
    residuals = _rotation_residuals(setup, frames, cols, prior_std)

    def fun(th):
        return residuals(th)[0]

    th0 = np.concatenate([Rotation.from_quat(k0).as_rotvec(), np.zeros(3 + cols.size)])
    sol = least_squares(fun, th0, jac="3-point", xtol=1e-13, ftol=1e-13)
    cov = np.linalg.inv(sol.jac.T @ sol.jac)
    keep = np.r_[0:3, 6:6 + cols.size]
    cov = cov[np.ix_(keep, keep)]
    angles = np.zeros(2 * setup.robot.n)
    angles[cols] = sol.x[6:]
    return RotationSolution(Rotation.from_rotvec(sol.x[:3]).as_quat(), angles,
                            0.5 * (cov + cov.T), float(sol.fun @ sol.fun))


def solve_joint(setup: Setup, frames, cols1, k0, prior_std, stage2: TranslationProblem,
                conditioned_from: int):
    """Both fits at once: the residuals of :func:`solve_rotation` over
    ``frames`` and of :func:`solve_translation` over ``frames[1:]`` against
    ``stage2.ref = frames[0]``, each with its prior, minimised over k, the
    first attitude, the theta/alpha errors ``cols1`` and the stage-2 state
    (``stage2.layout``: a/d errors, rho, b, e_r), eq. (38) evaluated at the
    fit's own k and theta/alpha. From frame ``conditioned_from`` on, a frame's centroid
    error is taken given its rotation error n, as the filter takes it
    (``dx = B n + w``, :func:`.kernels.translation_step`): its eq. (38)
    residual is ``h - R_T B n`` in the covariance of ``w``, so the frame's
    two residuals are the factors ``p(n) p(w)`` of its pose error. Returns
    ``(angles (2n), s2)``."""
    n, ref = setup.robot.n, stage2.ref
    cols1 = np.asarray(cols1, int)
    rotation = _rotation_residuals(setup, frames, cols1, prior_std)
    Lp = np.linalg.cholesky(np.linalg.inv(stage2.prior_cov))
    s0, d1 = np.asarray(stage2.prior_mean, float), 6 + cols1.size
    c = setup.object_points.mean(axis=0)
    split = {}                                      # frame -> (B, covariance of w), rig frame
    for j, f in enumerate(frames[conditioned_from:], start=conditioned_from):
        A = np.hstack([-skew(f.H[:3, :3] @ c + f.H[:3, 3]), np.eye(3)])
        Cxn = A @ f.C[:, :3]
        B = Cxn @ np.linalg.inv(f.C[:3, :3])
        split[j] = B, A @ f.C @ A.T - B @ Cxn.T

    def fun(th):
        e = np.zeros(4 * n)
        e[cols1] = th[6:d1]
        k = Rotation.from_rotvec(th[:3]).as_quat()
        s2 = th[d1:]
        att_ref = attitude(setup, ref, e)
        res1, rig = rotation(th[:d1])
        res = [res1, Lp.T @ (s2 - s0)]
        for j, f in enumerate(frames[1:], start=1):
            att = attitude(setup, f, e)
            h, _, R, _ = translation_equation(setup, f, ref, att, att_ref, k, stage2.layout, s2)
            if j in split:
                B, W = split[j]
                h, R = h - att.RT @ B @ rig[j], att.RT @ W @ att.RT.T
            res.append(np.linalg.solve(np.linalg.cholesky(R), h))
        return np.concatenate(res)

    th0 = np.concatenate([Rotation.from_quat(k0).as_rotvec(), np.zeros(3 + cols1.size), s0])
    sol = least_squares(fun, th0, jac="3-point", xtol=1e-12, ftol=1e-12)
    angles = np.zeros(2 * n)
    angles[cols1] = sol.x[6:d1]
    return angles, sol.x[d1:]


def solve_translation(setup: Setup, frames, angles, k, stage2: TranslationProblem):
    """Least squares of eq. (38) over ``frames`` against the reference frame
    ``stage2.ref``, at fixed stage-1 values (``angles`` (2n), ``k``), for
    ``s2 = [a/d errors, rho, b_1..b_m, e_r]`` (``stage2.layout``) with the
    Gaussian prior ``(stage2.prior_mean, stage2.prior_cov)`` (the filter's
    initial state). Each equation is weighted by its centroid noise; eq.
    (38) is linear in s2, so one solve is exact. Returns ``(s2, cov)``, cov
    the least-squares covariance (stage 1 taken as exact)."""
    n, ref = setup.robot.n, stage2.ref
    e = np.zeros(4 * n)
    e[:2 * n] = angles
    att_ref = attitude(setup, ref, e)
    s0 = np.asarray(stage2.prior_mean, float)
    Lp = np.linalg.cholesky(np.linalg.inv(stage2.prior_cov))
    rows, rhs = [Lp.T], [np.zeros(s0.size)]
    for f in frames:
        h, H, R, _ = translation_equation(setup, f, ref, attitude(setup, f, e), att_ref, k,
                                          stage2.layout, s0)
        W = np.linalg.inv(np.linalg.cholesky(R))
        rows.append(W @ H)
        rhs.append(-W @ h)
    A, y = np.vstack(rows), np.concatenate(rhs)
    ds = lstsq(A, y)[0]
    cov = np.linalg.inv(A.T @ A)
    return s0 + ds, 0.5 * (cov + cov.T)
