"""A simulated world: the nominal setup the calibrator sees, and the truth
behind it (true arm, true motion) that makes the images."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.model.cameras import Camera, CameraRig
from onlinecal.model.config import Scenario
from onlinecal.model.kinematics import MOUNT_PARAMETERS
from onlinecal.model.motion import ObjectMotion
from onlinecal.model.parameters import ParameterSet
from onlinecal.model.setup import Setup
from onlinecal.model.stereo import StereoRig
from onlinecal.numerics.rotations import transform

__all__ = ["DEMOS", "World", "base_gauge", "build_world", "demo_config"]

#: the demo configs (``demos/*.toml``, installed as ``onlinecal_sim.demos``),
#: the scenarios every study and benchmark runs
DEMOS = resources.files(f"{__package__}.demos")


def demo_config(name: str) -> oc.Config:
    """``demos/<name>.toml``, validated."""
    with resources.as_file(DEMOS / f"{name}.toml") as path:
        return oc.load_config(path)

BASE_PARAMETERS = ("theta1", "alpha0", "a0", "d1")


@dataclass(frozen=True, eq=False)
class World:
    """``setup``: what the calibrator may know (nominal). ``true_robot`` and
    ``true_motion`` make the data; ``translation_offset(t)`` adds the
    non-polynomial part of a back-and-forth translation (zero otherwise)."""

    scenario: Scenario
    setup: Setup
    true_robot: oc.RobotModel
    true_errors: np.ndarray
    true_motion: ObjectMotion
    back_and_forth: bool
    #: the stereo rig the joint schedule aims (``setup.rig`` unless the log is of pixels)
    aim_rig: StereoRig | None = None

    def translation_offset(self, t) -> np.ndarray:
        """Base-frame offset of the object at times t, shape (..., 3)."""
        t = np.asarray(t, float)
        if not self.back_and_forth:
            return np.zeros(t.shape + (3,))
        s = self.scenario
        v = np.asarray(s.velocity)
        speed = np.linalg.norm(v)
        if speed == 0:
            return np.zeros(t.shape + (3,))
        # triangle wave 0 -> amplitude -> 0 along v at constant speed
        period = 2 * s.amplitude / speed
        phase = np.mod(t, period) * speed
        travel = np.where(phase <= s.amplitude, phase, 2 * s.amplitude - phase)
        return np.multiply.outer(travel, v / speed)

    def object_pose(self, t) -> np.ndarray:
        """True object pose(s) in the true base frame."""
        T = self.true_motion.pose(t)
        T[..., :3, 3] += self.translation_offset(t)
        return T

    @property
    def truth_names(self) -> tuple:
        """The parameters of :meth:`truth_errors`: the link errors, then the mount's."""
        return self.setup.robot.parameter_names + MOUNT_PARAMETERS

    def truth_errors(self, t) -> np.ndarray:
        """The true errors (``truth_names``) at times ``t``, shape (N, p):
        the scenario's errors plus ``[scenario.drift]`` (``rate`` per second,
        ``warmup`` rising as ``1 - exp(-t / warmup_time)``) and every knock
        whose time ``at`` is at or before ``t``. Not moved into the base
        gauge (``truth`` is)."""
        s = self.scenario
        t = np.atleast_1d(np.asarray(t, float))
        names = self.truth_names
        out = np.tile(np.concatenate([self.true_errors, s.mount_error]), (t.size, 1))
        rise = 1.0 - np.exp(-t / s.warmup_time)
        for name, rate in s.drift_rate.items():
            out[:, names.index(name)] += rate * t
        for name, change in s.drift_warmup.items():
            out[:, names.index(name)] += change * rise
        for at, name, size in s.knocks:
            out[:, names.index(name)] += np.where(t >= at, size, 0.0)
        return out

    def robot_at(self, t: float) -> oc.RobotModel:
        """The true arm at time ``t`` (``true_robot`` when the scenario does not change)."""
        if not self.scenario.changes:
            return self.true_robot
        e = self.truth_errors(t)[0]
        n4 = 4 * self.setup.robot.n
        return self.setup.robot.with_errors(e[:n4]).with_mount_error(e[n4:])

    def truth(self) -> dict:
        """``truth.toml``: link errors with the base four moved into the motion
        (docs/model.md section 8), motion in that frame (docs/formats.md)."""
        robot = self.setup.robot
        errors = dict(zip(robot.parameter_names, self.true_errors.tolist()))
        for k in BASE_PARAMETERS:
            errors[k] = 0.0
        G = base_gauge(robot, self.true_errors)
        motion = self.true_motion.transformed(np.linalg.inv(G)).as_dict()
        if self.back_and_forth:
            motion["translation_profile"] = "back_and_forth"
            motion["amplitude"] = self.scenario.amplitude
        out = {"link_errors": errors, "motion": motion}
        if any(self.scenario.mount_error):
            out["mount_error"] = dict(zip(MOUNT_PARAMETERS, map(float, self.scenario.mount_error)))
        return out


