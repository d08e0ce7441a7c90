"""``onlinecal track``: marker corners from a folder of images, joint angles
from a CSV, written as a log of pixel cameras (docs/formats.md "onlinecal
track").

``FRAMES/frames.csv`` (``frame,t``) lists the frames; ``FRAMES/<camera
name>/<frame>.png`` is each camera's image (missing: that camera saw
nothing); ``FRAMES/joints.csv`` (``t,q1,...,qn``) is the joint stream,
interpolated at each frame time (:mod:`.joint_stream`). Markers are found by
``cv2.aruco.ArucoDetector`` (``Markers.detector``), those it missed looked
for again where the pose of the ones it found projects them
(``refineDetectedMarkers`` with the object's markers as one board,
``Markers.board``; cameras with radtan distortion or none, the models
OpenCV's projection takes), their corners refined
(``REFINEMENTS``; by default from the marker's sides, :mod:`.corners`, the
detector's own where those refuse a marker) and matched to the object
points by marker id (``Markers.index``); a corner not detected stays NaN,
so a frame without any detection is kept as "not seen"; an image that
cannot be read (truncated, not an image) is skipped with a warning, as if
that camera had seen nothing, and marked in the log (``images_skipped``).
Then the corners'
noise scales, their detector's shift and their blunders are estimated
from all frames together (:mod:`.corner_noise`): the log holds the
corners moved and each one's ``pixel_scale``. A printed board
(``[object] board``) is found by :class:`.boards.BoardDetector` instead.

A setup whose target is fixed in the world or on the flange
(``[object] on``, ``Setup.mounted``) is written as a pose device's log of
the board's pose in its camera per frame (:mod:`.pose_log`); its frames
may give the flange poses (``FRAMES/flange_poses.csv``, the arm exact:
a setup without ``[robot]``) in place of ``joints.csv``.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections import Counter, deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..errors import LogError, SetupError
from ..model.cameras import Camera
from ..model.flange_poses import FlangePoseArm
from ..model.setup import Setup
from .board_noise import board_scales
from .boards import BoardDetector
from .corner_noise import corner_scales
from .corners import cell_widths, refine_by_edges
from .joint_stream import read_csv, read_joints_csv
from .logs import PixelArrays, write_pixel_log
from .pose_log import read_flange_poses, write_pose_log

__all__ = ["READ_AHEAD", "REFINEMENTS", "CornerDetector", "TrackResult", "track", "track_bag"]

#: the images read ahead of the one being detected (:func:`_read_ahead`)
READ_AHEAD = 4

#: corner refinements: the detector's ``cv2.aruco.CORNER_REFINE_*`` method and
#: whether the corners are then refitted from the marker's sides (:mod:`.corners`)
REFINEMENTS = {"edges": (cv2.aruco.CORNER_REFINE_SUBPIX, True),
               "subpix": (cv2.aruco.CORNER_REFINE_SUBPIX, False),
               "contour": (cv2.aruco.CORNER_REFINE_CONTOUR, False),
               "apriltag": (cv2.aruco.CORNER_REFINE_APRILTAG, False),
               "none": (cv2.aruco.CORNER_REFINE_NONE, False)}


@dataclass(frozen=True, eq=False)
class TrackResult:
    """What :func:`track` wrote: frame times, the pixels (N, C, P, 2), the
    frames outside the joint stream's span (their q is NaN), each
    corner's noise scale (N, C, P; :mod:`.corner_noise`), the images
    skipped as unreadable (N, C; bool) and the views a board's detector
    skipped, by reason (:class:`.boards.BoardDetector`); for a pose log
    (:mod:`.pose_log`) the frames ``posed`` (N,; None otherwise), the
    corner noise ``sigma`` of their covariances, the corners off their
    fit the gate ``dropped`` and the nominal poses ``replaced`` by the
    closed-form solution (:class:`.pose_log.PoseLog`)."""

    t: np.ndarray
    pixels: np.ndarray
    outside: int
    scale: np.ndarray
    unreadable: np.ndarray
    skipped: dict = dataclasses.field(default_factory=dict)
    posed: np.ndarray | None = None
    sigma: float | None = None
    dropped: int = 0
    replaced: dict = dataclasses.field(default_factory=dict)

    def corners(self) -> np.ndarray:
        """(C,) corners found in each camera over all frames."""
        return np.all(np.isfinite(self.pixels), axis=-1).sum(axis=(0, 2))


class CornerDetector:
    """The setup's marker corners in one camera's images, refined by
    ``refinement`` (a key of ``REFINEMENTS``)."""

    def __init__(self, setup: Setup, camera: Camera, refinement: str = "edges"):
        if refinement not in REFINEMENTS:
            raise SetupError(f"refinement: {refinement!r} is not one of {list(REFINEMENTS)}")
        method, self._edges = REFINEMENTS[refinement]
        markers = setup.markers
        self._detector, self._index = markers.detector(method), markers.index()
        self._camera, self._cells = camera, markers.cells
        self._board = markers.board() if camera.distortion in ("radtan", "none") else None
        self._P = setup.object_points.shape[0]

    def __call__(self, image) -> np.ndarray:
        """(P, 3) corners of one grey image: their pixels and their
        marker's border cell in pixels (:func:`.corners.cell_widths`, the
        narrowest side's; NaN where not found): marker id -> its place k,
        corner c -> object point ``4 k + c``. A marker the edge refinement
        refuses (:mod:`.corners`) keeps the detector's own corners."""
        out = np.full((self._P, 3), np.nan)
        corners, ids, rejected = self._detector.detectMarkers(image)
        if ids is None:
            return out
        if self._board is not None:
            cam = self._camera
            corners, ids, _, _ = self._detector.refineDetectedMarkers(
                image, self._board, corners, ids, rejected, cam.matrix, cam.coefficients)
        grey = image.astype(np.float32) if self._edges else None
        for quad, i in zip(corners, ids.ravel()):
            k = self._index.get(int(i))
            if k is None:
                continue
            quad = quad.reshape(4, 2).astype(float)
            refined = refine_by_edges(grey, quad, self._camera, self._cells) \
                if self._edges else None
            out[4 * k:4 * k + 4, :2] = quad if refined is None else refined
            out[4 * k:4 * k + 4, 2] = cell_widths(quad, self._cells).min()
        return out


