"""A printed board's corners in one camera's images (``onlinecal track``
of a setup with ``[object] board``; :mod:`onlinecal.model.boards`).

- ChArUco: ``cv2.aruco.CharucoDetector.detectBoard`` with OpenCV's
  default parameters and ``tryRefineMarkers`` (the markers the detector
  missed looked for again where the board's layout puts them: a marker of
  2.4-pixel cells at blur 0.8 px is found or not by chance, and its
  corners with it): the markers found, each chessboard corner between
  them interpolated; a partial view gives the corners it shows, each by
  its OpenCV id. (The markers' parameters,
  :data:`onlinecal.model.markers.DETECTOR`, made for markers seen small
  and steep, find as many corners here, 3576 against 3578 of 3600 on 150
  renders, in 2.4 times the time.)
- Checkerboard: ``cv2.findChessboardCornersSB`` (the whole board, no
  partial views: a plain checkerboard has nothing that tells which part
  of it is seen). Its corners come row by row from either end of either
  row; they are put in the board's order by their handedness (x, y and
  the camera's z a right-handed frame: the board seen from its printed
  face) and by the black outer square beyond the first corner.
- AprilGrid: its tags found as markers (:meth:`onlinecal.model.boards.Board.markers`,
  with :data:`onlinecal.model.markers.DETECTOR`), in the image and again in the image dilated
  (``cv2.dilate``, ``GRID_DILATIONS``): a tag's corners touch the black
  squares at the gaps' crossings, and where blur joins them the tag's
  outline is no quadrilateral; a dilated image parts them. Each tag
  corner is a saddle between the tag and its crossing's square, brought
  to it by ``cv2.cornerSubPix`` first, over a half-window of the tag's
  border cell (``GRID_WINDOW``): the detector's corner can be most of a
  cell off (0.7 of it on a board seen face-on, eye-to-hand), and the
  tag's bits, other edges, begin a cell from the corner.

Every corner is then refined as a saddle point (:func:`refine_saddles`):
a quadratic surface fitted to the image around it, whose saddle is the
corner. The pattern about a chessboard corner is symmetric under a half
turn however the board is seen (two straight edges crossing), so the
fit's fixed point is the corner itself. On exactly integrated images of
blurred corners (no sensor noise, docs/accuracy.md) it leaves 0.0002 px
RMS per coordinate before the 8-bit rounding, 0.001 px after it; the
detectors' own corners (``cv2.cornerSubPix`` in the ChArUco detector,
``findChessboardCornersSB``'s fit) leave 0.037 and 0.070 px on the
simulator's renders, errors that follow the view and so do not average
out over frames.

A view with fewer than ``MIN_CORNERS`` corners (too few for the board's
pose) gives none; each camera's detector counts the images in which the
board is not found and those it drops for that (``skipped``). Each
corner comes with the width that groups its noise (:mod:`.board_noise`):
a marker's border cell for an AprilGrid, for a chessboard corner the
side of its square in pixels over ``SQUARE_CELLS`` (the nearest other
corner found).
"""

from __future__ import annotations

from collections import Counter

import cv2
import numpy as np

from ..model.boards import Board
from ..model.cameras import Camera
from ..model.setup import Setup
from .board_noise import MIN_CORNERS
from .corners import cell_widths

__all__ = ["MIN_CORNERS", "SQUARE_CELLS", "BoardDetector", "refine_saddles", "spline_window"]

#: a chessboard corner's noise group: that of a marker's border cell of
#: this fraction of its square's side in pixels
SQUARE_CELLS = 8
#: the saddle fit's half-window: this share of a chessboard square's side
#: in pixels (a ChArUco board's markers sit 0.125 of it from the corner; a
#: checkerboard's next corner a whole side), or of an AprilGrid tag's cell
#: (its bits begin a cell from the corner), within [2, SADDLE_REACH]
CHARUCO_SHARE, CHECKER_SHARE, CELL_SHARE, SADDLE_REACH = 0.1, 0.2, 0.5, 5
#: the dilations of an image an AprilGrid's tags are looked for in (None:
#: the image itself): each finds tags the others miss (on 4 renders of 20
#: tags: 27 in the image alone, 76 with the 3x3 square's dilation too)
GRID_DILATIONS = (None, np.ones((3, 3), np.uint8), np.ones((2, 2), np.uint8),
                  cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3)))
