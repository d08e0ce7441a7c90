"""The joint schedule: a new, widely different configuration every sample
that keeps every feature point in both images, in front of both cameras.

Each sample starts from a uniformly random configuration and solves (damped
Gauss-Newton on the joint angles, with the true kinematics) for the object
centroid to land at a random depth and a random spot near the image centre;
a solution is kept only if all points fall inside both images with the
configured margin. Random restarts make consecutive configurations
independent, i.e. "changed widely at every sample" (Kay 1995, section IV).
Given a ``start``, each try starts near it instead (a continuous
recording's next waypoint).
"""

from __future__ import annotations

import numpy as np

import onlinecal as oc
from onlinecal.model.stereo import StereoRig

__all__ = ["ScheduleError", "aim", "visible"]


class ScheduleError(oc.ConfigError):
    """No configuration sees the object: the scenario's [scenario.schedule] or
    [scenario.motion] position cannot be met by this arm."""


def visible(rig: StereoRig, points_rig, half_width: float) -> bool:
    """All points in front of both cameras and inside both images (|u|, |v| <= half_width)."""
    Y = rig.to_cameras(points_rig)
    if np.any(Y[..., 2] <= 0):
        return False
    uv = rig.focal_length * Y[..., :2] / Y[..., 2:3]
    return bool(np.all(np.abs(uv) <= half_width))


def aim(robot: oc.RobotModel, rig: StereoRig, points_base, rng: np.random.Generator, *,
        depth_min: float, depth_max: float, half_width: float, joint_range: float,
        tries: int = 200, iterations: int = 30, start=None, step: float = 0.3) -> np.ndarray:
    """A joint configuration from which the rig sees all ``points_base`` (P, 3).

    ``half_width`` is the usable half image (image-plane units, margin
    already taken off). Each try starts uniformly in the joint range, or
    with ``start``, normally distributed around it (``step`` rad per joint).
    Raises :class:`ScheduleError` after ``tries`` restarts.
    """
    n = robot.n
    centroid = points_base.mean(axis=0)
    spread = 0.5 * half_width / rig.focal_length
    for _ in range(tries):
        q = rng.uniform(-joint_range, joint_range, n) if start is None else \
            start + rng.normal(0.0, step, n)
        depth = rng.uniform(depth_min, depth_max)
        target = np.array([*rng.uniform(-spread, spread, 2) * depth, depth])
        for _ in range(iterations):
            T = robot.fk(q)
            R, p = T[:3, :3], T[:3, 3]
            c_rig = R.T @ (centroid - p)
            r = c_rig - target
            if r @ r < 1e-10 * depth ** 2:
                break
            # joint i is a left twist (z_i, o_i x z_i): d c_rig = -R^T (z_i x c + o_i x z_i)
            Jt = robot.error_jacobian(q)[:, :n]
            J = -R.T @ (np.cross(Jt[:3].T, centroid).T + Jt[3:])
            lam = 1e-6 * np.trace(J.T @ J) + 1e-12
            q = q - J.T @ np.linalg.solve(J @ J.T + lam * np.eye(3), r)
        ref = 0.0 if start is None else start           # no turn by 2 pi from the start
        q = ref + np.mod(q - ref + np.pi, 2 * np.pi) - np.pi
        if np.all(np.abs(q) <= joint_range):
            T = robot.fk(q)
            pts_rig = (points_base - T[:3, 3]) @ T[:3, :3]
            if depth_min * 0.9 <= pts_rig[:, 2].mean() <= depth_max * 1.1 and \
                    visible(rig, pts_rig, half_width):
                return q
    raise ScheduleError(
        f"[scenario.schedule]: no joint configuration of this arm sees the object at "
        f"{np.round(centroid, 3).tolist()} within depth [{depth_min}, {depth_max}] after "
        f"{tries} tries; move [scenario.motion] position0 into the arm's reach or widen the "
        "depth range")
