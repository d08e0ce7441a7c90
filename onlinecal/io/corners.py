"""A marker's corners from its four sides (``onlinecal track``'s corner
refinement ``"edges"``).

A corner detector looks at the few pixels around a corner, where blur
rounds the black square's tip off: its corner sits inside the true one
(``cv2.cornerSubPix``: 0.23-0.34 px on the renders of docs/accuracy.md),
a scale bias of the whole marker. The sides carry the information
without that bias. Each side is sampled (bilinearly) along its normal at
points spread over its middle (``ENDS`` of its length left out at both
ends, where the neighbouring side's blur reaches), points on the side as
the lens bends it (the straight side between the corners' normalised
coordinates, projected: a profile centred on the chord instead sits off
the bent edge by its sagitta, and its ends' levels, still in the blur,
pull the corners towards the image centre by 0.003-0.007 px), and each
profile gives an edge point:

- across a side the image is a blurred step from black (inside) to white,
  and for any symmetric blur the step's area is the sharp step's: a
  profile over ``[-r, r]`` normalised by its ends' levels (``lo`` inside,
  ``hi`` outside: the mean of the samples within ``END_BAND`` of each
  end) has its edge at ``e = r - integral of (I - lo) / (hi - lo)``, every
  sample weighing in (0.002 px per corner without noise; a peak or a
  threshold crossing uses two samples and follows the pixel grid's phase,
  0.09 px per profile);
- a profile shorter than ``AREA_REACH`` (a border cell of under 4.4 px:
  its ends are not yet at the levels, and the next edge, a cell in, is
  near) takes the centroid of its positive slope within ``WINDOW`` of the
  slope's peak instead.

The edge points are taken to normalised coordinates through the camera's
distortion (where a marker's sides are straight:
:meth:`onlinecal.model.cameras.Camera.normalised`), a line is fitted to
each side (total least squares, trimmed of points a profile took from
something else) and adjacent lines meet at the corners, which are
projected back to pixels. ``PASSES`` passes each sample the sides between
the last pass's corners, so that the profiles are centred on the edge.
The log keeps raw pixels; only these edge points are undistorted.

A profile reaches ``REACH`` pixels to each side, and less on a marker seen
narrow: up to ``0.45`` of its border cell (the black border is one of the
``cells`` across; the next edge is a cell in). A marker whose cell is
narrower than ``MIN_REACH / 0.45`` pixels (seen at a steep angle) gives
no refit, nor does one whose corners would move more than ``MAX_MOVE``:
``onlinecal track`` keeps the detector's own corners for them (0.7-1.1 px
RMS there), with their own noise (:mod:`.corner_noise`).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..model.cameras import Camera

__all__ = ["cell_widths", "refine_by_edges"]

#: profile half-length and its sampling step, pixels
REACH, STEP = 3.0, 0.25
#: the samples within this of a profile's end give its level, pixels
END_BAND = 0.5
#: the least contrast (grey levels, hi - lo) of a profile that gives an edge
CONTRAST = 20.0
#: the shortest profile half-length whose ends give its levels (pixels);
#: shorter profiles (a narrow border cell) take the slope's centroid
AREA_REACH = 2.0
#: half-width of the slope centroid's window (pixels) and its iterations
WINDOW, CENTROID_ITERATIONS = 1.0, 3
#: fraction of a side left out at each end
ENDS = 0.12
#: the shortest profile half-length worth a line fit, pixels
MIN_REACH = 1.0
#: edge points beyond this many robust standard deviations of their side's
#: line (at least FLOOR pixels) leave its fit
TRIM, FLOOR = 3.0, 0.05
#: a marker whose corners would move farther than this from the detector's
#: (pixels) gives none: its sides met something else
MAX_MOVE = 1.5
#: refinement passes
PASSES = 4


def refine_by_edges(image: np.ndarray, quad: np.ndarray, camera: Camera,
                    cells: int) -> np.ndarray | None:
    """The corners (4, 2) of one detected marker from its sides (module
    doc): ``quad`` the detector's corners in OpenCV's order, ``image`` the
    grey image (float32), ``cells`` the marker's cells across, border
    included; None when the marker gives none (module doc)."""
    corners = quad
    for _ in range(PASSES):
        corners = _refined(image, corners, camera, cells)
        if corners is None or np.max(np.linalg.norm(corners - quad, axis=1)) > MAX_MOVE:
            return None
    return corners


def cell_widths(quad: np.ndarray, cells: int) -> np.ndarray:
    """(4,) the border cell's width (pixels) across each side ``j`` (from
    corner j to j + 1) of the marker with corners ``quad`` (4, 2) and
    ``cells`` cells across: the nearer of the other two corners' distance
    from the side's line, over ``cells``."""
    out = np.empty(4)
    for j in range(4):
        a, d = quad[j], quad[(j + 1) % 4] - quad[j]
        n = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        out[j] = min(abs((quad[(j + 2) % 4] - a) @ n), abs((quad[(j + 3) % 4] - a) @ n)) / cells
    return out


