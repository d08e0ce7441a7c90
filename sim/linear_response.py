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


def _estimates(world: World, cfg: oc.Config, frames, checkpoints):
    cal = oc.Calibrator(world.setup, cfg)
    out = {}
    for k, s in enumerate(frames, start=1):
        e = cal.step(s)
        if k in checkpoints:
            names = tuple(n for n in cal.params.names if e.identifiable[n])
            out[k] = (names, np.array([e.link_errors[n] for n in names]),
                      cal.link_covariance(names))
    return out


def linear_response(world: World, cfg: oc.Config, samples: int, checkpoints,
                    noise_seed: int = 0) -> dict:
    """``{checkpoint: LinearResponse}`` for one noise draw of ``world``'s
    stream; costs one run of ``samples`` frames per image coordinate."""
    frames = list(stream(world, samples=samples, noise_seed=noise_seed))
    base = _estimates(world, cfg, frames, checkpoints)
    h = STEP * world.setup.rig.image_sigma
    G = {c: [] for c in base}
    for j, f in enumerate(frames):
        for cam in range(2):
            for idx in np.ndindex(f.uv_left.shape):
                uv = [f.uv_left.copy(), f.uv_right.copy()]
                uv[cam][idx] += h
                moved = list(frames)
                moved[j] = dataclasses.replace(f, uv_left=uv[0], uv_right=uv[1])
                for c, (names, x, _) in _estimates(world, cfg, moved, base).items():
                    if j < c:                        # later frames cannot move it
                        assert names == base[c][0], "a perturbation changed the rank test"
                        G[c].append((x - base[c][1]) / STEP)
    return {c: LinearResponse(base[c][0], base[c][2], np.array(G[c]).T @ np.array(G[c]))
            for c in base}
