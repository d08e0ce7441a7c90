"""Square fiducial markers on the object (``[object] dictionary`` and
``[[object.marker]]``, docs/formats.md "Markers"): each marker gives the
object four points, its corners in OpenCV's ArUco order."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import SetupError

__all__ = ["CORNERS", "Markers"]

#: corners of a unit marker in its own frame (x right, y up, z out of the
#: face), in OpenCV's ArUco order: top-left, top-right, bottom-right, bottom-left
CORNERS = np.array([[-0.5, 0.5, 0.0], [0.5, 0.5, 0.0], [0.5, -0.5, 0.0], [-0.5, -0.5, 0.0]])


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
        n = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)) \
            .bytesList.shape[0]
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

    def detector(self, refinement: int = cv2.aruco.CORNER_REFINE_SUBPIX):
        """A ``cv2.aruco.ArucoDetector`` of the dictionary with sub-pixel corner refinement."""
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = refinement
        return cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)), params)