def _refined(image, quad, camera: Camera, cells: int) -> np.ndarray | None:
    """One pass of :func:`refine_by_edges`."""
    centre = quad.mean(axis=0)
    widths = cell_widths(quad, cells)
    ends = camera.normalised(quad)
    s = np.arange(-REACH, REACH + 1e-9, STEP)
    lines = []
    for j in range(4):
        a, b = quad[j], quad[(j + 1) % 4]
        length = np.linalg.norm(b - a)
        d = (b - a) / length
        n = np.array([-d[1], d[0]])
        if n @ ((a + b) / 2 - centre) < 0:
            n = -n                                          # outwards: black -> white
        reach = min(REACH, 0.45 * widths[j])
        if reach < MIN_REACH:
            return None
        t = np.linspace(ENDS, 1 - ENDS, max(4, int((1 - 2 * ENDS) * length)))
        on = camera.project(np.c_[ends[j] + t[:, None] * (ends[(j + 1) % 4] - ends[j]),
                                  np.ones(t.size)])[0]     # the side as the lens bends it
        offsets = s[np.abs(s) <= reach + 1e-9]
        points = on[:, None] + offsets[None, :, None] * n
        profile = cv2.remap(image, points[..., 0].astype(np.float32),
                            points[..., 1].astype(np.float32), cv2.INTER_LINEAR).astype(float)
        edge = (_step_edges if reach >= AREA_REACH else _slope_edges)(profile, offsets)
        ab = camera.normalised(on + edge[:, None] * n)
        line = _line(ab[np.all(np.isfinite(ab), axis=1)], camera.fx)
        if line is None:
            return None
        lines.append(line)
    corners = np.empty((4, 2))
    for j in range(4):
        (n1, c1), (n2, c2) = lines[j - 1], lines[j]         # the sides meeting at corner j
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-9:
            return None
        corners[j] = np.linalg.solve(A, [c1, c2])
    return camera.project(np.c_[corners, np.ones(4)])[0]


def _step_edges(profile, offsets) -> np.ndarray:
    """Each profile's edge from its step's area (module doc); NaN below
    ``CONTRAST``."""
    r = offsets[-1]
    lo = profile[:, offsets <= END_BAND - r].mean(axis=1)
    hi = profile[:, offsets >= r - END_BAND].mean(axis=1)
    contrast = hi - lo
    with np.errstate(divide="ignore", invalid="ignore"):
        level = (profile - lo[:, None]) / contrast[:, None]
    return np.where(contrast >= CONTRAST, r - np.trapezoid(level, offsets, axis=1), np.nan)


def _slope_edges(profile, offsets) -> np.ndarray:
    """Each profile's edge as the centroid of its positive slope within
    ``WINDOW`` of the slope's peak, iterated (module doc)."""
    slope = np.maximum(np.gradient(profile, STEP, axis=1), 0.0)
    edge = offsets[np.argmax(slope, axis=1)]
    for _ in range(CENTROID_ITERATIONS):
        w = np.where(np.abs(offsets[None] - edge[:, None]) <= WINDOW, slope, 0.0)
        total = w.sum(axis=1)
        edge = np.where(total > 0, (w * offsets).sum(axis=1) / np.maximum(total, 1e-300), np.nan)
    return edge


def _line(ab, scale: float):
    """``(normal, offset)`` of the total-least-squares line through the
    points ``ab`` (M, 2), fitted again without those beyond ``TRIM`` robust
    standard deviations of it (1.4826 median absolute residuals, at least
    ``FLOOR`` pixels at ``scale`` pixels per unit: a profile that met
    another edge); None with fewer than 2 points."""
    keep = np.ones(ab.shape[0], dtype=bool)
    for _ in range(2):
        if keep.sum() < 2:
            return None
        mean = ab[keep].mean(axis=0)
        normal = np.linalg.svd(ab[keep] - mean)[2][1]
        r = np.abs((ab - mean) @ normal)
        spread = max(1.4826 * np.median(r[keep]), FLOOR / scale)
        if np.all(r[keep] <= TRIM * spread):
            break
        keep = r <= TRIM * spread
    return normal, normal @ mean
