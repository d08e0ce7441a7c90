"""Rendered frames of the paper scenario as a user's cameras give them:
640x480 pixel cameras with lens distortion, a cube of AprilTag 36h11
markers on the object, blur and sensor noise (:mod:`.render`, or the
independent :mod:`.render_independent`), written as a FRAMES folder
(``frames.csv``, ``joints.csv``, ``<camera>/<frame>.png``) for
``onlinecal track``.

The cameras sit at the stereo rig's poses with its field of view across
their width; the joint schedule keeps the object within the height
(``image_margin``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np

from onlinecal.model.boards import Board
from onlinecal.model.cameras import Camera, CameraRig
from onlinecal.model.config import Scenario
from onlinecal.model.markers import CORNERS
from onlinecal.numerics.rotations import invert

from .recording import cube_markers
from .render import MarkerRenderer
from .render_independent import IndependentRenderer
from .scenario import World, build_world
from .stream import stream

__all__ = ["RADTAN", "RENDERERS", "image_world", "visible_corners", "write_frames"]

#: a wide-angle lens's radial-tangential distortion (k1 k2 p1 p2 k3)
RADTAN = (-0.25, 0.08, 1e-3, -5e-4, 0.0)

#: the renderers, by name: a class made with a camera, whose ``render(markers,
#: T_cam_obj, blur=, noise=, rng=)`` gives an 8-bit image
RENDERERS = {"ours": MarkerRenderer, "independent": IndependentRenderer}


def image_world(cameras: int = 2, width: int = 640, height: int = 480,
                distortion: str = "radtan", coefficients=RADTAN, cube: float = 24.0,
                pixel_sigma: float | None = 0.3, board: Board | None = None,
                **changes) -> World:
    """The scenario (with ``changes``) seen by ``cameras`` pixel cameras of
    ``width`` x ``height`` with ``distortion``, the object a cube of side
    ``cube`` with a 36h11 marker on each face, or ``board`` (its corners
    the object points); ``pixel_sigma`` the setup's stated corner noise
    (None: "auto")."""
    markers = cube_markers(cube, "DICT_APRILTAG_36h11") if board is None else None
    points = board.points() if markers is None else markers.points()
    scenario = dataclasses.replace(
        Scenario(), pixel_cameras=cameras, pixels=width,
        image_margin=1 - 0.9 * height / width,
        object_points=tuple(map(tuple, points.tolist())), **changes)
    world = build_world(scenario)
    f = width * scenario.focal_length / scenario.image_width
    rig = CameraRig(tuple(Camera(c.name, width, height, f, f, 0.5 * (width - 1),
                                 0.5 * (height - 1), distortion, coefficients, c.pose)
                          for c in world.setup.rig.cameras), pixel_sigma)
    return dataclasses.replace(world, setup=dataclasses.replace(world.setup, rig=rig,
                                                                markers=markers, board=board))


def visible_corners(camera: Camera, markers, T_cam_obj) -> np.ndarray:
    """(P,) the corners of markers facing the camera with all four corners
    inside its image (``[0, width - 1] x [0, height - 1]``)."""
    out = []
    for side, T in zip(markers.sizes, markers.poses):
        M = T_cam_obj @ T
        uv = camera.project((CORNERS * side) @ M[:3, :3].T + M[:3, 3])[0]
        inside = np.all((uv >= 0) & (uv <= [camera.width - 1, camera.height - 1]))
        out.append(bool(M[:3, 2] @ M[:3, 3] < 0 and inside))
    return np.repeat(out, 4)


def write_frames(world: World, frames: Path, samples: int, blur: float = 0.8,
                 noise: float = 3.0, seed: int = 0,
                 renderer: str = "ours") -> tuple[np.ndarray, np.ndarray]:
    """Render ``samples`` frames of ``world`` into the FRAMES folder
    ``frames`` (joint angles at the frame times) by ``renderer`` (a key of
    ``RENDERERS``), with ``blur`` (pixels) and sensor ``noise`` (grey
    levels, seeded by ``seed``) as that renderer takes them.
    Returns the exact corner pixels (N, C, P, 2) and which were visible
    (N, C, P; :func:`visible_corners`)."""
    setup = world.setup
    frames = Path(frames)
    cams = setup.rig.cameras
    renderers = [RENDERERS[renderer](cam) for cam in cams]
    for cam in cams:
        (frames / cam.name).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    rows, joints, exact, visible = [], [], [], []
    for k, s in enumerate(stream(world, samples=samples, noise=False)):
        to_base = invert(world.true_robot.fk(s.q)) @ world.object_pose(s.t)
        seen = []
        for cam, renderer in zip(cams, renderers):
            T = invert(cam.pose) @ to_base
            cv2.imwrite(str(frames / cam.name / f"{k:05d}.png"),
                        renderer.render(setup.markers, T, blur=blur, noise=noise, rng=rng))
            seen.append(visible_corners(cam, setup.markers, T))
        exact.append(s.pixels)
        visible.append(seen)
        rows.append(f"{k:05d},{s.t!r}\n")
        joints.append(",".join(map(repr, [s.t, *s.q.tolist()])) + "\n")
    (frames / "frames.csv").write_text("frame,t\n" + "".join(rows))
    names = ",".join(f"q{i + 1}" for i in range(setup.robot.n))
    (frames / "joints.csv").write_text(f"t,{names}\n" + "".join(joints))
    return np.array(exact), np.array(visible)
