"""The nominal world a calibrator may know: robot, stereo rig or pixel
cameras, object model (plain points or markers) and the declared motion
model (a log's ``setup.toml``, docs/formats.md)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import OnlinecalError, SetupError
from ..numerics.rotations import transform
from .boards import KINDS as BOARDS
from .boards import Board
from .camera_files import read_camera_file
from .cameras import Camera, CameraRig
from .chain import JointChain
from .devices import KINDS, DeviceSetup
from .flange_poses import FlangePoseArm
from .kinematics import RobotModel
from .markers import Markers
from .motion import MOTION_MODELS
from .stereo import StereoRig
from .tables import (
    REQUIRED,
    Table,
    UrdfSource,
    pose_table,
    read_arm,
    read_pose,
    robot_table,
    urdf_table,
)

__all__ = ["CAMERAS_ON", "OBJECT_ON", "Setup", "load_setup", "setup_from_dict"]

#: where the cameras are (``[cameras] on``): on the arm (the rig frame
#: {n+1}) or fixed in the base frame
CAMERAS_ON = ("flange", "world")
#: where the target is (``[object] on``): the freely moving object of
#: ``[motion]``, fixed in the base frame, or carried by the arm (frame {n})
OBJECT_ON = ("moving", "world", "flange")


@dataclass(frozen=True, eq=False)
class Setup:
    """Robot + rig + object + motion model.

    ``object_points`` (P, 3): feature points in the object frame.
    ``motion_model``: one of ``constant_rotation``, ``constant_precession``,
    ``static``; ``translation_degree`` m of the translation polynomial;
    ``sample_interval`` nominal seconds between frames; ``exact`` False when
    the data were made outside the declared model. ``rig``: a
    :class:`StereoRig` (``[stereo]``) or a :class:`CameraRig`
    (``[[camera]]``); ``markers`` the object's markers (None: plain points
    or a board); ``board`` the printed board whose corners are the points
    (None: points or markers; :mod:`.boards`); ``joint_names`` the
    joints' names in a recording's joint states, in joint order (empty:
    the states list the joints in order; a URDF arm's are its joints');
    ``urdf`` where a URDF arm was read from (``[robot] urdf``; None for a
    modified-DH table; a URDF arm is a :class:`.chain.JointChain`).

    ``cameras_on`` and ``object_on`` say where the cameras and the target
    are (``CAMERAS_ON``, ``OBJECT_ON``), ``object_pose`` the target's
    nominal pose in its frame of attachment (``[object.pose]``; identity by
    default). A mounting other than cameras on the flange and a moving
    object (:attr:`mounted`) is calibrated as a pose device
    (:mod:`onlinecal.io.pose_log`); its arm may be a
    :class:`.flange_poses.FlangePoseArm` (no ``[robot]``: the frames give
    the flange poses).
    """

    robot: RobotModel | JointChain
    rig: StereoRig | CameraRig
    object_points: np.ndarray
    motion_model: str = "constant_rotation"
    translation_degree: int = 1
    sample_interval: float = 1.0
    exact: bool = True
    markers: Markers | None = None
    joint_names: tuple = ()
    board: Board | None = None
    urdf: UrdfSource | None = None
    cameras_on: str = "flange"
    object_on: str = "moving"
    object_pose: np.ndarray | None = None

    def __post_init__(self):
        pts = np.array(self.object_points, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] < 3 or not np.all(np.isfinite(pts)):
            raise SetupError(f"object.points: expected at least 3 finite [x, y, z] points, "
                             f"got shape {list(pts.shape)}")
        if np.linalg.svd(pts - pts.mean(0), compute_uv=False)[1] <= 1e-9 * np.abs(pts).max():
            raise SetupError("object.points: the points are collinear; a pose needs "
                             ">= 3 non-collinear points")
        pts.setflags(write=False)
        object.__setattr__(self, "object_points", pts)
        if self.motion_model not in MOTION_MODELS:
            raise SetupError(f"motion.model: {self.motion_model!r} is not one of "
                             f"{list(MOTION_MODELS)}")
        _check_mounting(self)

    @property
    def mounted(self) -> bool:
        """Whether the target is fixed in the world or on the flange (a pose
        device's mounting, class doc), not the moving object of ``[motion]``."""
        return self.object_on != "moving"

    @classmethod
    def from_dict(cls, data, where: str = "setup", base: Path | None = None) -> Setup:
        """Build from a parsed ``setup.toml``; errors name ``where`` and the key.
        ``base``: the folder a ``[cameras] file`` is relative to (None: the
        working directory)."""
        top = Table(data, where, SetupError)
        if top.has("measurement"):
            m = top.sub("measurement")
            m.string("kind", choices=("image_points",))
            m.done()
        mounted = _object_on(top) != "moving"
        if top.has("robot") or not mounted:
            r = top.sub("robot", required=True)
            robot, source = read_arm(r, base)
            names = _joint_names(r, robot.n)
            if source is not None:
                if names:
                    r.fail("joint_names", "a URDF arm's joints are named by its URDF; remove "
                                          "joint_names")
                names = robot.names
            r.done()
        else:       # the frames give the flange poses (docs/formats.md)
            robot, source, names = FlangePoseArm(np.eye(4)), None, ()
        rig, cameras_on = _rig(top, base)
        o = top.sub("object", required=True)
        object_on = o.string("on", "moving", choices=OBJECT_ON)
        pose = read_pose(o.sub("pose")) if o.has("pose") else None
        markers, board, points = _object(o)
        m = top.sub("motion", required=not mounted)
        model = m.string("model", "static" if mounted else REQUIRED, choices=MOTION_MODELS)
        degree = m.integer("translation_degree", 0 if mounted else REQUIRED, minimum=0)
        interval = m.number("sample_interval", 1.0 if mounted else REQUIRED, positive=True)
        exact = m.boolean("exact", True)
        m.done()
        top.done()
        try:
            return cls(robot, rig, points, model, degree, interval, exact, markers, names,
                       board, source, cameras_on, object_on, pose)
        except SetupError as e:
            raise SetupError(f"{where}: {e}") from None

    def record(self) -> dict:
        """The setup's exact contents (arrays as given, not via quaternions;
        a checkpoint's record)."""
        return {"robot": self.robot.record(), **self.rig.record(),
                "object": {"points": self.object_points},
                "motion": {"model": self.motion_model,
                           "translation_degree": self.translation_degree,
                           "sample_interval": self.sample_interval, "exact": self.exact}}

    def to_dict(self, folder: Path | None = None) -> dict:
        """The ``setup.toml`` tables (inverse of :meth:`from_dict`; ``folder``,
        the setup's, is where its files would be relative to)."""
        rig = self.rig.tables()
        tables = {}
        if not isinstance(self.robot, FlangePoseArm):
            robot = robot_table(self.robot) if self.urdf is None else \
                urdf_table(self.urdf, self.robot.mount, folder)
            if self.joint_names and self.urdf is None:
                robot["joint_names"] = list(self.joint_names)
            tables["robot"] = robot
        obj = self._object_table()
        if self.cameras_on != "flange":
            rig["cameras"]["on"] = self.cameras_on
        if self.mounted:
            obj["on"] = self.object_on
        if self.object_pose is not None:
            obj["pose"] = pose_table(self.object_pose)
        return {
            **tables,
            **rig,
            "object": obj,
            "motion": {"model": self.motion_model, "translation_degree": self.translation_degree,
                       "sample_interval": self.sample_interval, "exact": self.exact},
        }

    def _object_table(self) -> dict:
        """``[object]``: the board's keys, the markers, or the plain points."""
        m = self.markers
        if self.board is not None:
            return self.board.table()
        if m is None:
            return {"points": self.object_points.tolist()}
        return {"dictionary": m.dictionary,
                "marker": [{"id": i, "size": size, **pose_table(T)}
                           for i, size, T in zip(m.ids, m.sizes, m.poses)]}


def _joint_names(r: Table, n: int) -> tuple:
    names = r.value("joint_names", [])
    if not (isinstance(names, list) and all(isinstance(x, str) for x in names)) or \
            (names and len(names) != n) or len(set(names)) != len(names):
        r.fail("joint_names", f"expected {n} distinct names (one per joint), got {names!r}")
    return tuple(names)


def _object_on(top: Table) -> str:
    """``[object] on`` as given (read again, and checked, with the object)."""
    o = top.data.get("object") if isinstance(top.data, dict) else None
    return o.get("on", "moving") if isinstance(o, dict) else "moving"


def _check_mounting(s: Setup) -> None:
    """The mountings docs/formats.md names: cameras on the flange with the
    object moving or fixed in the world, or cameras fixed in the world
    with the object on the flange."""
    if s.cameras_on not in CAMERAS_ON:
        raise SetupError(f"cameras.on: {s.cameras_on!r} is not one of {list(CAMERAS_ON)}")
    if s.object_on not in OBJECT_ON:
        raise SetupError(f"object.on: {s.object_on!r} is not one of {list(OBJECT_ON)}")
    if (s.cameras_on == "world") != (s.object_on == "flange"):
        fix = 'object.on = "flange" (eye-to-hand)' if s.cameras_on == "world" else \
            'cameras.on = "world" (eye-to-hand), or object.on = "world" (eye-in-hand)'
        raise SetupError(f"object.on: {s.object_on!r} with cameras.on = {s.cameras_on!r} "
                         f"leaves nothing moving between the cameras and the target; use {fix}")
    if s.mounted and not (s.rig.in_pixels and len(s.rig) == 1):
        where = "on the flange" if s.object_on == "flange" else "fixed in the world"
        raise SetupError(f"object.on: a target {where} is calibrated from one pixel camera "
                         "(one [[camera]] table); give one camera per setup")


def _rig(top: Table, base: Path | None) -> tuple[StereoRig | CameraRig, str]:
    """``[stereo]``, or ``[cameras]`` with ``[[camera]]`` tables or a
    calibration ``file`` (relative to ``base``, the setup's folder); and
    where the cameras are (``[cameras] on``)."""
    if top.has("stereo") or not (top.has("camera") or top.has("cameras")):
        if top.has("camera") or top.has("cameras"):
            top.fail("stereo", "give either [stereo] or [[camera]] tables, not both")
        s = top.sub("stereo", required=True)
        rig = StereoRig(s.number("focal_length", positive=True), read_pose(s.sub("left", True)),
                        read_pose(s.sub("right", True)), s.number("image_sigma", positive=True))
        s.done()
        return rig, "flange"
    c = top.sub("cameras")
    on = c.string("on", "flange", choices=CAMERAS_ON)
    # "auto": None, the noise estimated online (the full estimator)
    sigma = None if c.value("pixel_sigma", None) == "auto" else \
        c.number("pixel_sigma", positive=True)
    if c.has("file"):
        if top.has("camera"):
            top.fail("camera", "give either [cameras] file or [[camera]] tables, not both")
        mount = read_pose(c.sub("mount")) if c.has("mount") else np.eye(4)
        file = Path(c.string("file"))
        c.done()
        return CameraRig(tuple(read_camera_file(base / file if base else file, mount)),
                         sigma), on
    c.done()
    cameras = []
    for t in top.tables("camera"):
        name = t.string("name")
        try:
            cameras.append(Camera(
                name, t.integer("width", minimum=1), t.integer("height", minimum=1),
                t.number("fx", positive=True), t.number("fy", positive=True),
                t.number("cx"), t.number("cy"),
                t.string("distortion", "none"), t.array("coefficients", [], shape=(None,)),
                transform(t.array("translation", shape=(3,)),
                          t.array("quaternion", shape=(4,)), field=t.where)))
        except SetupError as e:
            raise SetupError(f"{t.where}: {e}") from None
        t.done()
    if not cameras:
        top.fail("camera", "a [cameras] setup needs at least one [[camera]] table")
    return CameraRig(tuple(cameras), sigma), on


def _object(o: Table) -> tuple[Markers | None, Board | None, np.ndarray]:
    """``[object]``: plain ``points``, a ``dictionary`` with
    ``[[object.marker]]`` tables (their corners are the points), or a
    ``board`` (:mod:`.boards`; its corners are the points)."""
    # a ChArUco board's ``marker`` is its markers' side, not [[object.marker]]
    given = [k for k in ("points", "marker", "board") if o.has(k)
             and (k != "marker" or isinstance(o.data[k], list))]
    if len(given) > 1:
        o.fail(given[1], "give either points or dictionary with [[object.marker]] tables, or "
                         f"a board: one of them, not {given}")
    if o.has("board"):
        board = _board(o)
        return None, board, board.points()
    if not o.has("dictionary"):
        points = o.array("points", shape=(None, 3))
        o.done()
        return None, None, points
    dictionary = o.string("dictionary")
    ids, sizes, poses = [], [], []
    for t in o.tables("marker"):
        ids.append(t.integer("id", minimum=0))
        sizes.append(t.number("size", positive=True))
        poses.append(read_pose(t))
    o.done()
    markers = Markers(dictionary, tuple(ids), tuple(sizes), tuple(poses))
    return markers, None, markers.points()


def _counts(o: Table, key: str) -> tuple:
    value = o.value(key)
    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(n, int) and not isinstance(n, bool) for n in value)):
        o.fail(key, f"expected two integer counts [along x, along y], got {value!r}")
    return tuple(value)


