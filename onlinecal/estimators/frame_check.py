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
from numba import njit

from ..factors import factor_for
from ..factors.stereo_pose import CONVERGED, GAUSS_NEWTON_STEPS
from ..model.measurement import predict_images
from ..model.noise import NoiseModel, noise_of
from ..model.sample import Sample
from ..model.setup import Setup
from ..numerics.rotations import exp_so3
from ..numerics.small_matrices import cholesky_into, substitute
from .gating import threshold

__all__ = ["ReferencePoseTest", "check_frame", "check_frame_pose", "coordinates",
           "deletion_drops", "pose_residuals", "screen_verdict", "screen_window", "verdict_of"]

#: frames one screening may delete (each costs a refit; two bad frames in
#: one early window are already a rare stream); a refit's screening, whose
#: deletions cost no refit, is bounded by its caller instead (:func:`verdict_of`)
DELETIONS = 2


class ReferencePoseTest:
    """The model computations of the pose test through the reference model
    (:func:`onlinecal.model.measurement.predict_images`, the rig's own
    triangulation), for any rig. A filter may pass a compiled equivalent
    of a stereo rig (``onlinecal.factors.stereo_pose.StereoPoseTest``) with the same two
    methods."""

    def __init__(self, setup: Setup):
        self.setup = setup
        self._factor = factor_for(setup)

    def points(self, s: Sample):
        """``(X, front)``: a stereo frame's triangulated points (P, 3) and
        which are finite with a positive depth in both cameras (a point
        triangulated behind a camera: its two images disagree); ``(None,
        every point)`` for pixel cameras, whose pose fit tests every point
        (the factor's ``reference_points``)."""
        return self._factor.reference_points(s)

    def fit(self, s: Sample, z, observed, use, sigma: float, X):
        """``(chi2, pose)``: chi-square of the ML pose of the points ``use``
        (inf if they give no pose) of the frame ``s`` (its images ``z`` and
        ``observed`` pairs, ``Sample.observed``) under image noise
        ``sigma``, started at the factor's ``start_pose`` (``X``: :meth:`points`;
        stereo: the Kabsch pose of the triangulated points, pixel cameras: PnP),
        and that pose (4x4, base frame; None without one)."""
        setup = self.setup
        start = self._factor.start_pose(s, use, X)
        if start is None:
            return np.inf, None
        obs = observed & use
        noise = sigma * s.row_scale(obs)           # each coordinate's (Sample.pixel_scale)
        T0 = setup.robot.fk(s.q) @ start
        R, p = T0[:3, :3], T0[:3, 3]
        scale, moved = 1.0 + np.abs(p).max(), np.inf
        for it in range(GAUSS_NEWTON_STEPS + 1):
            pred = predict_images(setup.robot, setup.rig, setup.object_points, R, p, s.q)
            r = (z - pred.uv)[obs].ravel() / noise
            if it == GAUSS_NEWTON_STEPS or moved < CONVERGED:
                break
            J = pred.H_pose[obs].reshape(-1, 6) / np.reshape(noise, (-1, 1))
            if not (np.all(np.isfinite(r)) and np.all(np.isfinite(J))):
                return np.inf, None
            try:
                d = np.linalg.solve(J.T @ J, J.T @ r)
            except np.linalg.LinAlgError:
                return np.inf, None
            R, p = exp_so3(d[:3]) @ R, p + d[3:]
            moved = np.abs(d[:3]).max() + np.abs(d[3:]).max() / scale
        if not np.all(np.isfinite(r)):
            return np.inf, None
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p
        return float(r @ r), pose


def check_frame(setup: Setup, s: Sample, probability: float, noise: NoiseModel | None = None,
                pose_test=None):
    """``(sample, reason, dropped)``: the frame with its rejected points set to
    NaN (or None with the rejection reason) and the number dropped, under
    the noise model ``noise`` (None: the rig's own ``image_sigma``); see
    :func:`check_frame_pose`."""
    return check_frame_pose(setup, s, probability, noise, pose_test)[:3]


def check_frame_pose(setup: Setup, s: Sample, probability: float,
                     noise: NoiseModel | None = None, pose_test=None):
    """:func:`check_frame` and the frame's ML object pose (4x4, base frame,
    through the nominal arm; None when rejected). ``pose_test`` computes
    the frame's points and pose fits (None: :class:`ReferencePoseTest`; a
    filter passes its compiled one)."""
    pose_test = pose_test or ReferencePoseTest(setup)
    sigma = noise_of(setup, noise).sigma
    z = s.images
    observed = s.observed()
    seen = observed.any(axis=0)
    n_seen = int(seen.sum())
    if n_seen < 3:
        return None, "too_few_points", 0, None
    X, front = pose_test.points(s)
    use = seen & front
    if use.sum() < 3:
        return None, "outlier_frame", 0, None

    def dof(points):
        return 2 * int(observed[:, points].sum()) - 6

    chi, pose = pose_test.fit(s, z, observed, use, sigma, X)
    while chi > threshold(dof(use), probability):
        if 2 * (n_seen - use.sum() + 1) >= n_seen or use.sum() - 1 < 3:
            return None, "outlier_frame", 0, None
        trials = {j: pose_test.fit(s, z, observed, use & (np.arange(use.size) != j), sigma, X)
                  for j in np.flatnonzero(use)}
        j = min(trials, key=lambda k: trials[k][0])
        use[j], (chi, pose) = False, trials[j]
    if 2 * (n_seen - use.sum()) >= n_seen:
        return None, "outlier_frame", 0, None
    return s.keep(use), None, int(n_seen - use.sum()), pose


