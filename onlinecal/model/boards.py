"""Printed calibration boards as the target (``[object] board``,
docs/formats.md "Boards"): a ChArUco board (OpenCV's ``CharucoBoard``), a
plain checkerboard, or an AprilGrid (Kalibr's). The board's object points
are its corners in the board frame, in the order the setup's pixels use.

Board frames and point order:

- ``charuco``: OpenCV's: origin at the board's outer corner, x along its
  first row, y down its first column as ``CharucoBoard.generateImage``
  draws it, z = x x y, into the printed face. Point j is OpenCV's
  chessboard-corner id j (``getChessboardCorners()[j]``, row-major from
  the corner nearest the origin).
- ``checkerboard``: the same axes, the origin at the first inner corner;
  point ``j = row * inner_corners[0] + column`` (row-major). The outer
  square beyond the first inner corner is black, which tells the board
  from itself turned by 180 degrees only when the inner-corner counts
  differ in parity (their sum is odd): a board of other counts is refused.
- ``aprilgrid``: Kalibr's: tag ``k`` in column ``k % tag_cols`` and row
  ``k // tag_cols``, origin at tag 0's bottom-left corner as printed, x
  along the first row of tags, y up its first column, z = x x y (out of
  the printed face); tags ``tag_size`` across (the black square), a gap
  of ``tag_spacing * tag_size`` between them, a black square of the gap's
  size at each crossing of the gaps. Point ``4 k + c`` is corner c of tag
  k in OpenCV's ArUco corner order (top-left, top-right, bottom-right,
  bottom-left as printed), as for ``[[object.marker]]``: the grid is the
  markers of :meth:`Board.markers`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SetupError
from .markers import Markers

__all__ = ["KINDS", "Board"]

#: the board kinds of ``[object] board``
KINDS = ("charuco", "checkerboard", "aprilgrid")


def _dictionary(name: str, key: str = "object.dictionary"):
    if not (isinstance(name, str) and name.startswith("DICT_") and hasattr(cv2.aruco, name)):
        raise SetupError(f"{key}: {name!r} is not a cv2.aruco predefined dictionary "
                         "(e.g. \"DICT_6X6_250\")")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


@dataclass(frozen=True, eq=False)
class Board:
    """One printed board (module doc), made by :meth:`charuco`,
    :meth:`checkerboard` or :meth:`aprilgrid`. ``shape``: squares along x
    and y (charuco), inner corners along x and y (checkerboard), tag
    columns and rows (aprilgrid); ``side``: the square's side (charuco,
    checkerboard) or the tag's (aprilgrid), robot length unit; ``marker``
    the ChArUco marker's side; ``spacing`` the AprilGrid gap over the tag
    side; ``legacy`` OpenCV's ``setLegacyPattern`` (ChArUco boards made
    before OpenCV 4.6)."""

    kind: str
    shape: tuple
    side: float
    marker: float = 0.0
    spacing: float = 0.0
    dictionary: str = ""
    legacy: bool = False

    @classmethod
    def charuco(cls, squares, square: float, marker: float, dictionary: str,
                legacy: bool = False) -> Board:
        """OpenCV's ``CharucoBoard(squares, square, marker, dictionary)``."""
        return cls("charuco", tuple(int(n) for n in squares), float(square), float(marker),
                   dictionary=dictionary, legacy=bool(legacy))

    @classmethod
    def checkerboard(cls, inner_corners, square: float) -> Board:
        """A checkerboard of ``inner_corners`` (along x, along y) and ``square``."""
        return cls("checkerboard", tuple(int(n) for n in inner_corners), float(square))

    @classmethod
    def aprilgrid(cls, tag_cols: int, tag_rows: int, tag_size: float, tag_spacing: float,
                  dictionary: str = "DICT_APRILTAG_36h11") -> Board:
        """Kalibr's AprilGrid (``tagCols tagRows tagSize tagSpacing``)."""
        return cls("aprilgrid", (int(tag_cols), int(tag_rows)), float(tag_size),
                   spacing=float(tag_spacing), dictionary=dictionary)

    def __post_init__(self):
        if self.kind not in KINDS:
            raise SetupError(f"object.board: {self.kind!r} is not one of {list(KINDS)}")
        key = {"charuco": "squares", "checkerboard": "inner_corners"}.get(self.kind, "tag_cols")
        least = 2 if self.kind != "aprilgrid" else 1
        if len(self.shape) != 2 or min(self.shape) < least:
            raise SetupError(f"object.{key}: expected two counts >= {least}, "
                             f"got {list(self.shape)}")
        if not (np.isfinite(self.side) and self.side > 0):
            raise SetupError(f"object.{'tag_size' if self.kind == 'aprilgrid' else 'square'}: "
                             f"must be a positive length, got {self.side}")
        if self.kind == "checkerboard" and sum(self.shape) % 2 == 0:
            raise SetupError(f"object.inner_corners: {list(self.shape)} looks the same turned "
                             "by 180 degrees (the counts' sum is even), so its corners' order "
                             "is ambiguous; use a board whose counts differ in parity "
                             "(e.g. [9, 6])")
        if self.kind == "charuco" and not 0 < self.marker < self.side:
            raise SetupError(f"object.marker: the marker side must be in (0, square = "
                             f"{self.side}), got {self.marker}")
        if self.kind == "aprilgrid" and not (np.isfinite(self.spacing) and self.spacing > 0):
            raise SetupError(f"object.tag_spacing: must be a positive ratio, got {self.spacing}")
        if self.kind != "checkerboard":
            n = _dictionary(self.dictionary).bytesList.shape[0]
            if self.tags > n:
                raise SetupError(f"object.dictionary: the board has {self.tags} markers but "
                                 f"{self.dictionary} has {n}; use a larger dictionary or "
                                 "fewer squares")

    @property
    def tags(self) -> int:
        """Markers on the board (none on a checkerboard)."""
        nx, ny = self.shape
        return {"charuco": nx * ny // 2, "checkerboard": 0, "aprilgrid": nx * ny}[self.kind]

    def outline(self) -> np.ndarray:
        """(4, 3) the printed pattern's corners in the board frame (the
        first at the pattern's corner nearest the origin, then along x)."""
        size = np.array(self.shape, float)
        if self.kind == "aprilgrid":
            gap = self.spacing * self.side
            lo, (w, h) = -gap, size * (self.side + gap) + gap
        else:
            lo = -self.side if self.kind == "checkerboard" else 0.0
            w, h = (size + (self.kind == "checkerboard")) * self.side
        return np.array([[0.0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0]]) + [lo, lo, 0.0]

    def points(self) -> np.ndarray:
        """(P, 3) object points in the board frame, in the module doc's order."""
        if self.kind == "charuco":
            return self.opencv_board().getChessboardCorners().astype(float)
        if self.kind == "aprilgrid":
            return self.markers().points()
        nx, ny = self.shape
        y, x = np.mgrid[0:ny, 0:nx]
        return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1) * self.side

    def opencv_board(self):
        """The ChArUco board as ``cv2.aruco.CharucoBoard`` (legacy pattern set)."""
        if self.kind != "charuco":
            raise ValueError(f"a {self.kind} board is not a CharucoBoard")
        board = cv2.aruco.CharucoBoard(self.shape, self.side, self.marker,
                                       _dictionary(self.dictionary))
        board.setLegacyPattern(self.legacy)
        return board

    def markers(self) -> Markers:
        """The AprilGrid's tags as :class:`Markers` (ids 0.., poses at the tag
        centres, axes the board's): their corners are the board's points."""
        if self.kind != "aprilgrid":
            raise ValueError(f"a {self.kind} board is not a grid of markers")
        nx, ny = self.shape
        pitch = self.side * (1 + self.spacing)
        poses = []
        for k in range(nx * ny):
            T = np.eye(4)
            T[:2, 3] = (k % nx) * pitch + self.side / 2, (k // nx) * pitch + self.side / 2
            poses.append(T)
        return Markers(self.dictionary, tuple(range(nx * ny)), (self.side,) * (nx * ny),
                       tuple(poses))

    def table(self) -> dict:
        """The ``[object]`` keys of the board (inverse of ``setup.toml``'s parsing)."""
        if self.kind == "charuco":
            return {"board": "charuco", "squares": list(self.shape), "square": self.side,
                    "marker": self.marker, "dictionary": self.dictionary,
                    "legacy": self.legacy}
        if self.kind == "checkerboard":
            return {"board": "checkerboard", "inner_corners": list(self.shape),
                    "square": self.side}
        return {"board": "aprilgrid", "tag_cols": self.shape[0], "tag_rows": self.shape[1],
                "tag_size": self.side, "tag_spacing": self.spacing,
                "dictionary": self.dictionary}
