"""Outlier tests for the early window, before a filter state exists
(docs/model.md section 10, "Initialisation").

Before the MAP fit there is no prediction to gate against, so each frame is
tested on its own: the object is rigid and known, so its per-frame
maximum-likelihood pose (Gauss-Newton on the reprojection error, started at
the triangulated Kabsch pose, or a PnP pose for pixel cameras) must explain
all ``M`` image coordinates of the points seen (``4 m`` for ``m`` points of a
stereo frame) with a chi-square of ``M - 6`` degrees of freedom,
its residuals whitened by the filter's noise model
(:class:`onlinecal.model.noise.NoiseModel`: the gate widens in image units with
its sigma, as the filter's own innovation gates do).
A frame beyond the gate loses its worst point (leave-one-out) while fewer
than half are gone and three remain, else it is ``outlier_frame``. A point
whose triangulated depth is not positive in both cameras is inconsistent
(its left and right images disagree) and is dropped the same way: a
measured point is never "behind the camera" on its own; that reason is kept
for a state that predicts it there.

This cannot see a wrong joint reading (the pose is relative to the rig), so
every MAP fit of the window is tested as a whole and frame by frame
against the others (:func:`screen_window`, deletion diagnostics): a window
the fit does not explain loses the one frame whose deletion explains the
rest, if exactly one does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..model.cameras import CameraRig
from ..model.measurement import predict_images
from ..model.noise import NoiseModel, noise_of
from ..model.reconstruction import frame_pose
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.rotations import exp_so3
from .gating import threshold

__all__ = ["check_frame", "coordinates", "deletion_drops", "screen_window"]

GAUSS_NEWTON_STEPS = 5

#: frames one screening may delete (each costs a refit; two bad frames in
#: one early window are already a rare stream)
DELETIONS = 2


def _pose_chi2(setup: Setup, s: Sample, z, use, sigma: float):
    """Chi-square of the ML pose of the points ``use`` (inf if they give no
    pose) under image noise ``sigma``, started at their reconstructed pose
    (``reconstruction.frame_pose``)."""
    front = s.keep(use)
    pose = frame_pose(setup.rig, setup.object_points, front)
    if pose is None:
        return np.inf
    T0 = setup.robot.fk(s.q) @ pose
    R, p = T0[:3, :3], T0[:3, 3]
    obs = front.observed()
    for _ in range(GAUSS_NEWTON_STEPS + 1):
        pred = predict_images(setup.robot, setup.rig, setup.object_points, R, p, s.q)
        r = (z - pred.uv)[obs].ravel() / sigma
        J = pred.H_pose[obs].reshape(-1, 6) / sigma
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
            return np.inf
        d = np.linalg.lstsq(J, r, rcond=None)[0]
        R, p = exp_so3(d[:3]) @ R, p + d[3:]
    return float(r @ r)


def _in_front(setup: Setup, s: Sample, seen) -> np.ndarray:
    """The points of ``seen`` a stereo frame triangulates in front of both
    cameras (pixel cameras: all of them; their pose fit tests the rest)."""
    if isinstance(setup.rig, CameraRig):
        return seen.copy()
    X, _ = setup.rig.triangulate(s.uv_left, s.uv_right)
    return seen & np.all(np.isfinite(X), axis=1) & np.all(setup.rig.to_cameras(X)[..., 2] > 0,
                                                          axis=0)


def check_frame(setup: Setup, s: Sample, probability: float, noise: NoiseModel | None = None):
    """``(sample, reason, dropped)``: the frame with its rejected points set to
    NaN (or None with the rejection reason) and the number dropped, under
    the noise model ``noise`` (None: the rig's own ``image_sigma``)."""
    sigma = noise_of(setup, noise).sigma
    z = s.images
    observed = s.observed()
    seen = observed.any(axis=0)
    n_seen = int(seen.sum())
    if n_seen < 3:
        return None, "too_few_points", 0
    use = _in_front(setup, s, seen)
    if use.sum() < 3:
        return None, "outlier_frame", 0

    def dof(points):
        return 2 * int(observed[:, points].sum()) - 6

    chi = _pose_chi2(setup, s, z, use, sigma)
    while chi > threshold(dof(use), probability):
        if 2 * (n_seen - use.sum() + 1) >= n_seen or use.sum() - 1 < 3:
            return None, "outlier_frame", 0
        trials = {j: _pose_chi2(setup, s, z, use & (np.arange(use.size) != j), sigma)
                  for j in np.flatnonzero(use)}
        j = min(trials, key=trials.get)
        use[j], chi = False, trials[j]
    if 2 * (n_seen - use.sum()) >= n_seen:
        return None, "outlier_frame", 0
    return s.keep(use), None, int(n_seen - use.sum())


def coordinates(frames: Sequence[Sample]) -> int:
    """Image coordinates the frames measure: 2 per observed (camera, point)
    pair (``Sample.observed``)."""
    return sum(2 * int(s.observed().sum()) for s in frames)


def screen_window(frames: Sequence[Sample], fit_frames, linearise, probability: float):
    """``(kept, fit)``: the early window without the frames it cannot explain,
    and its fit; None when which frame is bad is ambiguous.
    ``fit_frames(frames, start=None)`` is the MAP fit of frames (``(point,
    errors, cov, residuals)``, ``batch.fit``), started at ``start`` (an
    earlier fit) if given; ``linearise(frames, fit)`` is ``(J, C)``, the
    whitened Jacobian of the frames' coordinates at the fit and the fit's
    covariance, over the same parameters.

    A MAP fit explains the window if (a) its whitened residual (data and
    prior rows) is within the chi2 gate of the window's image coordinates
    (every fitted parameter has a prior row, so the residual has about as
    many degrees of freedom as coordinates; fitting makes it smaller: the
    test is conservative), and (b) every frame is predicted by the others:
    its deletion diagnostic (:func:`deletion_drops`, chi2 of its
    coordinates when it is good; no refit per frame) is within the gate of
    its coordinates at probability ``1 - (1 - probability) / frames``
    (Bonferroni: the window as a whole keeps the gate's false-alarm rate;
    (a) alone dilutes one bad frame among hundreds of coordinates). If
    not, a candidate is a frame whose deletion would leave a sum of squares
    within (a), among the frames failing (b) if any does. Exactly one
    candidate is deleted and the rest refitted and tested again. When
    several are candidates, the window cannot tell which frame is bad (a
    short window of ~30 parameters can absorb a wrong joint reading in
    more than one way): None, and the caller waits for more frames rather
    than guess. When none is, the frame whose deletion helps most goes
    (several bad frames), up to ``DELETIONS`` frames; a window still
    unexplained then is None too.
    """
    kept = list(frames)
    fitted = fit_frames(kept)
    for deleted in range(DELETIONS + 1):
        own = [coordinates([s]) for s in kept]
        rows, total = sum(own), float(fitted[3] @ fitted[3])
        drops = deletion_drops(fitted[3], *linearise(kept, fitted), kept)
        each = 1 - (1 - probability) / len(kept)
        beyond = [d > threshold(m, each) for d, m in zip(drops, own)]
        if _excess(total, rows, probability) <= 1 and not any(beyond):
            return kept, fitted
        if deleted == DELETIONS:
            return None
        excess = [_excess(total - d, rows - m, probability) for d, m in zip(drops, own)]
        candidates = [k for k, x in enumerate(excess)
                      if x <= 1 and (beyond[k] or not any(beyond))]
        if len(candidates) > 1:
            return None
        k = candidates[0] if candidates else int(np.argmin(excess))
        kept = kept[:k] + kept[k + 1:]
        fitted = fit_frames(kept, fitted)


def deletion_drops(residuals, J, C, frames: Sequence[Sample]) -> np.ndarray:
    """How much a least-squares fit's sum of squares would drop if each frame
    were deleted (to first order; Cook and Weisberg 1982, ch. 3): frame k's
    residual ``r_k`` (its rows among the leading ``residuals``, Jacobian
    rows ``J_k``) against its covariance ``I - J_k C J_k^T`` (the hat
    matrix), ``r_k^T (I - J_k C J_k^T)^-1 r_k``; 0 where that is singular
    (a frame the others cannot predict tells nothing about itself)."""
    out, start = np.zeros(len(frames)), 0
    for k, s in enumerate(frames):
        rows = slice(start, start + coordinates([s]))
        start = rows.stop
        Jk, r = J[rows], residuals[rows]
        try:
            out[k] = r @ np.linalg.solve(np.eye(r.size) - Jk @ C @ Jk.T, r)
        except np.linalg.LinAlgError:
            out[k] = 0.0
    return out


def _excess(sum_squares: float, rows: int, probability: float) -> float:
    """A sum of squares over the chi2 gate of ``rows`` coordinates."""
    return sum_squares / threshold(rows, probability) if np.isfinite(sum_squares) \
        else float(np.inf)
