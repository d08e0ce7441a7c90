"""Each tracked corner's noise relative to the others' (a log's
``pixel_scale``), its detector's shift and its blunders, estimated from
the corners themselves.

A corner's error grows as its marker's border cell narrows in the image
(a marker seen small or at a steep angle): its sides' profiles are
shorter and the next edge nearer, and below the edge refinement's limit
the detector's own corners stand in (:mod:`.corners`), which blur pulls
inwards. So the corners are grouped by their marker's border cell in
pixels (``BINS``), and the groups are calibrated against the rigid
object: every camera image with corners of two markers or more has the
object's pose fitted to them (weighted least squares through the
camera's distortion, each group at its noise), and

- a group's variance is the sum of its squared residuals over the sum of
  their redundancies (one less each coordinate's leverage), iterated
  (Helmert; Foerstner 1979): its fixed point is each group's noise when
  the corners' errors are independent. A group with less redundancy
  than ``MIN_REDUNDANCY`` takes the noise of the nearest group with enough;
- a group's shift is the mean of its residuals along each corner's
  outward diagonal (from its marker's centre): the detector's shrinking
  of a marker, which the object's known geometry exposes. A shift of
  every corner is a change of the object's depth, which the poses
  absorb, so the widest group with enough redundancy (the sides' refit
  of large markers, unbiased: docs/accuracy.md) is held at none;
- a corner beyond ``BLUNDER`` of its group's noise at the fitted pose is
  taken for a blunder (another edge, a corner of a marker mistaken) and
  dropped.

The scales are the groups' noises over their RMS over every corner
kept, so the log's ``pixel_sigma`` (stated or ``"auto"``) is the RMS
corner noise and each corner's is ``pixel_sigma`` times its scale.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..model.cameras import CameraRig
from ..numerics.rotations import skew

__all__ = ["BINS", "corner_scales", "outward"]

#: edges of the border-cell groups, pixels
BINS = (1.5, 2.2, 3.0, 4.4, 6.0)
#: the least redundancy (coordinates less their share of the poses) of a group with a noise
MIN_REDUNDANCY = 20.0
#: a corner whose squared residual over its group's noise exceeds this (10
#: standard deviations: far beyond a group's tail) is a blunder
BLUNDER = 100.0
#: variance-component iterations, and pose iterations within each
ITERATIONS, POSE_ITERATIONS = 6, 4


def corner_scales(rig: CameraRig, object_points, pixels, cells):
    """``(pixels, scales)``: the corners ``pixels`` (N, C, P, 2; NaN: not
    found) of markers of border cell ``cells`` (N, C, P) pixels in the
    cameras of ``rig``, each moved by its group's shift and NaN where a
    blunder, and their scales (N, C, P; module doc): 1 where no group has
    a noise, NaN where no corner is."""
    found = np.all(np.isfinite(pixels), axis=-1)
    group = np.digitize(np.nan_to_num(cells), BINS)
    out = outward(pixels)
    kept = found.copy()
    poses = {}
    sigma, shift = np.ones(len(BINS) + 1), np.zeros(len(BINS) + 1)
    for _ in range(ITERATIONS):
        squares, redundancy = np.zeros_like(sigma), np.zeros_like(sigma)
        moved, weight = np.zeros_like(sigma), np.zeros_like(sigma)
        for k, c in zip(*np.nonzero(kept.sum(axis=-1) >= 8)):
            i, every = np.flatnonzero(kept[k, c]), np.flatnonzero(found[k, c])
            g = group[k, c, i]
            cam, X = rig.cameras[c], object_points[i]
            uv = pixels[k, c, i] - shift[g, None] * out[k, c, i]
            w = np.repeat(1.0 / sigma[g], 2)
            pose = poses.get((k, c)) or _start(cam, X, uv)
            if pose is None:
                continue
            pose, r, A = _fit(cam, X, uv, w, pose)
            poses[k, c] = pose
            leverage = np.einsum("ij,ji->i", A, np.linalg.pinv(A))
            np.add.at(squares, np.repeat(g, 2), r ** 2)
            np.add.at(redundancy, np.repeat(g, 2), 1.0 - leverage)
            np.add.at(moved, g, np.sum(r.reshape(-1, 2) * out[k, c, i], axis=1))
            np.add.at(weight, g, 1.0)
            ge = group[k, c, every]
            r, _ = _rows(cam, object_points[every], pixels[k, c, every]
                         - shift[ge, None] * out[k, c, every], np.ones(2 * every.size), *pose)
            kept[k, c, every] = np.sum((r.reshape(-1, 2) / sigma[ge, None]) ** 2, axis=1) \
                <= BLUNDER
        shift = shift + np.where(weight > 0, moved / np.maximum(weight, 1.0), 0.0)
        enough = np.flatnonzero(redundancy >= MIN_REDUNDANCY)
        shift = shift - (shift[enough[-1]] if enough.size else 0.0)
        sigma = _filled(squares, redundancy, sigma)
    scale = np.where(kept, sigma[group], np.nan)
    rms = np.sqrt(np.mean(scale[kept] ** 2)) if kept.any() else 1.0
    moved = np.where(kept[..., None], pixels - shift[group][..., None] * out, np.nan)
    return moved, scale / rms


def outward(pixels) -> np.ndarray:
    """(..., P, 2) each corner's unit direction from its marker's centre
    (the mean of the marker's four corners, object points 4 k .. 4 k + 3);
    0 for a corner of four not all found (a board's partial view)."""
    corners = pixels.reshape(pixels.shape[:-2] + (-1, 4, 2))
    d = corners - corners.mean(axis=-2, keepdims=True)
    with np.errstate(invalid="ignore"):
        out = (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(pixels.shape)
    return np.where(np.isfinite(pixels) & ~np.isfinite(out), 0.0, out)


def _filled(squares, redundancy, previous) -> np.ndarray:
    """Each group's noise, from the nearest group (fewer cells first) with
    enough redundancy where its own has too little; ``previous`` when none has."""
    enough = redundancy >= MIN_REDUNDANCY
    if not enough.any():
        return previous
    own = np.sqrt(np.where(enough, squares / np.where(enough, redundancy, 1.0), np.nan))
    have = np.flatnonzero(enough)
    return own[have[np.argmin(np.abs(np.arange(own.size)[:, None] - have[None]), axis=1)]]


def _start(cam, X, uv):
    """The pose (rotation vector, translation) of object points ``X`` seen at
    ``uv``, from OpenCV's PnP of their normalised coordinates; None when it fails."""
    ab = cam.normalised(uv)
    ok, rvec, tvec = cv2.solvePnP(X, ab, np.eye(3), None, flags=cv2.SOLVEPNP_SQPNP)
    return (rvec.ravel(), tvec.ravel()) if ok else None


def _fit(cam, X, uv, w, pose):
    """Gauss-Newton of the pose from ``pose``, rows weighted by ``w``:
    ``(pose, residuals (2 M,), whitened Jacobian (2 M, 6))`` at its end."""
    rvec, t = pose
    for _ in range(POSE_ITERATIONS):
        r, A = _rows(cam, X, uv, w, rvec, t)
        step = np.linalg.lstsq(A, r * w, rcond=None)[0]
        rvec = cv2.Rodrigues(cv2.Rodrigues(step[:3])[0] @ cv2.Rodrigues(rvec)[0])[0].ravel()
        t = t + step[3:]
    return (rvec, t), *_rows(cam, X, uv, w, rvec, t)


def _rows(cam, X, uv, w, rvec, t):
    """Residuals (2 M,) of the pose ``rvec``, ``t`` and their Jacobian (2 M,
    6) over a rotation of the object (left) and its translation, rows
    weighted by ``w``."""
    RX = X @ cv2.Rodrigues(rvec)[0].T
    pred, J = cam.project(RX + t)
    A = np.concatenate([J @ -skew(RX), J], axis=-1).reshape(-1, 6) * w[:, None]
    return (uv - pred).ravel(), A
