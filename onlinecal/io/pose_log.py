"""A board seen by one camera, the camera fixed in the world and the board
on the flange (eye-to-hand) or the camera on the flange and the board
fixed in the world (eye-in-hand), written by ``onlinecal track`` as a pose
device's log (docs/formats.md "Boards, fixed cameras, flange poses").

Each frame's corners give the board's maximum-likelihood pose in the
camera with its covariance (:func:`onlinecal.model.board_pose.board_pose`):
the log's ``pose`` and ``cov``. The device setup
(:func:`pose_device_setup`) is the camera setup's mounting as a pose
device's: eye-to-hand, the sensor in the world at the camera's
``[[camera]]`` pose (its nominal pose in the base frame), the target on
the flange at ``[object.pose]`` (in frame {n}); eye-in-hand, the sensor on
the flange at the rig mount followed by the camera's pose in the rig
frame, the target in the world at ``[object.pose]``. Both poses are then
estimated with the link errors (or alone, the arm exact, when the frames
give the flange poses: ``FRAMES/flange_poses.csv``, :func:`read_flange_poses`).

A nominal pose far from what the frames say (a camera's pose in the cell
known only roughly, a board's on the flange not given) would start the
estimator where its linearisation and its prior (``[filter] initial_std``
``mount_angle``, 2 degrees) do not reach: each of the two nominal poses
whose rotation is more than ``NOMINAL_TRUST`` off the closed-form
robot-world/hand-eye solution of the board poses (OpenCV's
``calibrateRobotWorldHandEye``, Shah's method) is replaced by that
solution (``PoseLog.replaced`` names them).

Each fit drops the corners beyond the corner gate
(:data:`onlinecal.model.board_pose.GATE`) at the noise. With ``[cameras]
pixel_sigma = "auto"`` that noise is first the median over the frames of
a fit's ``chi2 / dof`` at unit noise (each corner's ``pixel_scale`` kept;
a median, which a few frames with blunders do not move), and then the
one the gated fits' residuals say, pooled over all frames, ``sigma^2 =
sum chi2 / sum dof``, the poses' covariances scaled to it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ..errors import LogError
from ..model.board_pose import GATE, board_pose
from ..model.devices import DeviceSetup
from ..model.flange_poses import FlangePoseArm
from ..model.setup import Setup
from .joint_stream import read_csv
from .logs import write_device_log

__all__ = ["FLANGE_HEADER", "NOMINAL_TRUST", "PoseLog", "board_poses", "closed_form_poses",
           "pose_device_setup", "read_flange_poses", "write_pose_log"]

#: ``FRAMES/flange_poses.csv``: time, position and quaternion of frame {n} in the base frame
FLANGE_HEADER = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
#: the rotation (rad) by which a nominal pose may be off the closed-form
#: solution before that replaces it (module doc)
NOMINAL_TRUST = 0.1


@dataclass(frozen=True, eq=False)
class PoseLog:
    """What :func:`write_pose_log` wrote: the frames posed (N,), the
    corner noise ``sigma`` the covariances are of (the setup's, or the
    estimate of ``"auto"``), the corners the gate dropped and the nominal
    poses the closed-form solution ``replaced`` (``"on_flange"``,
    ``"in_world"``; module doc) with their rotations' distance (rad)."""

    posed: np.ndarray
    sigma: float
    dropped: int = 0
    replaced: dict = dataclasses.field(default_factory=dict)


def pose_device_setup(setup: Setup) -> DeviceSetup:
    """The pose device of ``setup``'s mounting (module doc); its noise
    sigmas (unused: every frame has its ``cov``) 0.001 of the arm's reach
    and 0.001 rad."""
    cam = setup.rig.cameras[0]
    nominal = np.eye(4) if setup.object_pose is None else setup.object_pose
    if setup.cameras_on == "world":
        sensor, mount, in_world = "world", nominal, cam.pose
    else:
        sensor, mount, in_world = "flange", setup.robot.mount @ cam.pose, nominal
    robot = setup.robot.with_mount(mount)
    return DeviceSetup(robot, "pose", sensor, in_world, 1e-3 * robot.reach(), 1e-3,
                       setup.sample_interval, setup.urdf, camera=cam.name)