#: an AprilGrid corner's first refinement (from the tag detector's corner,
#: up to 0.7 of the tag's border cell off): ``cv2.cornerSubPix``'s
#: half-window, the cell in pixels rounded within these bounds, and its
#: stopping rule. On 30 eye-to-hand renders a fixed 3 px left 270 of 2400
#: corners over 1 px off (RMS 0.87 px), the cell none (0.048 px); the same
#: on 30 eye-in-hand renders (0.032 px)
GRID_WINDOW = (3, 6)
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
#: re-centrings of the saddle fit (it moves by under 1e-3 px after 4)
SADDLE_ITERATIONS = 6
#: the cubic B-spline's interpolating prefilter, sqrt(3) z^|k| (z = sqrt(3) - 2),
#: to this many taps either side (the last under 2e-5 of the centre's)
SPLINE_TAPS = 8
_POLE = np.sqrt(3.0) - 2.0
_PREFILTER = np.sqrt(3.0) * _POLE ** np.abs(np.arange(-SPLINE_TAPS, SPLINE_TAPS + 1))
_PREFILTER = (_PREFILTER / _PREFILTER.sum()).astype(np.float32)
#: ``findChessboardCornersSB`` flags: the exhaustive search and the
#: accurate (upsampled) corner fit
CHECKER_FLAGS = cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY


class BoardDetector:
    """The board of ``setup`` in one camera's grey images (module doc):
    calling it on an image gives (P, 3): each corner's pixel and its noise
    group's width (NaN where not found)."""

    def __init__(self, setup: Setup, camera: Camera):
        self.board: Board = setup.board
        self.skipped = Counter()
        self._P = setup.object_points.shape[0]
        if self.board.kind == "charuco":
            params = cv2.aruco.CharucoParameters()
            params.tryRefineMarkers = True
            self._detector = cv2.aruco.CharucoDetector(self.board.opencv_board(), params)
        elif self.board.kind == "aprilgrid":
            self._markers = self.board.markers()
            self._detector = self._markers.detector(cv2.aruco.CORNER_REFINE_NONE)

    def __call__(self, image) -> np.ndarray:
        if self.board.kind == "aprilgrid":
            out = self._grid(image)
        else:
            out = np.full((self._P, 3), np.nan)
            ids, uv = (self._charuco if self.board.kind == "charuco" else self._checkers)(image)
            if ids.size:
                side = _nearest(uv)
                share = CHARUCO_SHARE if self.board.kind == "charuco" else CHECKER_SHARE
                out[ids, :2] = refine_saddles(image, uv, _reach(share * side))
                out[ids, 2] = side / SQUARE_CELLS
        found = int(np.isfinite(out[:, 0]).sum())
        if 0 < found < MIN_CORNERS:
            self.skipped[f"fewer than {MIN_CORNERS} corners"] += 1
            out[:] = np.nan
        elif found == 0:
            self.skipped["board not found"] += 1
        return out

    def _grid(self, image) -> np.ndarray:
        """An AprilGrid's corners (module doc) and their tags' border cells."""
        out = np.full((self._P, 3), np.nan)
        tags = {}
        for kernel in GRID_DILATIONS:
            im = image if kernel is None else cv2.dilate(image, kernel)
            corners, ids, _ = self._detector.detectMarkers(im)
            for quad, i in zip(corners, () if ids is None else ids.ravel()):
                tags.setdefault(int(i), quad.reshape(4, 2))
        for i, quad in tags.items():
            cell = cell_widths(quad.astype(float), self._markers.cells).min()
            window = int(np.clip(np.rint(cell), *GRID_WINDOW))
            near = cv2.cornerSubPix(image, quad.astype(np.float32).reshape(-1, 1, 2).copy(),
                                    (window, window), (-1, -1), SUBPIX)
            out[4 * i:4 * i + 4, :2] = refine_saddles(image, near.reshape(4, 2).astype(float),
                                                      _reach(np.full(4, CELL_SHARE * cell)))
            out[4 * i:4 * i + 4, 2] = cell
        return out

    def _charuco(self, image):
        corners, ids, _, _ = self._detector.detectBoard(image)
        if ids is None:
            return np.zeros(0, int), np.zeros((0, 2))
        return ids.ravel(), corners.reshape(-1, 2).astype(float)

    def _checkers(self, image):
        nx, ny = self.board.shape
        ok, corners = cv2.findChessboardCornersSB(image, (nx, ny), flags=CHECKER_FLAGS)
        if not ok:
            return np.zeros(0, int), np.zeros((0, 2))
        grid = corners.reshape(ny, nx, 2).astype(float)
        x, y = grid[0, 1] - grid[0, 0], grid[1, 0] - grid[0, 0]
        if x[0] * y[1] - x[1] * y[0] < 0:                # mirrored: each row from its other end
            grid = grid[:, ::-1]
        if _grey(image, grid[0, 0] - 0.5 * (grid[1, 1] - grid[0, 0])) > \
                _grey(image, grid[0, 0] + 0.5 * (grid[0, 1] - grid[1, 0])):
            grid = grid[::-1, ::-1]                       # the outer black square is at the end
        return np.arange(nx * ny), grid.reshape(-1, 2)


