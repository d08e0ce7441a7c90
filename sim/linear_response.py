"""The first-order error covariance of a calibrator, without Monte Carlo.

A calibrator's estimate is a function of the image noise. Differentiating
it numerically with respect to every image coordinate of every frame (a
forward difference of ``STEP`` image sigmas, one full run per coordinate)
gives ``G``, and ``sigma^2 G G^T`` is the covariance the estimate would have
over noise draws if it were linear around this draw: ``P_lin``. A filter
whose reported covariance ``P`` is right to first order has every
eigenvalue of ``P^-1 P_lin`` at 1 (below 1 by the prior's share of P);
an eigenvalue above 1 is a direction in which it is overconfident. Unlike
NEES over a few dozen runs, this resolves the covariance's shape, not only
its trace, from one noise draw.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

import onlinecal as oc

from .scenario import World
from .stream import stream
from .study import run_online

__all__ = ["LinearResponse", "linear_response", "ratio_eigenvalues"]

#: the perturbation, in image sigmas: small for the nonlinearity, large for rounding
STEP = 1e-3


def ratio_eigenvalues(P, P_lin) -> np.ndarray:
    """Eigenvalues of ``P^-1 P_lin``, ascending (both symmetric, P definite)."""
    L = np.linalg.cholesky(P)
    W = np.linalg.solve(L, np.linalg.solve(L, P_lin).T)
    return np.linalg.eigvalsh(0.5 * (W + W.T))


@dataclass(frozen=True)
class LinearResponse:
    """At one checkpoint: the identifiable names, the reported covariance P
    and the first-order covariance P_lin (module doc) over them."""

    names: tuple
    P: np.ndarray
    P_lin: np.ndarray

    def eigenvalues(self, names=None) -> np.ndarray:
        """Eigenvalues of ``P^-1 P_lin`` (over ``names``, default all), ascending."""
        i = [self.names.index(n) for n in (names or self.names)]
        return ratio_eigenvalues(self.P[np.ix_(i, i)], self.P_lin[np.ix_(i, i)])


def linear_response(world: World, cfg: oc.Config, samples: int, checkpoints,
                    noise_seed: int = 0) -> dict:
    """``{checkpoint: LinearResponse}`` for one noise draw of ``world``'s
    stream; costs one run of ``samples`` frames per image coordinate."""
    frames = list(stream(world, samples=samples, noise_seed=noise_seed))
    base = run_online(world, cfg, samples, checkpoints, frames=frames)
    h = STEP * world.setup.rig.image_sigma
    G = {c: [] for c in base.estimates}
    for j, f in enumerate(frames):
        for cam in range(2):
            for idx in np.ndindex(f.uv_left.shape):
                uv = [f.uv_left.copy(), f.uv_right.copy()]
                uv[cam][idx] += h
                moved = list(frames)
                moved[j] = dataclasses.replace(f, uv_left=uv[0], uv_right=uv[1])
                run = run_online(world, cfg, samples, base.estimates, frames=moved)
                for c, x in run.estimates.items():
                    if j < c:                        # later frames cannot move it
                        assert run.names_at[c] == base.names_at[c], \
                            "a perturbation changed the rank test"
                        G[c].append((x - base.estimates[c]) / STEP)
    return {c: LinearResponse(base.names_at[c], base.cov[c], np.array(G[c]).T @ np.array(G[c]))
            for c in base.estimates}
