"""A continuous recording of the arm, as a real one gives it: the arm moves
smoothly between frames, the joint states stream at their own rate, and
the images are stamped with a time offset from the joints' clock.

The joint path is a cubic spline through waypoints (``aim`` with each
waypoint started near the last, so the cameras keep the object in view);
frames come at ``frame_rate`` and the joint states at ``joint_factor``
times that rate. A frame captured at true time ``tau`` is stamped
``tau - time_offset``, so that the joint angles of an image stamped ``t``
are ``q(t + time_offset)`` (docs/formats.md "Camera-to-joint time offset").
The object carries a cube of six ArUco markers; each camera's image is
rendered (:mod:`.render`) and the recording written as a ROS bag
(:mod:`.bags`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.interpolate import CubicSpline

from onlinecal.estimators.batch import BatchProblem, GaugeOptions, crlb
from onlinecal.io.joint_stream import JointStream
from onlinecal.io.logs import RecordedLog
from onlinecal.model.markers import Markers
from onlinecal.model.parameters import TIME_OFFSET
from onlinecal.numerics.rotations import invert, transform

from .bags import write_bag
from .render import MarkerRenderer
from .scenario import World, build_world
from .schedule import aim
from .study import true_motion_point

__all__ = ["Recording", "cube_markers", "record"]


def cube_markers(side: float, dictionary: str = "DICT_4X4_50") -> Markers:
    """Six markers of side ``0.8 side``, one on each face of a cube of side
    ``side`` centred on the object origin, each facing out."""
    h = side / 2
    faces = [([0, 0, h], [0, 0, 0, 1]), ([0, 0, -h], [1, 0, 0, 0]),
             ([h, 0, 0], [0, np.sqrt(0.5), 0, np.sqrt(0.5)]),
             ([-h, 0, 0], [0, -np.sqrt(0.5), 0, np.sqrt(0.5)]),
             ([0, h, 0], [-np.sqrt(0.5), 0, 0, np.sqrt(0.5)]),
             ([0, -h, 0], [np.sqrt(0.5), 0, 0, np.sqrt(0.5)])]
    return Markers(dictionary, tuple(range(6)), (0.8 * side,) * 6,
                   tuple(transform(t, q) for t, q in faces))


@dataclass(frozen=True, eq=False)
class Recording:
    """``world`` (its setup: two undistorted pixel cameras, the marker cube),
    the frames' stamps ``t`` and true times ``tau``, the joint stream
    ``t_joints``/``q_joints`` and the offset between the two clocks."""
    world: World
    t: np.ndarray
    tau: np.ndarray
    t_joints: np.ndarray
    q_joints: np.ndarray
    time_offset: float
    path: CubicSpline

    @cached_property
    def _renderers(self) -> list:
        """A renderer per camera, made once (each inverts its lens over the image)."""
        return [MarkerRenderer(cam, supersample=2) for cam in self.world.setup.rig.cameras]

    def images(self, k: int, blur: float = 0.0, noise: float = 0.0, rng=None) -> list:
        """Frame k's image of each camera (8-bit grey), blurred by ``blur``
        pixels and with sensor ``noise`` grey levels drawn from ``rng``
        (:meth:`.render.MarkerRenderer.render`)."""
        w = self.world
        F = w.true_robot.fk(self.path(self.tau[k]))
        obj = w.object_pose(self.tau[k])
        return [r.render(w.setup.markers, invert(F @ cam.pose) @ obj, blur=blur, noise=noise,
                         rng=rng)
                for cam, r in zip(w.setup.rig.cameras, self._renderers)]

    def log_arrays(self, noise_px: float, seed: int = 0):
        """``(t, q, qdot, qddot, pixels)`` of a log of this recording without images:
        the exact projections of the marker corners at the frames' true
        times plus Gaussian noise of ``noise_px`` per coordinate, the joints
        interpolated from the joint stream at the frames' stamps (what
        ``onlinecal track`` writes, with a perfect corner detector)."""
        w = self.world
        q, qdot, qddot, _ = JointStream(self.t_joints, self.q_joints).at(self.t)
        rng = np.random.default_rng(seed)
        pixels = []
        for tau in self.tau:
            T = invert(w.true_robot.fk(self.path(tau))) @ w.object_pose(tau)
            X = w.setup.object_points @ T[:3, :3].T + T[:3, 3]
            uv = w.setup.rig.project(X)
            pixels.append(uv + noise_px * rng.standard_normal(uv.shape))
        return self.t, q, qdot, qddot, np.array(pixels)

    def log(self, noise_px: float, seed: int = 0, setup=None) -> RecordedLog:
        """:meth:`log_arrays` as ``onlinecal track``'s log of them reads back
        (its joint stream included), under ``setup`` (default the world's)."""
        t, q, qdot, qddot, pixels = self.log_arrays(noise_px, seed)
        return RecordedLog(setup or self.world.setup, t, q, pixels=pixels, qdot=qdot,
                           qddot=qddot, joint_t=self.t_joints, joint_q=self.q_joints)

    def samples(self, noise_px: float, seed: int = 0, joints_at: float = 0.0) -> list:
        """:meth:`log`'s frames as the calibrator takes them
        (:meth:`onlinecal.io.logs.RecordedLog.samples`)."""
        return list(self.log(noise_px, seed).samples(joints_at))

    def bound(self, frames, noise, time_offset_std=None) -> dict:
        """The Cramér-Rao bound of ``frames`` at the truth (the link errors in
        the base gauge and, with ``time_offset_std``, the time offset)."""
        truth = dict(self.world.truth()["link_errors"])
        if time_offset_std is not None:
            truth[TIME_OFFSET] = self.time_offset
        return crlb(BatchProblem(self.world.setup, frames, noise), true_motion_point(self.world),
                    truth, GaugeOptions(time_offset_std=time_offset_std))

    def write_bag(self, path, fmt: str = "mcap", topics=("/left/image_raw", "/right/image_raw"),
                  joints_topic: str = "/joint_states", blur: float = 0.0, noise: float = 0.0,
                  seed: int = 0):
        """The recording as a ROS bag at ``path`` (:func:`.bags.write_bag`),
        its images blurred and noisy as :meth:`images` makes them (the
        sensor noise drawn from ``seed``)."""
        names = [f"joint{i + 1}" for i in range(self.q_joints.shape[1])]
        rng = np.random.default_rng(seed)
        frames = [(t, self.images(k, blur, noise, rng)) for k, t in enumerate(self.t)]
        return write_bag(path, fmt, joints_topic, names, self.t_joints, self.q_joints, topics,
                         frames)


def record(scenario, samples: int, frame_rate: float = 10.0, time_offset: float = 0.03,
           joint_factor: int = 5, waypoint_every: float = 1.0, step: float = 0.1,
           side: float = 24.0) -> Recording:
    """A recording of ``samples`` frames of ``scenario`` (its robot, errors,
    object motion and seed; two pixel cameras at its stereo poses)."""
    s = dataclasses.replace(scenario, pixel_cameras=2, distortion="none",
                            distortion_coefficients=(), sample_interval=1.0 / frame_rate)
    world = build_world(s)
    markers = cube_markers(side)
    world = dataclasses.replace(world, setup=dataclasses.replace(
        world.setup, object_points=markers.points(), markers=markers))
    rng = np.random.default_rng(s.seed)
    # clocks start before the first frame: a bag's stamps are not negative
    tau = 2 * waypoint_every + s.sample_interval * np.arange(samples) + time_offset
    knots = np.arange(tau[0] - waypoint_every, tau[-1] + 2 * waypoint_every, waypoint_every)
    half = 0.5 * s.image_width * (1 - s.image_margin)
    q, last = [], None
    for tk in knots:
        pose = world.object_pose(tk)
        pts = world.setup.object_points @ pose[:3, :3].T + pose[:3, 3]
        last = aim(world.true_robot, world.aim_rig, pts, rng, depth_min=s.depth_min,
                   depth_max=s.depth_max, half_width=half, joint_range=s.joint_range,
                   start=last, step=step)
        q.append(last)
    path = CubicSpline(knots, np.array(q), axis=0)
    dt = s.sample_interval / joint_factor
    t_joints = np.arange(knots[0], knots[-1], dt)
    return Recording(world, tau - time_offset, tau, t_joints, path(t_joints), time_offset, path)