def _checked(setup: Setup) -> None:
    if not setup.rig.in_pixels:
        raise SetupError("camera: onlinecal track needs [[camera]] tables (pixel cameras), "
                         "not [stereo]")
    if setup.markers is None and setup.board is None:
        raise SetupError("object.dictionary: onlinecal track needs markers ([object] "
                         "dictionary with [[object.marker]] tables) or a board ([object] board)")


def _image_checked(image, cam, where) -> np.ndarray:
    if cam.width and image.shape != (cam.height, cam.width):
        raise LogError(f"{where}: image is {image.shape[1]}x{image.shape[0]}, camera "
                       f"{cam.name!r} is {cam.width}x{cam.height} (setup)")
    return image


def track(frames_dir, setup: Setup, out, progress=None, refinement: str = "edges") -> TrackResult:
    """Detect every camera's corners in every frame of ``frames_dir`` and
    write the log ``out`` (``setup.toml`` with the cameras and markers,
    ``samples.npz`` with ``t q qdot qddot pixels pixel_scale
    images_skipped``); ``progress``: a stream to show the progress and the
    warnings on (None: no progress, warnings by :mod:`warnings`);
    ``refinement`` the corner refinement (``REFINEMENTS``). An unreadable
    image is skipped (that camera saw nothing in that frame) with a
    warning."""
    frames_dir = Path(frames_dir)
    _checked(setup)
    if not frames_dir.is_dir():
        raise LogError(f"{frames_dir}: not a folder (expected frames.csv, joints.csv and one "
                       "folder of images per camera)")
    frames = read_csv(frames_dir / "frames.csv", ["frame", "t"], text=("frame",))
    t = frames["t"]
    if isinstance(setup.robot, FlangePoseArm):
        stream = read_flange_poses(frames_dir / "flange_poses.csv", t)
    else:
        stream = read_joints_csv(frames_dir / "joints.csv", setup.robot.n)
    cams, P = setup.rig.cameras, setup.object_points.shape[0]
    corners = np.full((t.size, len(cams), P, 3), np.nan)
    unreadable = np.zeros((t.size, len(cams)), bool)
    detectors = [_detector(setup, cam, refinement) for cam in cams]
    jobs = [(k, c, frames_dir / cam.name / f"{name}.png")
            for k, name in enumerate(frames["frame"]) for c, cam in enumerate(cams)]
    jobs = [job for job in jobs if job[2].exists()]
    for (k, c, path), image in zip(jobs, _read_ahead([job[2] for job in jobs])):
        if image is None:
            unreadable[k, c] = True
            _warn(f"{path}: unreadable or truncated image, skipped (camera "
                  f"{cams[c].name!r} sees nothing in frame {frames['frame'][k]})", progress)
        else:
            corners[k, c] = detectors[c](_image_checked(image, cams[c], path))
        if progress is not None:
            print(f"\rtrack: frame {k + 1}/{t.size}", end="", file=progress, flush=True)
    if progress is not None and t.size:
        print(file=progress)
    return _written(out, setup, stream, t, corners, detectors, unreadable)


