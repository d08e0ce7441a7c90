"""``onlinecal track``: marker corners from a folder of images, joint angles
from a CSV, written as a log of pixel cameras (docs/formats.md "onlinecal
track").

``FRAMES/frames.csv`` (``frame,t``) lists the frames; ``FRAMES/<camera
name>/<frame>.png`` is each camera's image (missing: that camera saw
nothing); ``FRAMES/joints.csv`` (``t,q1,...,qn``) is the joint stream,
interpolated at each frame time (:mod:`.joint_stream`). Corners are found by
``cv2.aruco.ArucoDetector`` with sub-pixel refinement and matched to the
object points by marker id (``Markers.index``); a corner not detected stays
NaN, so a frame without any detection is kept as "not seen".
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import LogError, SetupError
from ..model.cameras import CameraRig
from ..model.setup import Setup
from .joint_stream import read_csv, read_joints_csv
from .logs import write_pixel_log

__all__ = ["TrackResult", "detect_corners", "track", "track_bag"]


@dataclass(frozen=True, eq=False)
class TrackResult:
    """What :func:`track` wrote: frame times, the pixels (N, C, P, 2), and
    the frames outside the joint stream's span (their q is NaN)."""

    t: np.ndarray
    pixels: np.ndarray
    outside: int

    def corners(self) -> np.ndarray:
        """(C,) corners found in each camera over all frames."""
        return np.all(np.isfinite(self.pixels), axis=-1).sum(axis=(0, 2))


def detect_corners(detector, markers_index: dict, image, P: int) -> np.ndarray:
    """(P, 2) corner pixels of one image (NaN where not found): marker id ->
    its place k, corner c -> object point ``4 k + c``."""
    out = np.full((P, 2), np.nan)
    corners, ids, _ = detector.detectMarkers(image)
    if ids is None:
        return out
    for quad, i in zip(corners, ids.ravel()):
        k = markers_index.get(int(i))
        if k is not None:
            out[4 * k:4 * k + 4] = quad.reshape(4, 2)
    return out


def _checked(setup: Setup) -> None:
    if not isinstance(setup.rig, CameraRig):
        raise SetupError("camera: onlinecal track needs [[camera]] tables (pixel cameras), "
                         "not [stereo]")
    if setup.markers is None:
        raise SetupError("object.dictionary: onlinecal track needs markers ([object] "
                         "dictionary with [[object.marker]] tables)")


def _image_checked(image, cam, where) -> np.ndarray:
    if cam.width and image.shape != (cam.height, cam.width):
        raise LogError(f"{where}: image is {image.shape[1]}x{image.shape[0]}, camera "
                       f"{cam.name!r} is {cam.width}x{cam.height} (setup)")
    return image


def track(frames_dir, setup: Setup, out, progress=None,
          refinement: int = cv2.aruco.CORNER_REFINE_SUBPIX) -> TrackResult:
    """Detect every camera's corners in every frame of ``frames_dir`` and
    write the log ``out`` (``setup.toml`` with the cameras and markers,
    ``samples.npz`` with ``t q qdot qddot pixels``); ``progress``: a stream to
    show the progress on (None: silent); ``refinement`` the detector's
    ``cv2.aruco.CORNER_REFINE_*`` method."""
    frames_dir = Path(frames_dir)
    _checked(setup)
    if not frames_dir.is_dir():
        raise LogError(f"{frames_dir}: not a folder (expected frames.csv, joints.csv and one "
                       "folder of images per camera)")
    frames = read_csv(frames_dir / "frames.csv", ["frame", "t"], text=("frame",))
    t = frames["t"]
    stream = read_joints_csv(frames_dir / "joints.csv", setup.robot.n)
    q, qdot, qddot, inside = stream.at(t)
    cams, P = setup.rig.cameras, setup.object_points.shape[0]
    pixels = np.full((t.size, len(cams), P, 2), np.nan)
    detector, index = setup.markers.detector(refinement), setup.markers.index()
    for k, name in enumerate(frames["frame"]):
        for c, cam in enumerate(cams):
            path = frames_dir / cam.name / f"{name}.png"
            if not path.exists():
                continue
            image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            if image is None:
                raise LogError(f"{path}: not a readable image")
            pixels[k, c] = detect_corners(detector, index, _image_checked(image, cam, path), P)
        if progress is not None:
            print(f"\rtrack: frame {k + 1}/{t.size}", end="", file=progress, flush=True)
    if progress is not None and t.size:
        print(file=progress)
    write_pixel_log(out, setup, t, q, qdot, pixels, qddot=qddot, joints=stream)
    return TrackResult(t, pixels, int((~inside).sum()))


def track_bag(bag, setup: Setup, out, joints_topic: str, image_topics,
              progress=None) -> TrackResult:
    """:func:`track` of a ROS bag (:mod:`.bags`): one image topic per camera,
    in ``[[camera]]`` order, and the joint stream of ``joints_topic``."""
    from .bags import read_bag_frames

    _checked(setup)
    cams, P = setup.rig.cameras, setup.object_points.shape[0]
    if len(image_topics) != len(cams):
        raise SetupError(f"--images: {len(image_topics)} topics for {len(cams)} cameras of the "
                         "setup (one topic per [[camera]], in order)")
    detector, index = setup.markers.detector(), setup.markers.index()

    def detect(c, image):
        return detect_corners(detector, index,
                              _image_checked(image, cams[c], f"{bag} {image_topics[c]}"), P)

    stream, t, pixels = read_bag_frames(bag, joints_topic, image_topics, detect, setup.robot.n,
                                        setup.joint_names, progress)
    q, qdot, qddot, inside = stream.at(t)
    write_pixel_log(out, setup, t, q, qdot, pixels, qddot=qddot, joints=stream)
    return TrackResult(t, pixels, int((~inside).sum()))
