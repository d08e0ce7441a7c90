"""A printed board's corners in one camera's images (``onlinecal track``
of a setup with ``[object] board``; :mod:`onlinecal.model.boards`).

- ChArUco: ``cv2.aruco.CharucoDetector.detectBoard``: the markers found
  (``DETECTOR``'s parameters, no corner refinement: only the chessboard
  corners are measured), each chessboard corner between them interpolated
  and refined on the image's saddle (``cv2.cornerSubPix``); a partial
  view gives the corners it shows, each by its OpenCV id.
- Checkerboard: ``cv2.findChessboardCornersSB`` (the whole board, no
  partial views: a plain checkerboard has nothing that tells which part
  of it is seen). Its corners come row by row from either end of either
  row; they are put in the board's order by their handedness (x, y and
  the camera's z a right-handed frame: the board seen from its printed
  face) and by the black outer square beyond the first corner.
- AprilGrid: its tags found as markers (:meth:`onlinecal.model.boards.Board.markers`,
  ``DETECTOR``'s parameters), in the image and again in the image dilated
  by a pixel (``cv2.dilate``, 3x3): a tag's corners touch the black
  squares at the gaps' crossings, and where blur joins them the tag's
  outline is no quadrilateral; the dilated image parts them. Each tag
  corner is a saddle between the tag and its crossing's square, refined
  on the image itself by ``cv2.cornerSubPix`` in a ``SADDLE_WINDOW``
  window (no bias from the tag's outer L corner, which a corner refinement
  pulls inwards on a lone marker).

A view with fewer than ``MIN_CORNERS`` corners (too few for the board's
pose) gives none; each camera's detector counts the images in which the
board is not found and those it drops for that (``skipped``). Each
corner comes with the width that groups its noise (:mod:`.corner_noise`):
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
from ..model.markers import DETECTOR
from ..model.setup import Setup
from .corner_noise import corner_scales
from .corners import cell_widths

__all__ = ["MIN_CORNERS", "SADDLE_WINDOW", "SQUARE_CELLS", "BoardDetector", "board_scales"]

#: the fewest corners of a view that give the board's pose (a plane's
#: homography needs 4; 6 leave it redundancy)
MIN_CORNERS = 6
#: a chessboard corner's noise group: that of a marker's border cell of
#: this fraction of its square's side in pixels
SQUARE_CELLS = 8
#: ``cv2.cornerSubPix`` half-window of an AprilGrid corner, pixels: the
#: 7x7 window stays within a crossing's square down to 8 px (wider ones
#: reach the tags' bits: 0.5-1 px outliers at 4 and 5 on the renders of
#: docs/accuracy.md; 2 is noisier by a tenth), and its stopping rule
SADDLE_WINDOW = 3
SUBPIX = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3)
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
            params = cv2.aruco.DetectorParameters()
            for key, value in DETECTOR.items():
                setattr(params, key, value)
            self._detector = cv2.aruco.CharucoDetector(self.board.opencv_board(),
                                                       cv2.aruco.CharucoParameters(), params)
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
                out[ids, :2] = uv
                out[ids, 2] = _nearest(uv) / SQUARE_CELLS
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
        for im in (image, cv2.dilate(image, np.ones((3, 3), np.uint8))):
            corners, ids, _ = self._detector.detectMarkers(im)
            for quad, i in zip(corners, () if ids is None else ids.ravel()):
                tags.setdefault(int(i), quad.reshape(4, 2))
        for i, quad in tags.items():
            refined = cv2.cornerSubPix(image, quad.astype(np.float32).reshape(-1, 1, 2).copy(),
                                       (SADDLE_WINDOW, SADDLE_WINDOW), (-1, -1), SUBPIX)
            out[4 * i:4 * i + 4, :2] = refined.reshape(4, 2)
            out[4 * i:4 * i + 4, 2] = cell_widths(quad.astype(float), self._markers.cells).min()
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


def board_scales(setup: Setup, pixels, widths):
    """:func:`.corner_noise.corner_scales` of a board's corners ``pixels``
    (N, C, P, 2) with their groups' ``widths`` (N, C, P): a board's points
    padded with unseen ones to whole fours, which that function's marker
    corners come in (a chessboard corner's outward direction from its
    four's centre is along its row: the shift it estimates for the corners
    of small squares)."""
    P = pixels.shape[-2]
    pad = -P % 4
    if pad:
        pixels = np.concatenate([pixels, np.full(pixels.shape[:-2] + (pad, 2), np.nan)], -2)
        widths = np.concatenate([widths, np.full(widths.shape[:-1] + (pad,), np.nan)], -1)
    points = np.concatenate([setup.object_points, np.zeros((pad, 3))])
    moved, scale = corner_scales(setup.rig, points, pixels, widths)
    return moved[..., :P, :], scale[..., :P]