def pose_residuals(setup: Setup, s: Sample, pose) -> np.ndarray:
    """The image residuals ``z - uv`` (the observed coordinates, image
    units, each over its noise scale, ``Sample.pixel_scale``) of the frame
    ``s`` at its pose-test pose ``pose`` (4x4, base frame;
    :func:`check_frame_pose`), through the reference model."""
    uv = predict_images(setup.robot, setup.rig, setup.object_points, pose[:3, :3], pose[:3, 3],
                        s.q).uv
    seen = s.observed()
    return (s.images - uv)[seen].ravel() / s.row_scale(seen)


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
        verdict = screen_verdict([coordinates([s]) for s in kept], fitted[3],
                                 *linearise(kept, fitted), probability, deleted)
        if verdict is None or verdict == "explained":
            return None if verdict is None else (kept, fitted)
        kept = kept[:verdict] + kept[verdict + 1:]
        fitted = fit_frames(kept, fitted)


def screen_verdict(own, residuals, J, C, probability: float, deleted: int):
    """One round of :func:`screen_window` on a fit of frames of ``own``
    coordinates each (its whitened ``residuals``, data rows frame by frame
    then the prior's, and ``(J, C)`` as ``linearise`` gives them), after
    ``deleted`` deletions:
    ``"explained"``, the index of the frame to delete, or None (which frame
    is bad is ambiguous, or ``DELETIONS`` frames are gone and the window
    is still unexplained)."""
    return verdict_of(own, float(residuals @ residuals), deletion_drops(residuals, J, C, own),
                      probability, deleted)


def verdict_of(own, total: float, drops, probability: float, deleted: int,
               together: bool = False):
    """:func:`screen_verdict` from the fit's sum of squares ``total`` and its
    frames' deletion ``drops`` (:func:`deletion_drops`), computed apart
    (a window fit spreads them over steps).

    With ``together`` (a refit's screening, whose caller bounds the frames
    it deletes instead of ``DELETIONS``), candidates that are each beyond
    their own gate are deleted together (a tuple of their indices) instead
    of the verdict being None: each is an outlier by its own test, whatever
    the others, and a deletion one frame at a time cannot separate them
    (the masking of several outliers), while deleting them all drops any
    frame that explains the others' excess with them. Candidates none of
    which is beyond its own gate stay None: which of them is bad is a
    guess."""
    own, drops = np.asarray(own), np.asarray(drops, dtype=float)
    rows = int(own.sum())
    each = 1 - (1 - probability) / own.size
    beyond = drops > np.array([threshold(int(m), each) for m in own])
    if _excess(total, rows, probability) <= 1 and not beyond.any():
        return "explained"
    if deleted == DELETIONS and not together:
        return None
    excess = np.array([_excess(total - d, rows - int(m), probability)
                       for d, m in zip(drops, own)])
    candidates = np.flatnonzero((excess <= 1) & (beyond | (not beyond.any())))
    if together and beyond.any() and candidates.size > 1:
        return tuple(candidates.tolist())
    if candidates.size > 1:
        return None
    return int(candidates[0]) if candidates.size else int(np.argmin(excess))


def deletion_drops(residuals, J, C, own, fitted: bool = True) -> np.ndarray:
    """How much a least-squares fit's sum of squares would drop if each frame
    were deleted (to first order; Cook and Weisberg 1982, ch. 3): frame k's
    residual ``r_k`` (its ``own[k]`` rows among the leading ``residuals``,
    Jacobian rows ``J_k``) against its covariance ``I - J_k C J_k^T`` (the
    hat matrix), ``r_k^T (I - J_k C J_k^T)^-1 r_k``; 0 where that is not
    positive definite (a frame the others cannot predict tells nothing
    about itself). With ``fitted`` False the frames are not in the fit
    (``C``): ``r_k`` is their prediction residual, of covariance
    ``I + J_k C J_k^T``, and the same quadratic form is what the sum of
    squares would rise by with them (exactly, for a linear model)."""
    return _drops(np.ascontiguousarray(residuals, dtype=float),
                  np.ascontiguousarray(J, dtype=float), np.ascontiguousarray(C, dtype=float),
                  np.asarray(own, dtype=np.int64), -1.0 if fitted else 1.0)


@njit(cache=True, error_model="numpy", nogil=True)
def _drops(residuals, J, C, own, sign):
    """:func:`deletion_drops` a frame at a time, compiled: per frame a
    Cholesky factor of ``I + sign J_k C J_k^T`` and one forward substitution
    (as numpy calls, their dispatch cost many frames' arithmetic)."""
    d = C.shape[0]
    out = np.zeros(own.size)
    start = 0
    for k in range(own.size):
        m = own[k]
        JC = np.zeros((m, d))
        for i in range(m):
            for a in range(d):
                v = J[start + i, a]
                if v != 0.0:
                    for b in range(d):
                        JC[i, b] += v * C[a, b]
        M = np.eye(m)
        for i in range(m):
            for j in range(i + 1):
                v = 0.0
                for b in range(d):
                    v += JC[i, b] * J[start + j, b]
                M[i, j] += sign * v
                M[j, i] = M[i, j]
        L = np.zeros((m, m))
        if cholesky_into(M, L):
            r = np.empty((m, 1))
            for i in range(m):
                r[i, 0] = residuals[start + i]
            substitute(L, r, False)
            out[k] = np.sum(r * r)
        start += m
    return out


def _excess(sum_squares: float, rows: int, probability: float) -> float:
    """A sum of squares over the chi2 gate of ``rows`` coordinates."""
    return sum_squares / threshold(rows, probability) if np.isfinite(sum_squares) \
        else float(np.inf)
