"""Each tracked board corner's noise relative to the others' (a log's
``pixel_scale``) and its blunders, estimated from the corners themselves
(:mod:`.corner_noise` does the same for markers' corners).

A board's corners are saddle points (:func:`.boards.refine_saddles`):
the pattern about each is symmetric under a half turn, so ink bleed,
blur and exposure move its edges but not the corner, and no detector's
shift is estimated. Their noise grows as the squares narrow in the image
(``width``: a square's side in pixels over :data:`.boards.SQUARE_CELLS`, an AprilGrid
tag's border cell), so the corners are grouped by that width in the
marker model's groups (:data:`.corner_noise.BINS`) and each group's noise
calibrated against the rigid board: every view with ``MIN_CORNERS`` or
more has the board's pose fitted (weighted Gauss-Newton through the
camera's distortion, each group at its noise, all of one camera's views
at once), and

- a group's variance is the sum of its squared residuals over the sum of
  their redundancies, iterated (Helmert), at least ``FLOOR`` pixels, as
  for markers (:func:`.corner_noise.group_noises`);
- a corner whose squared studentised residual exceeds ``BLUNDER`` (a
  drawing over the board, a corner interpolated from a wrong marker, a
  neighbour's saddle) is dropped, the worst of its view first, and the
  pose fitted again, until none is left; a view left with fewer than
  ``MIN_CORNERS`` is dropped. Each of the ``ITERATIONS`` screens every
  corner found again at the groups' noise then.

A board that is not flat, or printed off scale, leaves residuals the
rigid fit cannot take up: they go into the groups' noise, which then
covers them.

The scales are the groups' noises over their RMS over every corner kept
(the log's ``pixel_sigma``, stated or ``"auto"``, is the RMS corner noise).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..model.cameras import Camera, CameraRig
from ..model.reconstruction import pnp_pose
from ..model.setup import Setup
from ..numerics.rotations import exp_batch, skew
from .corner_noise import BINS, BLUNDER, ITERATIONS, POSE_ITERATIONS, group_noises

__all__ = ["MIN_CORNERS", "board_scales"]

#: the fewest corners of a view that give the board's pose (a plane's
#: homography needs 4; 6 leave it redundancy)
MIN_CORNERS = 6


def board_scales(setup: Setup, pixels, widths):
    """``(pixels, scales)``: the board corners ``pixels`` (N, C, P, 2; NaN:
    not found) with their groups' ``widths`` (N, C, P) pixels, NaN where a
    blunder or in a view dropped, and their noise scales (N, C, P; module
    doc), NaN where no corner is."""
    found = np.all(np.isfinite(pixels), axis=-1)
    found &= (found.sum(axis=-1) >= MIN_CORNERS)[..., None]
    group = np.digitize(np.nan_to_num(widths), BINS)
    X = np.asarray(setup.object_points, float)
    views = [_Views(cam, X, pixels[:, c], found[:, c]) for c, cam in enumerate(setup.rig.cameras)]
    sigma = np.ones(len(BINS) + 1)
    for _ in range(ITERATIONS):
        squares, redundancy = np.zeros_like(sigma), np.zeros_like(sigma)
        for c, v in enumerate(views):
            r2, free = v.screened(1.0 / sigma[group[:, c]])
            g = group[:, c][v.kept]
            np.add.at(squares, g, r2[v.kept] * sigma[g] ** 2)      # whitened -> pixels^2
            np.add.at(redundancy, g, free[v.kept])
        sigma = group_noises(squares, redundancy, sigma)
    kept = np.stack([v.kept for v in views], axis=1)
    scale = np.where(kept, sigma[group], np.nan)
    rms = np.sqrt(np.mean(scale[kept] ** 2)) if kept.any() else 1.0
    return np.where(kept[..., None], pixels, np.nan), scale / rms


class _Views:
    """One camera's views of the board: the corners ``uv`` (N, P, 2) of
    the object points ``X`` (P, 3) where ``found`` (N, P), each view's pose
    (``R`` (N, 3, 3), ``t`` (N, 3); PnP's first) and, once :meth:`screened`,
    the corners ``kept``."""

    def __init__(self, camera: Camera, X, uv, found):
        self.camera, self.X = dataclasses.replace(camera, pose=np.eye(4)), X
        self.found = found.copy()
        self.uv = np.where(found[..., None], uv, 0.0)
        self.R, self.t = np.tile(np.eye(3), (len(uv), 1, 1)), np.zeros((len(uv), 3))
        rig = CameraRig((self.camera,), 1.0)
        for k in np.flatnonzero(found.any(axis=1)):
            start = pnp_pose(rig, X, np.where(found[k, :, None], uv[k], np.nan)[None])
            if start is None:
                self.found[k] = False
            else:
                self.R[k], self.t[k] = start[:3, :3], start[:3, 3]

    def screened(self, w):
        """Fit every view at the corners' weights ``w`` (N, P: one over
        their 1-sigma) from every corner found, then drop blunders (module
        doc); ``(squared whitened residual, redundancy)`` (N, P) of each
        corner at the end (``kept`` the corners left)."""
        self.kept = self.found.copy()
        iterations = POSE_ITERATIONS
        while True:
            r, A, H = self._fitted(w, iterations)
            leverage = np.einsum("npai,nij,npaj->np", A, np.linalg.inv(H), A)
            r2 = np.sum(r ** 2, axis=-1)
            free = np.where(self.kept, 2.0 - leverage, 0.0)
            test = np.where(self.kept, r2 / np.maximum(free / 2, 1e-3), -np.inf)
            worst = np.argmax(test, axis=1)
            bad = np.flatnonzero(test[np.arange(len(test)), worst] > BLUNDER)
            if bad.size == 0:
                return r2, free
            self.kept[bad, worst[bad]] = False
            few = self.kept.sum(axis=1) < MIN_CORNERS
            self.kept[few] = False
            iterations = 1                              # from the pose just fitted

    def _fitted(self, w, iterations: int):
        """Gauss-Newton of the pose of every view with ``MIN_CORNERS`` kept
        over those corners (weights ``w``), ``iterations`` steps: the
        whitened residuals (N, P, 2), Jacobian (N, P, 2, 6; rotation first,
        a left perturbation in the camera frame) and normal matrix (N, 6,
        6) at the end, zero where a corner is not kept (the normal matrix
        the identity in a view without a pose)."""
        n, P = self.kept.shape
        r, A, H = np.zeros((n, P, 2)), np.zeros((n, P, 2, 6)), np.tile(np.eye(6), (n, 1, 1))
        live = np.flatnonzero(self.kept.sum(axis=1) >= MIN_CORNERS)
        wk = np.where(self.kept[live], w[live], 0.0)[..., None]
        R, t = self.R[live], self.t[live]
        for step in range(iterations + 1):
            RX = np.einsum("nij,pj->npi", R, self.X)
            pred, J = self.camera.project(RX + t[:, None])
            A[live] = np.nan_to_num(np.concatenate([J @ -skew(RX), J], axis=-1) * wk[..., None])
            r[live] = np.nan_to_num((self.uv[live] - pred) * wk)
            H[live] = np.einsum("npai,npaj->nij", A[live], A[live])
            if step == iterations:
                self.R[live], self.t[live] = R, t
                return r, A, H
            delta = np.linalg.solve(H[live], np.einsum("npai,npa->ni", A[live], r[live])[..., None])
            R = exp_batch(np.ascontiguousarray(delta[:, :3, 0])) @ R
            t = t + delta[:, 3:, 0]