def _reach(width) -> np.ndarray:
    """The saddle fit's half-windows (pixels) for the window widths ``width``."""
    return np.clip(np.nan_to_num(width, posinf=SADDLE_REACH), 2, SADDLE_REACH).astype(int)


def refine_saddles(image, uv, reach) -> np.ndarray:
    """The chessboard corners ``uv`` (M, 2) of the grey ``image`` refined as
    saddle points: a quadratic surface fitted (least squares, Gaussian
    weights of sigma ``reach / 2``) to the image's cubic-spline samples
    (:func:`spline_window`) at the (2 reach + 1)^2 pixel offsets around
    each, its saddle the next estimate, ``SADDLE_ITERATIONS`` times;
    ``reach`` (M,) integer half-windows. A corner whose fit is no saddle,
    or leaves its window, keeps ``uv``.

    The samples are the cubic spline through the pixels, not bilinear:
    between pixels a bilinear sample weighs its two neighbours unevenly,
    a lopsided kernel that moves the fitted saddle with the corner's
    place within its pixel (by up to 0.006 px at blur 0.8 px, the same
    for every corner of a row seen square to the pixel rows, so that the
    errors do not average over a view's corners); the spline leaves
    under a tenth of that."""
    uv = np.asarray(uv, float)
    out = uv.copy()
    if uv.size == 0:
        return out
    coefficients, origins = _spline_coefficients(image, uv, 2 * int(np.max(reach)) + 2)
    for r in np.unique(reach):
        rows = np.flatnonzero(reach == r)
        y, x = np.mgrid[-r:r + 1, -r:r + 1].reshape(2, -1).astype(float)
        w = np.exp(-(x ** 2 + y ** 2) / (0.5 * r ** 2))
        fit = np.linalg.pinv(np.stack([x * x, x * y, y * y, x, y, np.ones_like(x)], 1)
                             * w[:, None]) * w                 # samples -> coefficients
        p = uv[rows]
        for _ in range(SADDLE_ITERATIONS):
            samples = spline_window(coefficients[rows], p - origins[rows], r).reshape(len(p), -1)
            a, b, c, d, e, _ = (samples @ fit.T).T
            det = 4 * a * c - b * b
            with np.errstate(divide="ignore", invalid="ignore"):
                step = np.stack([(b * e - 2 * c * d) / det, (b * d - 2 * a * e) / det], 1)
            p = p + np.nan_to_num(step)
        good = (det < 0) & np.all(np.abs(p - uv[rows]) <= r, axis=1)
        out[rows] = np.where(good[:, None], p, uv[rows])
    return out


