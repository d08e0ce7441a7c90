"""Rendered frames of a printed board (:class:`onlinecal.model.boards.Board`)
as an eye-in-hand camera sees it: the board fixed in the world (the
``static`` motion model: its pose is the object pose, 6 unknowns), the
cameras on the flange, through the renderer's lens distortion, blur and
sensor noise (:mod:`.render`), written as a FRAMES folder for
``onlinecal track``; or eye-to-hand (:func:`write_eye_to_hand_frames`): a
camera fixed in the world, the board on the flange, the arm without link
errors (:func:`board_world` ``exact_arm``) so that the two poses of
``truth.toml`` are the truth in every gauge. Either may give the flange
poses (``flange_poses.csv``, the true ones) in place of the joints;
:func:`mounted_setup` is then the setup of the board's mounting
(``[cameras] on``, ``[object] on``, ``[object.pose]``), calibrated as a
pose device (``onlinecal.io.pose_log``).

The board is drawn from its own pattern through the plane's homography, as
the markers are (:meth:`.render.MarkerRenderer._paint`): a ChArUco board
from ``CharucoBoard.generateImage`` at ``PIXELS`` pattern pixels per square
(its squares' edges, the corners, fall on pattern pixel edges exactly), a
checkerboard from its squares at the same resolution, an AprilGrid tag by
tag (``cv2.aruco.generateImageMarker``) with a black square at each
crossing of the gaps, each at its exact place. Each frame's configuration
is the joint schedule's (:func:`.schedule.aim`), kept when the board's
printed face turns towards every camera by less than ``max_tilt`` from its
optical axis.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.special import erf

from onlinecal.model.boards import Board
from onlinecal.model.cameras import Camera, CameraRig
from onlinecal.model.flange_poses import FlangePoseArm
from onlinecal.model.setup import Setup
from onlinecal.model.stereo import StereoRig
from onlinecal.model.tables import pose_table
from onlinecal.numerics.rotations import exp_so3, invert, transform

from .images import image_world, visible_corners
from .render import PATTERN, MarkerRenderer
from .scenario import World
from .schedule import aim

__all__ = ["BOARDS", "NOMINAL_ERROR", "BoardFrames", "BoardRenderer", "board_world", "corner_image",
           "eye_to_hand_poses", "mounted_setup", "visible_board_corners", "write_board_frames",
           "write_eye_to_hand_frames", "write_flange_poses"]

#: pattern pixels per square of a ChArUco board or a checkerboard
PIXELS = 200

#: the simulator's boards, sized for the paper scenario's views (depth
#: 120-180, 150 across the image at 150): about 40 pixels a square at 640x480
BOARDS = {"charuco": Board.charuco((7, 5), 11.0, 8.25, "DICT_6X6_250"),
          "checkerboard": Board.checkerboard((9, 6), 8.0),
          "aprilgrid": Board.aprilgrid(5, 4, 11.0, 0.3)}

#: the board's pose in the base frame: flat on a table below the paper
#: arm's reach, its printed face up
BOARD_POSITION = (-30.0, 300.0, -60.0)
#: eye-to-hand: each frame's joints' spread around zero, rad
EYE_TO_HAND_STEP = 0.15
#: a mounted board's setup: the 1-sigma of its nominal poses' errors
#: (rotation vector per axis, rad; translation per axis, length unit)
NOMINAL_ERROR = (0.02, 5.0)


class BoardRenderer(MarkerRenderer):
    """Renders one camera's images of a board (module doc), each pattern
    averaged over a supersampled pixel's footprint (``prefilter``)."""

    prefilter = True

    def render_board(self, board: Board, T_cam_board, background: int = 255,
                     blur: float = 0.0, noise: float = 0.0,
                     rng: np.random.Generator | None = None) -> np.ndarray:
        """The 8-bit grey image of ``board`` at pose ``T_cam_board`` (4, 4; board
        frame -> camera), with ``blur`` and ``noise`` as
        :meth:`MarkerRenderer.render`; a board seen from behind is not drawn."""
        if board.kind == "aprilgrid":
            return self._grid(board, T_cam_board, background, blur, noise, rng)
        image = self._blank(background)
        M = np.asarray(T_cam_board, float)
        if M[:3, 2] @ M[:3, 3] > 0:                       # the printed face is at -z
            if board.kind == "charuco":
                nx, ny = board.shape
                pattern = board.opencv_board().generateImage((nx * PIXELS, ny * PIXELS))
                origin = 0.0
            else:
                pattern = _checkers(board.shape)
                origin = -board.side
            scale = board.side / PIXELS
            # pattern pixel (x, y) -> board (X, Y): pixel edges at -0.5 and the squares'
            A = np.array([[scale, 0.0, origin + 0.5 * scale], [0.0, scale, origin + 0.5 * scale],
                          [0.0, 0.0, 1.0]])
            self._paint(image, pattern.astype(np.float32), M, A, board.outline())
        return self._finished(image, blur, noise, rng)

    def _grid(self, board: Board, T, background, blur, noise, rng) -> np.ndarray:
        """An AprilGrid: its tags, then the black squares at the gaps' crossings."""
        image = self._blank(background)
        M = np.asarray(T, float)
        if M[:3, 2] @ M[:3, 3] < 0:                       # the printed face is at +z
            self._draw(image, board.markers(), M)
            gap = board.spacing * board.side
            pitch = board.side + gap
            # as finely sampled as a tag: a coarse pattern's bilinear mask would
            # round the square's corners, the grid's corners
            black = np.zeros((PATTERN, PATTERN), np.float32)
            step = gap / PATTERN
            A = np.array([[step, 0.0, (step - gap) / 2], [0.0, step, (step - gap) / 2],
                          [0.0, 0.0, 1.0]])
            nx, ny = board.shape
            for i in range(nx + 1):
                for j in range(ny + 1):
                    C = M.copy()
                    C[:3, 3] = M[:3, :3] @ [i * pitch - gap / 2, j * pitch - gap / 2, 0] \
                        + M[:3, 3]
                    self._paint(image, black, C, A, _square(gap))
        return self._finished(image, blur, noise, rng)