def _fits(setup: Setup, pixels, scale, sigma: float, gate: float | None):
    """``(pose, cov, chi2, dof, dropped)`` per frame of :func:`board_poses`
    at the corner noise ``sigma`` (NaN pose, 0 dof: none found)."""
    cam, points = setup.rig.cameras[0], setup.object_points
    N = pixels.shape[0]
    pose, cov = np.full((N, 4, 4), np.nan), np.full((N, 6, 6), np.nan)
    chi2, dof, dropped = np.zeros(N), np.zeros(N), 0
    for k in range(N):
        sigma_k = sigma * np.where(np.isfinite(scale[k, 0]), scale[k, 0], 1.0)
        fit = board_pose(cam, points, pixels[k, 0], sigma_k, gate)
        if fit is not None:
            pose[k], cov[k], chi2[k], dof[k] = fit.pose, fit.cov, fit.chi2, fit.dof
            dropped += fit.dropped
    return pose, cov, chi2, dof, dropped


def closed_form_poses(sensor: str, flange, board_in_camera):
    """``(X, W)``: the pose on the flange (frame {n}) and the one in the
    world of a pose device with its ``sensor`` on the ``"flange"`` or in
    the ``"world"``, from the flange poses (N, 4, 4) and the board's poses
    in the camera (N, 4, 4), by ``cv2.calibrateRobotWorldHandEye``
    (Shah): ``cT_w = cT_g gT_b bT_w`` with ``c`` the camera (flange) or
    the board (world), so ``gT_c = X`` and ``bT_w = W``. None when it
    fails (fewer than 3 frames, degenerate motion)."""
    seen = board_in_camera if sensor == "flange" else np.linalg.inv(board_in_camera)
    base_in_flange = np.linalg.inv(flange)
    if len(seen) < 3:
        return None
    try:
        Rw, tw, Rg, tg = cv2.calibrateRobotWorldHandEye(
            list(seen[:, :3, :3]), list(seen[:, :3, 3:]), list(base_in_flange[:, :3, :3]),
            list(base_in_flange[:, :3, 3:]), method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH)
    except cv2.error:
        return None
    X, W = np.eye(4), np.eye(4)
    X[:3, :3], X[:3, 3] = Rg.T, -Rg.T @ tg.ravel()
    W[:3, :3], W[:3, 3] = Rw.T, -Rw.T @ tw.ravel()
    ok = all(np.isfinite(T).all() and abs(np.linalg.det(T[:3, :3]) - 1) < 1e-6 for T in (X, W))
    return (X, W) if ok else None


def _trusted(device: DeviceSetup, flange, pose) -> tuple[DeviceSetup, dict]:
    """``device`` with each nominal pose more than ``NOMINAL_TRUST`` off the
    closed-form solution replaced by it, and what was replaced (module doc)."""
    solved = closed_form_poses(device.sensor, flange, pose)
    if solved is None:
        return device, {}
    X, W = solved
    off = {name: float(np.linalg.norm(Rotation.from_matrix(T[:3, :3].T @ N[:3, :3]).as_rotvec()))
           for name, T, N in (("on_flange", X, device.robot.mount), ("in_world", W,
                                                                      device.in_world))}
    replaced = {k: v for k, v in off.items() if v > NOMINAL_TRUST}
    if "on_flange" in replaced:
        device = dataclasses.replace(device, robot=device.robot.with_mount(X))
    if "in_world" in replaced:
        W.setflags(write=False)
        device = dataclasses.replace(device, in_world=W)
    return device, replaced


