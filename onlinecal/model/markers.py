"""Square fiducial markers on the object (``[object] dictionary`` and
``[[object.marker]]``, docs/formats.md "Markers"): each marker gives the
object four points, its corners in OpenCV's ArUco order."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SetupError

__all__ = ["CORNERS", "DETECTOR", "Markers"]

#: corners of a unit marker in its own frame (x right, y up, z out of the
#: face), in OpenCV's ArUco order: top-left, top-right, bottom-right, bottom-left
CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])


#: ``cv2.aruco.DetectorParameters`` other than OpenCV's defaults, measured on
#: 640x480 renders with radtan distortion, blur and noise (docs/accuracy.md
#: "Corners from images"): a finer polygon fit (0.0125, default 0.03: a
#: marker seen edge-on is a quadrilateral a few pixels wide, whose short
#: sides a coarser fit cuts off; 0.01-0.0175 find 95-96% of the visible
#: corners there, 0.02 94%) and more
#: adaptive-threshold windows (3..53 by 4) find markers seen at a steep
#: angle, 10 pixels per cell with 0.3 of each cell ignored read their bits
#: (a cell's edges are blurred), the full error correction of the
#: dictionary (only the setup's ids are taken), and candidates down to a
#: perimeter of 0.01 of the image's larger side with corners 0.01 of the
#: perimeter apart (default 0.03 and 0.05: a marker seen edge-on is a thin
#: quadrilateral, which :meth:`Markers.board`'s recovery then identifies)
DETECTOR = {"polygonalApproxAccuracyRate": 0.0125, "adaptiveThreshWinSizeMin": 3,
            "adaptiveThreshWinSizeMax": 53, "adaptiveThreshWinSizeStep": 4,
            "perspectiveRemovePixelPerCell": 10, "perspectiveRemoveIgnoredMarginPerCell": 0.3,
            "errorCorrectionRate": 1.0, "minMarkerPerimeterRate": 0.01,
            "minCornerDistanceRate": 0.01}


@dataclass(frozen=True, eq=False)
class Markers:
    """Markers of one ``cv2.aruco`` predefined dictionary: ids, sides (the
    black square, robot length unit) and poses (4, 4) in the object frame,
    in the order of ``[[object.marker]]``."""

    dictionary: str
    ids: tuple
    sizes: tuple
    poses: tuple

    def __post_init__(self):
        if not (self.dictionary.startswith("DICT_") and hasattr(cv2.aruco, self.dictionary)):
            raise SetupError(f"object.dictionary: {self.dictionary!r} is not a cv2.aruco "
                             "predefined dictionary (e.g. \"DICT_APRILTAG_36h11\")")
        if not self.ids:
            raise SetupError("object.marker: a dictionary needs at least one [[object.marker]]")
        if len(set(self.ids)) != len(self.ids):
            raise SetupError(f"object.marker id: ids must differ, got {list(self.ids)}")
        n = self._dictionary().bytesList.shape[0]
        for i in self.ids:
            if not 0 <= i < n:
                raise SetupError(f"object.marker id: {i} is not in {self.dictionary} "
                                 f"(ids 0..{n - 1})")

    def points(self) -> np.ndarray:
        """(4 M, 3) object points: point ``4 k + c`` is corner c of marker k."""
        return np.concatenate([(CORNERS * s) @ T[:3, :3].T + T[:3, 3]
                               for s, T in zip(self.sizes, self.poses)])

    def index(self) -> dict:
        """marker id -> its place in the list (its points start at 4 x place)."""
        return {i: k for k, i in enumerate(self.ids)}

    def _dictionary(self):
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))

    @property
    def cells(self) -> int:
        """Cells across a marker, its black border included."""
        return self._dictionary().markerSize + 2

    def detector(self, refinement: int = cv2.aruco.CORNER_REFINE_SUBPIX):
        """A ``cv2.aruco.ArucoDetector`` of the dictionary with the corner
        refinement ``refinement`` and DETECTOR's parameters."""
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = refinement
        for key, value in DETECTOR.items():
            setattr(params, key, value)
        return cv2.aruco.ArucoDetector(self._dictionary(), params)

    def board(self):
        """The markers as one rigid (non-planar) ``cv2.aruco.Board``: its
        object points, for ``ArucoDetector.refineDetectedMarkers`` to look
        for the markers the detector missed where the pose of those it
        found projects them."""
        points = self.points().astype(np.float32)
        return cv2.aruco.Board([points[4 * k:4 * k + 4] for k in range(len(self.ids))],
                               self._dictionary(), np.array(self.ids))