def _read_ahead(paths):
    """Each of ``paths``' grey image in order (None: unreadable), read by a
    thread ``READ_AHEAD`` images ahead of the one given (decoding releases
    the interpreter, so reading overlaps the detection)."""
    with ThreadPoolExecutor(1) as pool:
        pending = deque()
        for path in paths:
            pending.append(pool.submit(cv2.imread, str(path), cv2.IMREAD_GRAYSCALE))
            if len(pending) > READ_AHEAD:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _warn(message: str, stream) -> None:
    """``message`` as a warning line on ``stream`` (over the progress line),
    or through :mod:`warnings` without one."""
    if stream is None:
        warnings.warn(message, stacklevel=3)
    else:
        print(f"\rtrack: warning: {message}", file=stream, flush=True)


def _detector(setup: Setup, camera: Camera, refinement: str = "edges"):
    """The corner detector of one camera: the board's or the markers'."""
    return BoardDetector(setup, camera) if setup.board is not None else \
        CornerDetector(setup, camera, refinement)


def track_bag(bag, setup: Setup, out, joints_topic: str, image_topics,
              progress=None) -> TrackResult:
    """:func:`track` of a ROS bag (:mod:`.bags`): one image topic per camera,
    in ``[[camera]]`` order, and the joint stream of ``joints_topic``."""
    from .bags import read_bag_frames

    _checked(setup)
    if isinstance(setup.robot, FlangePoseArm):
        raise SetupError("robot: a bag gives the joint states of an arm; add the [robot] "
                         "table (flange poses come from FRAMES/flange_poses.csv)")
    cams = setup.rig.cameras
    if len(image_topics) != len(cams):
        raise SetupError(f"--images: {len(image_topics)} topics for {len(cams)} cameras of the "
                         "setup (one topic per [[camera]], in order)")
    detectors = [_detector(setup, cam) for cam in cams]

    def detect(c, image):
        return detectors[c](_image_checked(image, cams[c], f"{bag} {image_topics[c]}"))

    names_from = "[robot] joint_names" if setup.urdf is None else \
        f"the URDF {setup.urdf.path.name}'s chain"
    stream, t, corners = read_bag_frames(bag, joints_topic, image_topics, detect, setup.robot.n,
                                         setup.joint_names, progress, names_from)
    return _written(out, setup, stream, t, corners, detectors,
                    np.zeros(corners.shape[:2], bool))


def _written(out, setup: Setup, stream, t, corners, detectors, unreadable) -> TrackResult:
    """Write the log ``out`` of the frames at ``t`` with the ``corners`` (N,
    C, P, 3) the ``detectors`` found, each corner's scale
    (:func:`.corner_noise.corner_scales`) beside its pixels, and the images
    ``unreadable`` (N, C) that were skipped; ``stream`` the joint stream,
    or the flange poses (N, 4, 4) at ``t``. A mounted board's setup gets a
    pose log (:mod:`.pose_log`)."""
    if setup.board is not None:
        pixels, scale = board_scales(setup, corners[..., :2], corners[..., 2])
    else:
        pixels, scale = corner_scales(setup.rig, setup.object_points, corners[..., :2],
                                      corners[..., 2])
    skipped = dict(sum((getattr(d, "skipped", Counter()) for d in detectors), Counter()))
    if isinstance(stream, np.ndarray):
        q, inside = stream, np.isfinite(stream[:, 0, 0])
    else:
        q, qdot, qddot, inside = stream.at(t)
    if setup.mounted:
        log = write_pose_log(out, setup, t, q, pixels, scale)
        return TrackResult(t, pixels, int((~inside).sum()), scale, unreadable, skipped,
                           log.posed, log.sigma, log.dropped, log.replaced)
    write_pixel_log(out, setup, PixelArrays(t, q, qdot, pixels, qddot=qddot, pixel_scale=scale,
                                            images_skipped=unreadable), joints=stream)
    return TrackResult(t, pixels, int((~inside).sum()), scale, unreadable, skipped)
