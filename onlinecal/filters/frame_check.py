"""Outlier tests for the early window, before a filter state exists
(MODEL.md section 10, "Initialisation").

Before the MAP fit there is no prediction to gate against, so each frame is
tested on its own: the object is rigid and known, so its per-frame
maximum-likelihood pose (Gauss-Newton on the reprojection error, started at
the triangulated Kabsch pose) must explain all ``4 m`` image coordinates of
the ``m`` points seen with a chi-square of ``4 m - 6`` degrees of freedom.
A frame beyond the gate loses its worst point (leave-one-out) while fewer
than half are gone and three remain, else it is ``outlier_frame``. A point
whose triangulated depth is not positive in both cameras is inconsistent
(its left and right images disagree) and is dropped the same way: a
measured point is never "behind the camera" on its own; that reason is kept
for a state that predicts it there.

This cannot see a wrong joint reading (the pose is relative to the rig), so
after each MAP fit of the window :func:`worst_frame` tests every frame's
whitened residual against the chi2 quantile of its coordinates (a fitted
residual has fewer degrees of freedom than that, so the test is
conservative) and the filter refits without the worst one.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..batch import stacked_jacobian
from ..measurement import predict_images
from ..reconstruction import reconstruct_pose
from ..rotations import exp_so3
from ..sample import Sample
from ..setup import Setup
from .gating import frame_nis, threshold

__all__ = ["check_frame", "only_points", "unpredicted", "worst_frame"]

GAUSS_NEWTON_STEPS = 5


def _pose_chi2(setup: Setup, s: Sample, z, use):
    """Chi-square of the ML pose of the points ``use`` (inf if they give no
    pose), started at their Kabsch pose."""
    front = only_points(s, use)
    m = reconstruct_pose(setup.rig, setup.object_points, front.uv_left, front.uv_right)
    if not m.ok:
        return np.inf
    T0 = setup.robot.fk(s.q) @ m.pose
    R, p = T0[:3, :3], T0[:3, 3]
    for _ in range(GAUSS_NEWTON_STEPS + 1):
        pred = predict_images(setup.robot, setup.rig, setup.object_points, R, p, s.q)
        r = (z - pred.uv)[:, use].ravel() / setup.rig.image_sigma
        J = pred.H_pose[:, use].reshape(-1, 6) / setup.rig.image_sigma
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return np.inf
        d = np.linalg.lstsq(J, r, rcond=None)[0]
        R, p = exp_so3(d[:3]) @ R, p + d[3:]
    return float(r @ r)


def check_frame(setup: Setup, s: Sample, probability: float):
    """``(sample, reason, dropped)``: the frame with its rejected points set to
    NaN (or None with the rejection reason) and the number dropped."""
    z = np.stack([s.uv_left, s.uv_right])
    seen = np.all(np.isfinite(z), axis=(0, 2))
    if seen.sum() < 3:
        return None, "too_few_points", 0
    X, _ = setup.rig.triangulate(s.uv_left, s.uv_right)
    use = seen & np.all(np.isfinite(X), axis=1) & np.all(setup.rig.to_cameras(X)[..., 2] > 0,
                                                          axis=0)
    if use.sum() < 3:
        return None, "outlier_frame", 0
    chi = _pose_chi2(setup, s, z, use)
    while chi > threshold(4 * int(use.sum()) - 6, probability):
        if 2 * (seen.sum() - use.sum() + 1) >= seen.sum() or use.sum() - 1 < 3:
            return None, "outlier_frame", 0
        trials = {j: _pose_chi2(setup, s, z, use & (np.arange(use.size) != j))
                  for j in np.flatnonzero(use)}
        j = min(trials, key=trials.get)
        use[j], chi = False, trials[j]
    if 2 * (seen.sum() - use.sum()) >= seen.sum():
        return None, "outlier_frame", 0
    return only_points(s, use), None, int(seen.sum() - use.sum())


def only_points(s: Sample, keep) -> Sample:
    """The frame with every point outside ``keep`` (P,) set to NaN (not seen)."""
    keep = np.asarray(keep)[:, None]
    return Sample(s.t, s.q, np.where(keep, s.uv_left, np.nan), np.where(keep, s.uv_right, np.nan))


def worst_frame(residuals, frames: Sequence[Sample], probability: float) -> int | None:
    """Index of the frame whose whitened residuals (the leading rows of a
    fit's residual vector, frame by frame) lie furthest beyond the chi2 gate
    of its coordinates, or None if every frame passes."""
    worst, excess, start = None, 0.0, 0
    for k, s in enumerate(frames):
        rows = 4 * int(np.all(np.isfinite(np.stack([s.uv_left, s.uv_right])), axis=(0, 2)).sum())
        r = residuals[start:start + rows]
        start += rows
        ratio = float(r @ r) / threshold(rows, probability)
        if ratio > 1 and ratio > excess:
            worst, excess = k, ratio
    return worst


def unpredicted(setup: Setup, layout, frames: Sequence[Sample], cols, fit_frames,
                probability: float, params=None) -> list[int]:
    """Frames of a short window that a fit of the others does not predict:
    deletion diagnostics for the initial fit, where a wrong joint reading is
    absorbed by the fit that includes it (10 frames, ~20 parameters). Frame
    k's whitened residual ``r`` against ``fit_frames(others)`` (point,
    errors, covariance over ``cols``) has covariance ``J C J^T + I``; its NIS
    beyond the chi2 gate of its coordinates flags it. ``params``: the
    estimated parameters (``ParameterSet``; default the link errors)."""
    out = []
    for k, s in enumerate(frames):
        point, e, cov, _ = fit_frames(list(frames[:k]) + list(frames[k + 1:]))
        r, J = stacked_jacobian(setup, layout, point, e, [s], params)
        J = J[:, cols]
        if frame_nis(r, J @ cov @ J.T + np.eye(r.size)) > threshold(r.size, probability):
            out.append(k)
    return out