def _square(side: float) -> np.ndarray:
    return np.array([[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]]) * side / 2


def _checkers(shape) -> np.ndarray:
    """A checkerboard of ``shape`` inner corners, ``PIXELS`` per square,
    black in the square beyond the first inner corner."""
    nx, ny = shape
    y, x = np.mgrid[0:ny + 1, 0:nx + 1]
    cells = np.where((x + y) % 2 == 0, 0, 255).astype(np.uint8)
    return np.kron(cells, np.ones((PIXELS, PIXELS), np.uint8))


def corner_image(c, turn: float, blur: float = 0.8, size: int = 64, samples: int = 16,
                 rounded: bool = True) -> np.ndarray:
    """An image of a chessboard corner at ``c`` (pixels), its edges turned
    by ``turn`` (rad) from the pixel axes, blurred by ``blur`` and
    integrated over each pixel's area (``samples`` per side): 8-bit, or
    float32 where not ``rounded``."""
    o = (np.arange(samples) + 0.5) / samples - 0.5
    y, x = np.mgrid[0:size, 0:size].astype(float)
    X = x[..., None, None] + o[None, None, None, :] - c[0]
    Y = y[..., None, None] + o[None, None, :, None] - c[1]
    u, v = np.cos(turn) * X + np.sin(turn) * Y, -np.sin(turn) * X + np.cos(turn) * Y
    f = erf(u / (np.sqrt(2) * blur)) * erf(v / (np.sqrt(2) * blur))
    grey = 127.5 + 127.5 * f.mean(axis=(-1, -2))
    return np.rint(grey).astype(np.uint8) if rounded else grey.astype(np.float32)