def board_poses(setup: Setup, pixels, scale=None):
    """``(pose (N, 4, 4), cov (N, 6, 6), posed (N,), sigma, dropped)`` of
    the board in the first camera from its corners ``pixels`` (N, C, P, 2)
    with their noise scales ``scale`` (N, C, P; None: 1): NaN where no
    pose was found; ``sigma`` the corner noise and ``dropped`` the corners
    the gate left out (module doc)."""
    scale = np.ones(pixels.shape[:-1]) if scale is None else np.asarray(scale, float)
    sigma = setup.rig.image_sigma
    if sigma is None:
        _, _, chi2, dof, _ = _fits(setup, pixels, scale, 1.0, None)
        sigma = float(np.sqrt(np.median(chi2[dof > 0] / dof[dof > 0]))) if np.any(dof) else 1.0
    pose, cov, chi2, dof, dropped = _fits(setup, pixels, scale, sigma, GATE)
    if setup.rig.image_sigma is None and dof.sum() > 0:
        ratio = chi2.sum() / dof.sum()
        cov, sigma = cov * ratio, sigma * float(np.sqrt(ratio))
    return pose, cov, np.isfinite(pose[:, 0, 0]), sigma, dropped


def read_flange_poses(path, t) -> np.ndarray:
    """(N, 4, 4) flange poses at the times ``t`` (N,) from
    ``flange_poses.csv`` (``FLANGE_HEADER``, one row per pose, times
    increasing): positions interpolated linearly, rotations by slerp; NaN
    outside the file's span."""
    c = read_csv(path, FLANGE_HEADER)
    s = c["t"]
    if s.size < 2 or np.any(np.diff(s) <= 0):
        raise LogError(f"{path}: expected two or more rows with increasing t")
    quats = np.column_stack([c[k] for k in ("qx", "qy", "qz", "qw")])
    norms = np.linalg.norm(quats, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-6):
        row = int(np.argmax(np.abs(norms - 1.0) > 1e-6))
        raise LogError(f"{path}: line {row + 2}: qx qy qz qw is not a unit quaternion "
                       f"(norm {norms[row]:.6g}); give the flange's rotation as one")
    t = np.asarray(t, float)
    inside = (t >= s[0]) & (t <= s[-1])
    out = np.full((t.size, 4, 4), np.nan)
    out[inside] = np.eye(4)
    out[inside, :3, :3] = Slerp(s, Rotation.from_quat(quats))(t[inside]).as_matrix()
    for i, k in enumerate("xyz"):
        out[inside, i, 3] = np.interp(t[inside], s, c[k])
    return out


def write_pose_log(out, setup: Setup, t, q, pixels, scale=None) -> PoseLog:
    """Write the pose device log ``out`` of ``setup`` (a board's mounting,
    module doc) from the frames at ``t`` (N,) with joint angles ``q`` (N,
    n), or flange poses (N, 4, 4) when the arm is a :class:`FlangePoseArm`,
    and the corners ``pixels`` (N, C, P, 2) with their ``scale``; frames
    without a board pose, or without joints (NaN), are left out."""
    pose, cov, posed, sigma, dropped = board_poses(setup, np.asarray(pixels, float), scale)
    q = np.asarray(q, float)
    flange = isinstance(setup.robot, FlangePoseArm)
    posed &= np.isfinite(q).reshape(len(q), -1).all(axis=1)
    device = pose_device_setup(setup)
    if setup.rig.image_sigma is None:
        device = dataclasses.replace(device, pixel_sigma=sigma)
    keep = np.flatnonzero(posed)
    flange_pose = q[keep] if flange else \
        setup.robot.fk(q[keep]) @ np.linalg.inv(setup.robot.mount)
    device, replaced = _trusted(device, flange_pose, pose[keep])
    write_device_log(Path(out), device, np.asarray(t, float)[keep], q[keep], pose[keep],
                     cov[keep])
    return PoseLog(posed, sigma, dropped, replaced)
