"""Batch least-squares solves of the two-stage equations (Kay 1995, eqs. (33)
and (38)): the paper's "iterative least squares", the reference the online
two-stage filter (:mod:`onlinecal.filters.two_stage`) must converge to.

Stage 1 is a generalised least-squares fit of eq. (33) over all consecutive
frame pairs, weighted by the stacked covariance of the equation noise
(block-tridiagonal: consecutive equations share one reconstruction, the
MA(1) correlation of MODEL.md section 6(a)); the weights are refreshed at
each outer iteration. Stage 2 is the least squares of eq. (38) at fixed
stage-1 values; eq. (38) is linear in its unknowns, so one solve is exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import cholesky, lstsq, solve_triangular
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .rotations import left_jacobian
from .setup import Setup
from .two_stage_model import attitude, gmat, intervals, rotation_equation, translation_equation

__all__ = ["RotationSolution", "solve_rotation", "solve_translation"]


@dataclass(frozen=True, eq=False)
class RotationSolution:
    """``k`` (Hamilton, unit), ``angles`` (2n theta/alpha errors, 0 where not
    estimated), ``cov`` over ``[phi (3, left rotation vector of k), cols]``,
    ``chi2`` of the whitened equations."""

    k: np.ndarray
    angles: np.ndarray
    cov: np.ndarray
    chi2: float


def _equations(setup: Setup, frames, k, angles, cols):
    """Residuals ``-h`` (the paper's Z) and Jacobians of every frame pair, with
    the noise maps of the previous and the current reconstruction."""
    n = setup.robot.n
    e = np.zeros(4 * n)
    e[:2 * n] = angles
    att = [attitude(setup, f, e) for f in frames]
    zero = np.zeros(3)
    out = []
    for (fa, a), (fb, b) in zip(zip(frames, att), zip(frames[1:], att[1:])):
        m = intervals(setup, fa.t, fb.t)
        out.append(rotation_equation(k, m, a, b, zero, zero, cols))
    return out


def _stacked_whitener(frames, eqs):
    """Cholesky factor of the block-tridiagonal covariance of the stacked eq. (33) noise."""
    N = len(eqs)
    S = np.zeros((4 * N, 4 * N))
    for j, (_, _, _, Hp, Hn, qc) in enumerate(eqs):
        Cp, Cn = frames[j].C[:3, :3], frames[j + 1].C[:3, :3]
        Sn = Hn @ Cn @ Hn.T
        blk = slice(4 * j, 4 * j + 4)
        S[blk, blk] = Hp @ Cp @ Hp.T + Sn + np.trace(Sn) / 3 * np.outer(qc, qc)
        if j + 1 < N:
            cross = Hn @ Cn @ eqs[j + 1][3].T          # shared reconstruction of frame j + 1
            S[4 * j:4 * j + 4, 4 * j + 4:4 * j + 8] = cross
            S[4 * j + 4:4 * j + 8, 4 * j:4 * j + 4] = cross.T
    return cholesky(S, lower=True)


def solve_rotation(setup: Setup, frames, cols, k0, prior_std=None,
                   outer: int = 3) -> RotationSolution:
    """GLS fit of eq. (33) over ``frames`` (:class:`~onlinecal.two_stage_model.Frame`)
    for k and the theta/alpha errors ``cols`` (indices into the 2n), from
    ``k0`` and zero errors, with an optional Gaussian prior (std per col,
    centred at 0: the filter's initial state)."""
    cols = np.asarray(cols, int)
    n2 = 2 * setup.robot.n
    prior = None if prior_std is None else 1.0 / np.asarray(prior_std, float)
    phi = Rotation.from_quat(k0).as_rotvec()
    theta = np.concatenate([phi, np.zeros(cols.size)])

    def unpack(th):
        ang = np.zeros(n2)
        ang[cols] = th[3:]
        return Rotation.from_rotvec(th[:3]).as_quat(), ang

    for _ in range(outer):
        k, ang = unpack(theta)
        L = _stacked_whitener(frames, _equations(setup, frames, k, ang, cols))

        def fun(th, L=L):
            k, ang = unpack(th)
            r = np.concatenate([-eq[0] for eq in _equations(setup, frames, k, ang, cols)])
            r = solve_triangular(L, r, lower=True)
            return r if prior is None else np.concatenate([r, prior * th[3:]])

        def jac(th, L=L):
            k, ang = unpack(th)
            dk = 0.5 * gmat(k) @ left_jacobian(th[:3])     # k = Exp(phi): dk per dphi
            J = np.vstack([-np.hstack([eq[1] @ dk, eq[2]])
                           for eq in _equations(setup, frames, k, ang, cols)])
            J = solve_triangular(L, J, lower=True)
            return J if prior is None else np.vstack([J, np.hstack(
                [np.zeros((cols.size, 3)), np.diag(prior)])])

        sol = least_squares(fun, theta, jac=jac, method="lm", xtol=1e-14, ftol=1e-14)
        theta = sol.x
    Jf = jac(theta)
    cov = np.linalg.inv(Jf.T @ Jf)
    k, ang = unpack(theta)
    return RotationSolution(k, ang, 0.5 * (cov + cov.T), float(sol.fun @ sol.fun))


def solve_translation(setup: Setup, ref, frames, angles, k, E, cols, prior_mean, prior_cov):
    """Least squares of eq. (38) over ``frames`` against the reference frame
    ``ref``, at fixed stage-1 values (``angles`` (2n), ``k``), for ``s2 = [a/d
    errors (cols), rho, b_1..b_m, e_r]`` with the Gaussian prior
    ``(prior_mean, prior_cov)`` (the filter's initial state). Each equation is
    weighted by its centroid noise; eq. (38) is linear in s2, so one solve is
    exact. Returns ``(s2, cov)``, cov the least-squares covariance (stage 1
    taken as exact)."""
    n, m = setup.robot.n, setup.translation_degree
    e = np.zeros(4 * n)
    e[:2 * n] = angles
    att_ref = attitude(setup, ref, e)
    s0 = np.asarray(prior_mean, float)
    Lp = np.linalg.cholesky(np.linalg.inv(prior_cov))
    rows, rhs = [Lp.T], [np.zeros(s0.size)]
    for f in frames:
        h, H, R, _ = translation_equation(setup, f, ref, attitude(setup, f, e), att_ref, k, E,
                                          s0, cols, m)
        W = np.linalg.inv(np.linalg.cholesky(R))
        rows.append(W @ H)
        rhs.append(-W @ h)
    A, y = np.vstack(rows), np.concatenate(rhs)
    ds = lstsq(A, y)[0]
    cov = np.linalg.inv(A.T @ A)
    return s0 + ds, 0.5 * (cov + cov.T)