def visible_board_corners(camera: Camera, board: Board, T_cam_board) -> np.ndarray:
    """(P,) the board's corners a camera can see: the printed face towards
    it and, for a ChArUco board or a checkerboard, the corner inside the
    image (``[0, width - 1] x [0, height - 1]``); for an AprilGrid, every
    corner of the tag (:func:`.images.visible_corners`)."""
    if board.kind == "aprilgrid":
        return visible_corners(camera, board.markers(), T_cam_board)
    M = np.asarray(T_cam_board, float)
    Y = board.points() @ M[:3, :3].T + M[:3, 3]
    uv = camera.project(Y)[0]
    inside = np.all((uv >= 0) & (uv <= [camera.width - 1, camera.height - 1]), axis=1)
    return inside & (M[:3, 2] @ M[:3, 3] > 0) & (Y[:, 2] > 0)


def board_world(board: Board, cameras: int = 1, width: int = 640, height: int = 480,
                pixel_sigma: float | None = 0.3, exact_arm: bool = False, **changes) -> World:
    """The paper scenario with ``board`` fixed in the world (``static``
    motion, printed face up at ``BOARD_POSITION``) and ``cameras`` pixel
    cameras of ``width`` x ``height`` on the flange (:func:`.images.image_world`;
    ``changes`` to the scenario, e.g. the distortion); ``exact_arm``: the
    true arm is the nominal one (no link errors)."""
    up = (0.0, 0.0, 0.0, 1.0) if board.kind == "aprilgrid" else (1.0, 0.0, 0.0, 0.0)
    if exact_arm:
        changes = {"error_angle": 0.0, "error_length": 0.0, **changes}
    return image_world(cameras, width, height, pixel_sigma=pixel_sigma, board=board,
                       motion_model="static", position0=BOARD_POSITION, orientation0=up,
                       **changes)


def _nominal(T, rng: np.random.Generator) -> np.ndarray:
    """``T`` (4, 4) with a random error of ``NOMINAL_ERROR``: a setup's
    nominal pose of it."""
    angle, length = NOMINAL_ERROR
    out = np.array(T, float)
    out[:3, :3] = exp_so3(rng.normal(0.0, angle, 3)) @ out[:3, :3]
    out[:3, 3] += rng.normal(0.0, length, 3)
    return out