def _spline_coefficients(image, uv, reach: int):
    """``(coefficients, origins)``: per point of ``uv`` (M, 2) the cubic
    B-spline coefficients (M, Q, Q) of the pixels of ``image`` within
    ``reach`` of its nearest pixel (Q = 2 reach + 1), and the image pixel
    (x, y) of each one's first (M, 2); the image's edges mirrored."""
    h, w = image.shape[:2]
    m = reach + SPLINE_TAPS
    padded = cv2.copyMakeBorder(image, m, m, m, m, cv2.BORDER_REFLECT_101)
    nearest = np.clip(np.rint(uv).astype(int), 0, [w - 1, h - 1])
    q = 2 * m + 1
    patches = np.lib.stride_tricks.sliding_window_view(padded, (q, q))[nearest[:, 1],
                                                                       nearest[:, 0]]
    # the prefilter along each axis as a matrix: the inner 2 reach + 1 of the q pixels
    taps = _PREFILTER.size
    prefilter = np.zeros((q - taps + 1, q))
    for i in range(q - taps + 1):
        prefilter[i, i:i + taps] = _PREFILTER
    return prefilter @ patches @ prefilter.T, nearest - reach


def spline_window(coefficients, centres, r: int) -> np.ndarray:
    """(M, 2 r + 1, 2 r + 1) the cubic B-splines of ``coefficients`` (M, Q,
    Q) at the pixel offsets -r..r (rows, then columns) around each of the
    ``centres`` (M, 2; x, y in its coefficients' pixels), the taps beyond
    their edges clamped. The samples of one centre share its place within
    a pixel, so each is the (2 r + 4)^2 coefficients about it filtered by
    the four weights of that place along each axis."""
    q = coefficients.shape[-1]
    start = np.floor(centres).astype(int)
    fx, fy = (centres - start).T
    n = 2 * r + 1
    span = np.arange(-r - 1, r + 3)
    rows = np.clip(start[:, 1, None] + span, 0, q - 1)
    cols = np.clip(start[:, 0, None] + span, 0, q - 1)
    near = coefficients[np.arange(len(centres))[:, None, None], rows[:, :, None],
                        cols[:, None, :]]                               # (M, n + 3, n + 3)
    wx, wy = _bspline(fx), _bspline(fy)
    along = sum(wx[:, k, None, None] * near[:, :, k:k + n] for k in range(4))
    return sum(wy[:, k, None, None] * along[:, k:k + n] for k in range(4))


def _bspline(f) -> np.ndarray:
    """(..., 4) the cubic B-spline's weights of the taps -1..2 at the offsets ``f`` in [0, 1)."""
    g = 1.0 - f
    return np.stack([g ** 3, 4.0 - 6.0 * f ** 2 + 3.0 * f ** 3, 4.0 - 6.0 * g ** 2 + 3.0 * g ** 3,
                     f ** 3], axis=-1) / 6.0


def _grey(image, uv) -> float:
    """The mean grey level of the 3x3 pixels around ``uv`` (clipped to the image)."""
    h, w = image.shape[:2]
    c, r = np.clip(np.rint(uv).astype(int), 1, [w - 2, h - 2])
    return float(image[r - 1:r + 2, c - 1:c + 2].mean())


def _nearest(uv) -> np.ndarray:
    """(M,) each point's distance to the nearest other one (inf when alone)."""
    d = np.linalg.norm(uv[:, None] - uv[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    return d.min(axis=1)
