"""Each tracked corner's noise relative to the others' (a log's
``pixel_scale``), its detector's shift and its blunders, estimated from
the corners themselves, so that what the log claims holds on images of
any making (docs/model.md "Where the scales come from").

A corner's error grows as its marker's border cell narrows in the image
(a marker seen small or at a steep angle): its sides' profiles are
shorter and the next edge nearer, and below the edge refinement's limit
the detector's own corners stand in (:mod:`.corners`), which blur pulls
inwards. So the corners are grouped by their marker's border cell in
pixels (``BINS``), and the groups are calibrated against the rigid
object: every camera image with a marker's corners or more has the
object's pose fitted to them (weighted least squares through the
camera's distortion, each group at its noise), and

- a group's variance is the sum of its squared residuals over the sum of
  their redundancies (one less each coordinate's leverage), iterated
  (Helmert): its fixed point is each group's noise when the corners'
  errors are independent. It is held at ``FLOOR`` pixels at least: a
  part of the error common to a marker's corners (its print, its
  lighting, the lens's model) moves the pose with it and leaves no
  residual, so below the floor the residuals do not tell how accurate
  a corner is. A group with less redundancy than ``MIN_REDUNDANCY``
  takes the noise of the nearest group with enough;
- the shift is an offset of each marker side's edge along its outward
  normal (the detector's shrinking of a marker, a print's ink bleed, a
  display gamma's asymmetric edge), linear in the side's own border
  cell within each group (:func:`_offset_columns`); corner j moves by
  the offsets of the two sides meeting at it through the inverse of
  their normals (``edge_directions`` for equal offsets). The offsets'
  coefficients are fitted jointly with every image's pose (the poses
  eliminated image by image: Gauss-Newton on the Schur complement). A
  common offset is not a change of depth: it scales each marker about
  its own centre, not the object about the camera;
- a corner whose squared studentised residual (over its group's noise
  and one less its leverage) exceeds ``BLUNDER`` is a blunder (another
  edge, a marker's sides refitted wrong: errors come a marker at a
  time): its marker is dropped and the pose fitted again, until none is
  left. An image whose test fails with two markers left drops them both
  (which of two disagreeing markers is wrong is not known, and a marker
  alone checks only its own two redundant coordinates); a marker seen
  alone keeps its corners when they pass, and when its sum of squares
  is within its chi-square's ``1 - FALSE_ALARM`` quantile.

The scales are the groups' noises over their RMS over every corner
kept, so the log's ``pixel_sigma`` (stated or ``"auto"``) is the RMS
corner noise and each corner's is ``pixel_sigma`` times its scale.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.stats import chi2

from ..model.cameras import CameraRig
from ..numerics.rotations import skew
from .corners import MIN_REACH

__all__ = ["BINS", "FLOOR", "corner_scales", "edge_directions", "group_noises"]

#: edges of the border-cell groups, pixels, and the width each group's
#: offset is given at (its offset changes linearly with the width)
BINS = (1.5, 2.2, 3.0, 4.4, 6.0)
WIDTHS = (1.0, 1.85, 2.6, 3.7, 5.2, 8.0)
#: the narrowest border cell (pixels) whose marker the sides' refit takes
#: (:mod:`.corners`: a profile of MIN_REACH is 0.45 of the cell)
OWN_CORNERS = MIN_REACH / 0.45
#: the least noise a group is given, pixels (module doc; docs/model.md)
FLOOR = 0.005
#: the least redundancy (coordinates less their share of the poses) of a group with a noise
MIN_REDUNDANCY = 20.0
#: a corner's squared studentised residual beyond this (5 of its sigmas; a
#: chance of 4e-6 for a corner whose noise is its group's) is a blunder
BLUNDER = 25.0
#: the fewest corners of an image with a pose (one marker's), and the false
#: alarm rate of the sum-of-squares test of a marker seen alone
MIN_CORNERS, FALSE_ALARM = 4, 1e-4
#: variance-component iterations, and pose iterations within each
ITERATIONS, POSE_ITERATIONS = 6, 4
#: the longest corner displacement per pixel of edge offset (:func:`edge_directions`)
EDGE_LIMIT = 3.0
#: the offsets' prior standard deviation, pixels (keeps a group seen in
#: single markers alone, whose offset is a depth, determined)
OFFSET_PRIOR = 1.0


def corner_scales(rig: CameraRig, object_points, pixels, cells):
    """``(pixels, scales)``: the corners ``pixels`` (N, C, P, 2; NaN: not
    found) of markers of border cell ``cells`` (N, C, P) pixels in the
    cameras of ``rig``, each moved by its group's shift and NaN where a
    blunder, and their scales (N, C, P; module doc), NaN where no corner is."""
    found = np.all(np.isfinite(pixels), axis=-1)
    group = np.digitize(np.nan_to_num(cells), BINS)
    per = _offset_columns(pixels, cells)
    kept, poses = found.copy(), {}
    sigma, offsets = np.ones(len(BINS) + 1), np.zeros(per.shape[-2])
    for _ in range(ITERATIONS):
        squares, redundancy = np.zeros_like(sigma), np.zeros_like(sigma)
        normal = np.diag(np.full(offsets.size, OFFSET_PRIOR ** -2))
        gradient = -offsets / OFFSET_PRIOR ** 2
        for k, c in zip(*np.nonzero(found.sum(axis=-1) >= MIN_CORNERS)):
            every = np.flatnonzero(found[k, c])
            g, D = group[k, c, every], per[k, c, every]           # D: (M, offsets, 2)
            w = np.repeat(1.0 / sigma[g], 2)
            uv = pixels[k, c, every] - np.einsum("mod,o->md", D, offsets)
            fit = _screened(rig.cameras[c], object_points[every], uv, w, poses.get((k, c)),
                            every // 4)
            if fit is None:
                kept[k, c] = False
                continue
            poses[k, c], keep, r, A, leverage = fit
            kept[k, c, every] = keep
            rows = np.repeat(keep, 2)
            np.add.at(squares, np.repeat(g, 2)[rows], r[rows] ** 2)
            np.add.at(redundancy, np.repeat(g, 2)[rows], 1.0 - leverage[rows])
            E = D[keep].transpose(0, 2, 1).reshape(-1, offsets.size) * w[rows, None]
            Q = np.linalg.qr(A[rows])[0]
            E = E - Q @ (Q.T @ E)                         # d whitened pixels / d offsets, poses out
            normal += E.T @ E
            gradient += E.T @ (r[rows] * w[rows])
        offsets = offsets + np.linalg.solve(normal, gradient)
        sigma = group_noises(squares, redundancy, sigma)
    scale = np.where(kept, sigma[group], np.nan)
    rms = np.sqrt(np.mean(scale[kept] ** 2)) if kept.any() else 1.0
    moved = np.where(kept[..., None], pixels - np.einsum("...od,o->...d", per, offsets), np.nan)
    return moved, scale / rms


def _offset_columns(pixels, cells) -> np.ndarray:
    """(..., P, 2 G, 2) each corner's displacement per pixel of edge offset
    of each group (G groups) at its middle width ``WIDTHS``, and per pixel
    of offset per pixel of border cell beyond it: each side of a marker
    has the offset of its own border cell's group and width (the sides of
    a marker seen at an angle differ; all four a marker's narrowest under
    ``OWN_CORNERS``, whose corners are the detector's), and a corner moves
    by the offsets of the two sides meeting at it (:func:`edge_directions`)."""
    q = pixels.reshape(pixels.shape[:-2] + (-1, 4, 2))
    inverse, n = _edge_inverse(q)
    # each side's extent across (the nearer of the other two corners), scaled
    # so that the narrowest side's is the marker's border cell ``cells``
    extent = np.minimum(np.abs(np.sum((np.roll(q, -2, axis=-2) - q) * n, axis=-1)),
                        np.abs(np.sum((np.roll(q, -3, axis=-2) - q) * n, axis=-1)))
    narrowest = np.nan_to_num(cells.reshape(extent.shape)[..., :1])
    with np.errstate(invalid="ignore", divide="ignore"):
        width = np.nan_to_num(narrowest * extent / extent.min(axis=-1, keepdims=True))
    # a marker the sides' refit refuses keeps the detector's corners, whose
    # shift follows its narrowest cell
    width = np.where(narrowest < OWN_CORNERS, narrowest, width)
    one = np.digitize(width, BINS)[..., None] == np.arange(len(BINS) + 1)
    side = np.concatenate([one, one * (width[..., None] - np.array(WIDTHS))], axis=-1)
    both = np.stack([np.roll(side, 1, axis=-2), side], axis=-2)     # sides j - 1 and j
    D = np.einsum("...ab,...bp->...pa", np.nan_to_num(inverse), both)
    return D.reshape(pixels.shape[:-1] + D.shape[-2:])


def edge_directions(pixels) -> np.ndarray:
    """(..., P, 2) each corner's displacement when both sides of its marker
    (object points 4 k .. 4 k + 3, in order around it) that meet at it
    move one pixel outwards along their normals: ``d`` with ``n1 . d =
    n2 . d = 1`` (``n1 + n2`` for a square), at most ``EDGE_LIMIT`` long
    (a corner of an interior angle under 39 degrees, a marker seen nearly
    edge-on, whose tip blur erodes rather than moves)."""
    inverse, _ = _edge_inverse(pixels.reshape(pixels.shape[:-2] + (-1, 4, 2)))
    return inverse.sum(axis=-1).reshape(pixels.shape)


def _edge_inverse(q):
    """``(inverse (..., 4, 2, 2), normals (..., 4, 2))`` of markers with
    corners ``q`` (..., 4, 2): the outward unit normal of each side j (from
    corner j to j + 1) and, per corner j, the map from the offsets of
    sides j - 1 and j to its displacement (``[n_{j-1}; n_j]`` inverted),
    scaled so that equal offsets move it at most ``EDGE_LIMIT``."""
    centre = q.mean(axis=-2, keepdims=True)
    side = np.roll(q, -1, axis=-2) - q
    n = np.stack([-side[..., 1], side[..., 0]], axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        n *= np.sign(np.sum(n * (q + 0.5 * side - centre), axis=-1, keepdims=True))
        N = np.stack([np.roll(n, 1, axis=-2), n], axis=-2)
        det = N[..., 0, 0] * N[..., 1, 1] - N[..., 0, 1] * N[..., 1, 0]
        inverse = np.stack([np.stack([N[..., 1, 1], -N[..., 0, 1]], axis=-1),
                            np.stack([-N[..., 1, 0], N[..., 0, 0]], axis=-1)],
                           axis=-2) / det[..., None, None]
        d = np.linalg.norm(inverse.sum(axis=-1), axis=-1)
        inverse *= np.minimum(1.0, EDGE_LIMIT / d)[..., None, None]
    return inverse, n


def _screened(cam, X, uv, w, pose, marker):
    """The pose fitted to the corners ``uv`` (of markers ``marker``) with
    their blunders dropped (module doc): ``(pose, keep (M,), residuals
    (2 M,), whitened Jacobian (2 M, 6), leverages (2 M,))``, the last
    three over every corner at the pose of those kept; None when no pose
    fits or the image's corners cannot be checked."""
    keep = np.ones(X.shape[0], dtype=bool)
    pose = pose or _start(cam, X, uv)
    if pose is None:
        return None
    while True:
        rows = np.repeat(keep, 2)
        pose = _fit(cam, X[keep], uv[keep], w[rows], pose)[0]
        r, A = _rows(cam, X, uv, w, *pose)
        leverage = np.zeros(r.size)
        leverage[rows] = np.einsum("ij,ji->i", A[rows], np.linalg.pinv(A[rows]))
        t = np.sum(((r * w) ** 2 / np.where(rows, np.maximum(1.0 - leverage, 1e-3), 1.0))
                   .reshape(-1, 2), axis=1)
        if np.all(t[keep] <= BLUNDER):
            left = np.unique(marker[keep])
            dof = 2 * keep.sum() - 6
            if left.size == 1 and np.sum((r * w)[rows] ** 2) > chi2.isf(FALSE_ALARM, dof):
                return None
            return pose, keep, r, A, leverage
        if np.unique(marker[keep]).size <= 2:
            return None
        worst = marker[keep][np.argmax(t[keep])]
        keep &= marker != worst


def group_noises(squares, redundancy, previous) -> np.ndarray:
    """Each group's noise (at least ``FLOOR``), from the nearest group
    (fewer cells first) with enough redundancy where its own has too
    little; ``previous`` when none has."""
    enough = redundancy >= MIN_REDUNDANCY
    if not enough.any():
        return previous
    own = np.sqrt(np.where(enough, squares / np.where(enough, redundancy, 1.0), np.nan))
    have = np.flatnonzero(enough)
    own = own[have[np.argmin(np.abs(np.arange(own.size)[:, None] - have[None]), axis=1)]]
    return np.maximum(own, FLOOR)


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