def mounted_setup(world: World, mount: str, flange_poses: bool, seed: int = 0):
    """``(setup, truth)``: the setup of ``world``'s board mounted as
    ``mount`` (``"eye_in_hand"``: the camera on the flange, the board fixed
    in the world; ``"eye_to_hand"``: :func:`eye_to_hand_poses`) with its
    nominal poses off the truth by ``NOMINAL_ERROR`` (seeded by ``seed``),
    the arm a :class:`FlangePoseArm` where ``flange_poses``; ``truth`` the
    ``truth.toml`` of the two poses, named as ``result.json`` ``"poses"``."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    setup, robot = world.setup, world.true_robot
    cam = setup.rig.cameras[0]
    if mount == "eye_to_hand":
        in_world, on_flange = eye_to_hand_poses(world)
        camera_pose, object_pose = _nominal(in_world, rng), _nominal(on_flange, rng)
        truth = {"target": pose_table(on_flange), f"camera_{cam.name}": pose_table(in_world)}
        mounting = {"cameras_on": "world", "object_on": "flange"}
    else:
        on_flange, in_world = robot.mount @ cam.pose, world.object_pose(0.0)
        camera_pose, object_pose = _nominal(on_flange, rng), _nominal(in_world, rng)
        truth = {"mount": pose_table(on_flange), "target": pose_table(in_world)}
        mounting = {"cameras_on": "flange", "object_on": "world"}
        if not flange_poses:        # the camera's nominal pose is in the rig frame
            camera_pose = invert(setup.robot.mount) @ camera_pose
    arm = FlangePoseArm(np.eye(4)) if flange_poses else setup.robot
    rig = CameraRig((dataclasses.replace(cam, pose=camera_pose),), setup.rig.image_sigma)
    return Setup(arm, rig, setup.object_points, "static", 0, setup.sample_interval,
                 board=setup.board, object_pose=object_pose, **mounting), truth


def _facing(board: Board, T_cam_board, max_tilt: float) -> bool:
    """Whether the board's printed face at pose ``T_cam_board`` turns
    towards the camera by less than ``max_tilt`` (rad) from the line of sight."""
    face = 1.0 if board.kind == "aprilgrid" else -1.0   # the printed face's normal along z
    T = np.asarray(T_cam_board, float)
    return bool(-face * T[:3, 2] @ (T[:3, 3] / np.linalg.norm(T[:3, 3])) >= np.cos(max_tilt))


@dataclass(frozen=True, eq=False)
class BoardFrames:
    """What :func:`write_board_frames` or :func:`write_eye_to_hand_frames`
    wrote: frame times (N,), joint angles (N, n), the exact corner pixels
    (N, C, P, 2), which were visible (N, C, P; :func:`visible_board_corners`)
    and the true flange poses (N, 4, 4: frame {n} in the base frame)."""

    t: np.ndarray
    q: np.ndarray
    exact: np.ndarray
    visible: np.ndarray
    flange: np.ndarray


def write_board_frames(world: World, frames: Path, samples: int, blur: float = 0.8,
                       noise: float = 3.0, seed: int = 0, max_tilt: float = np.radians(50),
                       images: bool = True) -> BoardFrames:
    """Render ``samples`` frames of ``world``'s board (:func:`board_world`:
    fixed in the world, the cameras on the flange) into the FRAMES folder
    ``frames`` (joint angles at the frame times), with Gaussian ``blur``
    (pixels) and sensor ``noise`` (grey levels), the schedule and the noise
    seeded by ``seed``; ``images`` False writes the CSVs only."""
    setup, s = world.setup, world.scenario
    cams = setup.rig.cameras
    schedule, rng = (np.random.default_rng(q) for q in np.random.SeedSequence(seed).spawn(2))
    half = 0.5 * s.image_width * (1 - s.image_margin)
    # the schedule aims the first and the last camera (the stereo rig's
    # poses; one camera's twice, a thousandth apart: a rig has a baseline)
    last = cams[-1].pose @ transform([1e-3 if len(cams) == 1 else 0.0, 0.0, 0.0])
    rig = StereoRig(s.focal_length, cams[0].pose, last, s.image_sigma)
    qs, poses = [], []
    for k in range(samples):
        pose = world.object_pose(k * s.sample_interval)
        points = setup.object_points @ pose[:3, :3].T + pose[:3, 3]
        while True:
            q = aim(world.true_robot, rig, points, schedule, depth_min=s.depth_min,
                    depth_max=s.depth_max, half_width=half, joint_range=s.joint_range)
            seen = [invert(cam.pose) @ invert(world.true_robot.fk(q)) @ pose for cam in cams]
            if all(_facing(setup.board, T, max_tilt) for T in seen):
                break
        qs.append(q)
        poses.append(seen)
    return _written(world, frames, np.array(qs), poses, (blur, noise, rng), images)


def eye_to_hand_poses(world: World, distance: float = 150.0) -> tuple[np.ndarray, np.ndarray]:
    """Eye-to-hand placements for ``world``'s board and first camera:
    ``(T_base_cam, T_flange_board)``. The board sits on the flange (frame
    {n}) at the rig frame's origin, its printed face along the rig's z;
    the camera is fixed ``distance`` in front of that face with the arm at
    zero, looking at the board's centre."""
    robot, board = world.true_robot, world.setup.board
    flip = np.eye(4) if board.kind == "aprilgrid" else transform(quaternion=[1.0, 0, 0, 0])
    centre = transform(-board.points().mean(axis=0))
    on_flange = robot.mount @ flip @ centre
    face = robot.fk(np.zeros(robot.n)) @ flip
    sign = 1.0 if board.kind == "aprilgrid" else -1.0  # the printed face's normal along z
    look = np.eye(4)
    look[:3, :3] = face[:3, :3] @ np.diag([1.0, -1.0, -1.0]) if sign > 0 else face[:3, :3]
    look[:3, 3] = face[:3, 3] + sign * distance * face[:3, 2]
    return look, on_flange


