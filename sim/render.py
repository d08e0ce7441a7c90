"""Images of the marked object seen by an undistorted pixel camera: each
marker's pattern (``cv2.aruco.generateImageMarker``) warped onto the image
by the homography of its plane, rendered at ``supersample`` times the
resolution and averaged down (anti-aliased edges, as a lens and sensor give).

Pixel convention as OpenCV's: pixel centres at integer coordinates. The
supersampled image has pixel centres at ``s u + (s - 1) / 2`` for an image
coordinate u, which ``cv2.resize(..., INTER_AREA)`` averages back to u.
"""

from __future__ import annotations

import cv2
import numpy as np

from onlinecal.model.cameras import Camera
from onlinecal.model.markers import Markers

__all__ = ["render_markers"]

#: pattern pixels per marker side (the 36h11 family's 8 cells, 50 each)
PATTERN = 400


def render_markers(camera: Camera, markers: Markers, T_cam_obj, supersample: int = 4,
                   background: int = 255) -> np.ndarray:
    """The 8-bit grey image (height, width) of ``markers`` with the object at
    pose ``T_cam_obj`` (4, 4) in the camera frame; markers facing away or
    behind the camera are not drawn."""
    if camera.distortion != "none":
        raise ValueError("render_markers draws undistorted cameras only")
    s = supersample
    K = np.array([[s * camera.fx, 0.0, s * camera.cx + (s - 1) / 2],
                  [0.0, s * camera.fy, s * camera.cy + (s - 1) / 2], [0.0, 0.0, 1.0]])
    size = (s * camera.width, s * camera.height)
    image = np.full(size[::-1], float(background))
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, markers.dictionary))
    for i, side, T in zip(markers.ids, markers.sizes, markers.poses):
        M = T_cam_obj @ T                                   # marker frame -> camera
        if M[2, 3] <= 0 or M[:3, 2] @ M[:3, 3] >= 0:        # behind, or facing away
            continue
        pattern = cv2.aruco.generateImageMarker(dictionary, i, PATTERN)
        # pattern pixel (x, y) -> marker plane (X, Y, 0): pixel edges at -0.5 and PATTERN - 0.5
        A = np.array([[side / PATTERN, 0.0, -side / 2 + 0.5 * side / PATTERN],
                      [0.0, -side / PATTERN, side / 2 - 0.5 * side / PATTERN], [0.0, 0.0, 1.0]])
        H = K @ M[:3, [0, 1, 3]] @ A
        warped = cv2.warpPerspective(pattern.astype(float), H, size, flags=cv2.INTER_LINEAR,
                                     borderValue=-1.0)
        mask = cv2.warpPerspective(np.ones_like(pattern, dtype=float), H, size,
                                   flags=cv2.INTER_LINEAR, borderValue=0.0)
        image = np.where(mask > 0, mask * np.maximum(warped, 0) + (1 - mask) * image, image)
    small = cv2.resize(image, (camera.width, camera.height), interpolation=cv2.INTER_AREA)
    return np.clip(np.rint(small), 0, 255).astype(np.uint8)