def base_gauge(robot: oc.RobotModel, errors) -> np.ndarray:
    """``G`` with ``A_1(true) = G A_1(nominal)`` for every theta_1 (docs/model.md section 8):
    ``G = Rx(da0) Tx(da0) M Rz(dtheta1) Tz(dd1) M^-1``, ``M = Rx(alpha0) Tx(a0)``."""
    n = robot.n
    dth, dal, da, dd = errors[0], errors[n], errors[2 * n], errors[3 * n]

    def rx(a):
        return transform(quaternion=Rotation.from_rotvec([a, 0, 0]).as_quat())

    def rz(a):
        return transform(quaternion=Rotation.from_rotvec([0, 0, a]).as_quat())

    M = rx(robot.alpha[0]) @ transform([robot.a[0], 0, 0])
    return (rx(dal) @ transform([da, 0, 0]) @ M @ rz(dth) @ transform([0, 0, dd])
            @ np.linalg.inv(M))


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _robot(s: Scenario) -> oc.RobotModel:
    r = s.robot
    if r.model != "custom":
        return oc.robots.BUILTIN[r.model]()
    return oc.RobotModel.from_mdh(alpha=r.alpha, a=r.a, theta_offset=r.theta_offset, d=r.d,
                                  mount=transform(r.mount_translation, _unit(r.mount_quaternion)))


def build_world(s: Scenario) -> World:
    """Build the nominal setup and the truth of a scenario."""
    robot = _robot(s)
    n = robot.n
    errors = np.concatenate([np.full(2 * n, s.error_angle), np.full(2 * n, s.error_length)])
    for name, value in s.error_values.items():
        if name not in robot.parameter_names:
            raise oc.ConfigError(f"[scenario.link_errors.values] {name}: unknown parameter; "
                                 f"this robot has {list(robot.parameter_names)}")
        errors[robot.parameter_names.index(name)] = value
    half = s.baseline / 2
    rig = StereoRig(s.focal_length, transform([-half, 0, 0]), transform([half, 0, 0]),
                    s.image_sigma)
    back_and_forth = s.translation == "back_and_forth"
    static = s.motion_model == "static"
    degree = 0 if static or s.translation == "none" else 1
    setup = Setup(robot, _pixel_rig(s, rig) if s.pixel_cameras else rig,
                  np.asarray(s.object_points), s.motion_model, degree, s.sample_interval,
                  exact=not back_and_forth)
    points = setup.object_points
    orientation0 = _unit(s.orientation0)
    R0 = Rotation.from_quat(orientation0)
    centroid0 = R0.apply(points.mean(axis=0)) + np.asarray(s.position0)
    omega = np.zeros(3) if static else s.rotation_rate * _unit(s.rotation_axis)
    body = (s.body_rate * _unit(s.body_axis) if s.motion_model == "constant_precession"
            else np.zeros(3))
    velocity = [] if degree == 0 or back_and_forth else [s.velocity]
    motion = ObjectMotion.create(s.motion_model, omega=omega, orientation0=orientation0,
                                 position0=s.position0,
                                 centre0=np.asarray(s.position0) + np.asarray(s.axis_offset),
                                 translation=velocity, omega_body=body,
                                 feature_centroid=centroid0)
    true_robot = robot.with_errors(errors).with_mount_error(s.mount_error)
    return World(s, setup, true_robot, errors, motion, back_and_forth and not static, rig)


def _pixel_rig(s: Scenario, stereo: StereoRig) -> CameraRig:
    """Pixel cameras at the first ``pixel_cameras`` poses of the stereo rig
    (left, right) with its field of view: ``s.pixels`` pixels across
    ``image_width``, the principal point at the image centre, noise
    ``noise_px`` per pixel coordinate."""
    f = s.pixels * s.focal_length / s.image_width
    c = 0.5 * (s.pixels - 1)
    cameras = [Camera(name, s.pixels, s.pixels, f, f, c, c, s.distortion,
                      s.distortion_coefficients, pose)
               for name, pose in zip(("left", "right")[:s.pixel_cameras],
                                     (stereo.left, stereo.right))]
    return CameraRig(tuple(cameras), s.noise_px)


def equivalent_errors(params: ParameterSet, true_robot: oc.RobotModel, pinned,
                      samples: int = 300, seed: int = 0) -> np.ndarray:
    """The errors of ``params`` (links, and the mount if estimated), with
    ``pinned`` held at 0, whose kinematics best reproduce ``true_robot`` up
    to a constant base transform (the gauge).

    Exact for the base four (docs/model.md section 8); for a parallel pair whose
    true twist error breaks the symmetry it is the closest equivalent arm,
    which is what a calibrator pinning that parameter can estimate. Fitted
    on ``samples`` random configurations by least squares on the rig-pose
    twist (rotation weighted by the arm's reach).
    """
    from scipy.optimize import least_squares

    from onlinecal.numerics.rotations import exp_so3, twist_between

    robot = params.robot
    names = params.names
    free = np.array([k for k, n in enumerate(names) if n not in set(pinned)])
    Q = np.random.default_rng(seed).uniform(-np.pi, np.pi, (samples, robot.n))
    target = true_robot.fk(Q)
    scale = np.array([robot.reach()] * 3 + [1.0] * 3)
    start = np.zeros(params.size)

    def residual(theta):
        e = start.copy()
        e[free] = theta[6:]
        G = np.eye(4)
        G[:3, :3], G[:3, 3] = exp_so3(theta[:3]), theta[3:6]
        return (twist_between(G @ params.model(e).fk(Q), target) * scale).ravel()

    sol = least_squares(residual, np.concatenate([np.zeros(6), start[free]]), xtol=1e-15,
                        ftol=1e-15, gtol=1e-15)
    out = start.copy()
    out[free] = sol.x[6:]
    return out
