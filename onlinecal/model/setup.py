"""The nominal world a calibrator may know: robot, stereo rig, object model
and the declared motion model (a log's ``setup.toml``, docs/formats.md)."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import OnlinecalError, SetupError
from .devices import KINDS, DeviceSetup
from .kinematics import RobotModel
from .motion import MOTION_MODELS
from .stereo import StereoRig
from .tables import Table, pose_table, read_pose, read_robot, robot_table

__all__ = ["Setup", "load_setup", "setup_from_dict"]


@dataclass(frozen=True, eq=False)
class Setup:
    """Robot + rig + object + motion model.

    ``object_points`` (P, 3): feature points in the object frame.
    ``motion_model``: one of ``constant_rotation``, ``constant_precession``,
    ``static``; ``translation_degree`` m of the translation polynomial;
    ``sample_interval`` nominal seconds between frames; ``exact`` False when
    the data were made outside the declared model.
    """

    robot: RobotModel
    rig: StereoRig
    object_points: np.ndarray
    motion_model: str = "constant_rotation"
    translation_degree: int = 1
    sample_interval: float = 1.0
    exact: bool = True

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

    @classmethod
    def from_dict(cls, data, where: str = "setup") -> Setup:
        """Build from a parsed ``setup.toml``; errors name ``where`` and the key."""
        top = Table(data, where, SetupError)
        if top.has("measurement"):
            m = top.sub("measurement")
            m.string("kind", choices=("image_points",))
            m.done()
        robot = read_robot(top.sub("robot", required=True))
        s = top.sub("stereo", required=True)
        rig = StereoRig(s.number("focal_length", positive=True), read_pose(s.sub("left", True)),
                        read_pose(s.sub("right", True)), s.number("image_sigma", positive=True))
        s.done()
        o = top.sub("object", required=True)
        points = o.array("points", shape=(None, 3))
        o.done()
        m = top.sub("motion", required=True)
        model = m.string("model", choices=MOTION_MODELS)
        degree = m.integer("translation_degree", minimum=0)
        interval = m.number("sample_interval", positive=True)
        exact = m.boolean("exact", True)
        m.done()
        top.done()
        try:
            return cls(robot, rig, points, model, degree, interval, exact)
        except SetupError as e:
            raise SetupError(f"{where}: {e}") from None

    def to_dict(self) -> dict:
        """The ``setup.toml`` tables (inverse of :meth:`from_dict`)."""
        return {
            "robot": robot_table(self.robot),
            "stereo": {"focal_length": self.rig.focal_length,
                       "image_sigma": self.rig.image_sigma,
                       "left": pose_table(self.rig.left), "right": pose_table(self.rig.right)},
            "object": {"points": self.object_points.tolist()},
            "motion": {"model": self.motion_model, "translation_degree": self.translation_degree,
                       "sample_interval": self.sample_interval, "exact": self.exact},
        }


def setup_from_dict(data, where: str = "setup"):
    """A :class:`Setup`, or a :class:`onlinecal.model.devices.DeviceSetup` when
    ``[measurement] kind`` names a device (``pose``, ``position``)."""
    m = data.get("measurement") if isinstance(data, dict) else None
    if isinstance(m, dict) and m.get("kind") in KINDS:
        return DeviceSetup.from_dict(data, where)
    return Setup.from_dict(data, where)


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
        return setup_from_dict(data, str(path))
    except OnlinecalError as e:
        msg = str(e)
        raise SetupError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