def _board(o: Table) -> Board:
    """``[object] board = "charuco" | "checkerboard" | "aprilgrid"`` with its
    geometry keys (docs/formats.md "Boards")."""
    kind = o.string("board", choices=BOARDS)
    if kind == "charuco":
        board = Board.charuco(_counts(o, "squares"), o.number("square", positive=True),
                              o.number("marker", positive=True), o.string("dictionary"),
                              o.boolean("legacy", False))
    elif kind == "checkerboard":
        board = Board.checkerboard(_counts(o, "inner_corners"),
                                   o.number("square", positive=True))
    else:
        board = Board.aprilgrid(o.integer("tag_cols", minimum=1),
                                o.integer("tag_rows", minimum=1),
                                o.number("tag_size", positive=True),
                                o.number("tag_spacing", positive=True),
                                o.string("dictionary", "DICT_APRILTAG_36h11"))
    o.done()
    return board


def setup_from_dict(data, where: str = "setup", base: Path | None = None):
    """A :class:`Setup`, or a :class:`onlinecal.model.devices.DeviceSetup` when
    ``[measurement] kind`` names a device (``pose``, ``position``); ``base``
    as for :meth:`Setup.from_dict`."""
    m = data.get("measurement") if isinstance(data, dict) else None
    if isinstance(m, dict) and m.get("kind") in KINDS:
        return DeviceSetup.from_dict(data, where, base)
    return Setup.from_dict(data, where, base)


def load_setup(path):
    """Read and validate a ``setup.toml`` (a :class:`Setup`, or a device's
    :class:`onlinecal.model.devices.DeviceSetup`); raises :class:`SetupError`
    naming file and key."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SetupError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SetupError(f"{path}: not valid TOML ({e})") from None
    try:
        return setup_from_dict(data, str(path), path.parent)
    except OnlinecalError as e:
        msg = str(e)
        raise SetupError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