def write_eye_to_hand_frames(world: World, frames: Path, samples: int, blur: float = 0.8,
                             noise: float = 3.0, seed: int = 0,
                             max_tilt: float = np.radians(50),
                             images: bool = True) -> BoardFrames:
    """Eye-to-hand frames: ``world``'s first camera fixed in the world and
    its board on the flange (:func:`eye_to_hand_poses`), each frame's
    joints normally distributed by ``EYE_TO_HAND_STEP`` rad around zero and kept when
    the whole board is inside the image and its face within ``max_tilt``;
    written as :func:`write_board_frames` writes them."""
    T_base_cam, on_flange = eye_to_hand_poses(world)
    robot, board = world.true_robot, world.setup.board
    cam = world.setup.rig.cameras[0]
    schedule, rng = (np.random.default_rng(q) for q in np.random.SeedSequence(seed).spawn(2))
    qs, poses, flange = [], [], invert(robot.mount)
    while len(qs) < samples:
        q = schedule.normal(0.0, EYE_TO_HAND_STEP, robot.n)
        T = invert(T_base_cam) @ robot.fk(q) @ flange @ on_flange
        outline = cam.project(board.outline() @ T[:3, :3].T + T[:3, 3])[0]
        inside = np.all((outline >= 0) & (outline <= [cam.width - 1, cam.height - 1]))
        if inside and _facing(board, T, max_tilt) and visible_board_corners(cam, board, T).all():
            qs.append(q)
            poses.append([T])
    one = dataclasses.replace(world, setup=dataclasses.replace(
        world.setup, rig=CameraRig((cam,), world.setup.rig.image_sigma)))
    return _written(one, frames, np.array(qs), poses, (blur, noise, rng), images)


def write_flange_poses(frames: Path, written: BoardFrames) -> None:
    """Give the FRAMES folder ``frames`` the true flange poses of
    ``written`` (``flange_poses.csv``) in place of its joints (``joints.csv``
    removed): the frames of a hand-eye calibration, the arm exact."""
    rows = [pose_table(T) for T in written.flange]
    (Path(frames) / "flange_poses.csv").write_text("t,x,y,z,qx,qy,qz,qw\n" + "".join(
        ",".join(map(repr, [float(tk), *r["translation"], *r["quaternion"]])) + "\n"
        for tk, r in zip(written.t, rows)))
    (Path(frames) / "joints.csv").unlink()


def _written(world: World, frames: Path, q, poses, render, images: bool) -> BoardFrames:
    """Write the FRAMES folder ``frames`` of joints ``q`` (N, n) with the
    board at ``poses`` (N, C: T_cam_board) in each camera, rendered with
    ``render`` = (blur, noise, rng) where ``images``."""
    setup, frames = world.setup, Path(frames)
    cams = setup.rig.cameras
    blur, noise, rng = render
    renderers = [BoardRenderer(cam) for cam in cams] if images else []
    t = setup.sample_interval * np.arange(len(q))
    exact = np.empty((len(q), len(cams), setup.object_points.shape[0], 2))
    visible = np.empty(exact.shape[:-1], dtype=bool)
    for c, cam in enumerate(cams):
        (frames / cam.name).mkdir(parents=True, exist_ok=True)
        for k in range(len(q)):
            T = poses[k][c]
            if images:
                cv2.imwrite(str(frames / cam.name / f"{k:05d}.png"), renderers[c].render_board(
                    setup.board, T, blur=blur, noise=noise, rng=rng))
            exact[k, c] = cam.project(setup.object_points @ T[:3, :3].T + T[:3, 3])[0]
            visible[k, c] = visible_board_corners(cam, setup.board, T)
    (frames / "frames.csv").write_text("frame,t\n" + "".join(
        f"{k:05d},{float(tk)!r}\n" for k, tk in enumerate(t)))
    names = ",".join(f"q{i + 1}" for i in range(setup.robot.n))
    (frames / "joints.csv").write_text(f"t,{names}\n" + "".join(
        ",".join(map(repr, [float(tk), *qk.tolist()])) + "\n" for tk, qk in zip(t, q)))
    robot = world.true_robot
    flange = robot.fk(np.asarray(q)) @ invert(robot.mount)
    return BoardFrames(t, np.asarray(q), exact, visible, flange)
