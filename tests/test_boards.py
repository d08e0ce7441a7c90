"""Printed boards as the target (docs/formats.md "Boards"): their object
points in the documented order and frame, their corners found in rendered
images against the exact projections, and the bad inputs (a board its
dictionary cannot hold, an image without the board, too few corners, an
image of another size) each a one-line message or a counted skip."""

import json

import cv2
import numpy as np
import pytest
from clirun import run_cli
from scipy.spatial.transform import Rotation
from test_pixels import camera_setup

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.io.boards import (
    MIN_CORNERS,
    BoardDetector,
    _spline_coefficients,
    refine_saddles,
    spline_window,
)
from onlinecal.io.logs import dumps_toml, read_log
from onlinecal.io.track import track
from onlinecal.model.boards import Board
from onlinecal.numerics.rotations import transform
from onlinecal_sim.boards import (
    BOARDS,
    BoardRenderer,
    board_world,
    corner_image,
    write_board_frames,
    write_eye_to_hand_frames,
)

#: the acceptance's corner accuracy of a ChArUco board and a checkerboard
#: at blur 0.8 px and noise 3 grey levels (RMS per coordinate, pixels)
CORNER_RMS = 0.1
#: a detector's mean error per coordinate allowed: a pixel-centre
#: convention off by half a pixel, or a refinement pulling corners a tenth
#: of a pixel aside, is far beyond it; the mean of ~500 coordinates of
#: 0.05 px noise has a standard error of 0.002 px
BIAS = 0.02


def board_setup(board: dict) -> oc.Setup:
    data = camera_setup(object=board)
    data["camera"] = data["camera"][:1]
    return oc.Setup.from_dict(data)


def test_charuco_points_are_opencvs_chessboard_corners():
    b = Board.charuco((5, 7), 0.034, 0.028, "DICT_6X6_250")
    ref = cv2.aruco.CharucoBoard((5, 7), 0.034, 0.028,
                                 cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250))
    np.testing.assert_allclose(b.points(), ref.getChessboardCorners(), atol=1e-9)
    assert b.points().shape == (24, 3) and b.tags == 17


def test_checkerboard_points_are_row_major_from_the_first_inner_corner():
    p = Board.checkerboard((9, 6), 0.025).points()
    assert p.shape == (54, 3)
    np.testing.assert_allclose(p[0], 0.0)
    np.testing.assert_allclose(p[1], [0.025, 0, 0])
    np.testing.assert_allclose(p[9], [0, 0.025, 0])
    np.testing.assert_allclose(p[53], [8 * 0.025, 5 * 0.025, 0])


def test_aprilgrid_points_are_four_per_tag_in_opencv_corner_order():
    b = Board.aprilgrid(6, 6, 0.088, 0.3)
    p = b.points()
    assert p.shape == (144, 3)
    s, pitch = 0.088, 0.088 * 1.3
    # tag 0: origin at its bottom-left corner (corner 3), y up: top-left is (0, s)
    np.testing.assert_allclose(p[:4], [[0, s, 0], [s, s, 0], [s, 0, 0], [0, 0, 0]], atol=1e-12)
    # tag 7: column 1, row 1
    np.testing.assert_allclose(p[4 * 7 + 3], [pitch, pitch, 0], atol=1e-12)


@pytest.mark.parametrize("table, key", [
    ({"board": "charuco", "squares": [20, 20], "square": 1.0, "marker": 0.7,
      "dictionary": "DICT_4X4_50"}, "200 markers but DICT_4X4_50 has 50"),
    ({"board": "aprilgrid", "tag_cols": 30, "tag_rows": 30, "tag_size": 1.0,
      "tag_spacing": 0.3}, "900 markers but DICT_APRILTAG_36h11 has 587"),
    ({"board": "charuco", "squares": [5, 7], "square": 1.0, "marker": 1.2,
      "dictionary": "DICT_6X6_250"}, "object.marker"),
    ({"board": "checkerboard", "inner_corners": [8, 6], "square": 1.0}, "turned by 180"),
    ({"board": "checkerboard", "inner_corners": [9], "square": 1.0}, "inner_corners"),
    ({"board": "hexagons"}, "board"),
    ({"board": "checkerboard", "inner_corners": [9, 6], "square": 1.0,
      "marker": [{"id": 0, "size": 1.0}]}, r"give either points or dictionary with "
                                             r"\[\[object.marker\]\] tables, or a board"),
])
def test_a_bad_board_is_a_one_line_error(table, key):
    with pytest.raises(oc.SetupError, match=key) as e:
        board_setup(table)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["charuco", "checkerboard", "aprilgrid"])
def test_setup_writes_the_board_back(kind):
    world = board_world(BOARDS[kind])
    again = oc.Setup.from_dict(world.setup.to_dict())
    assert again.board.table() == BOARDS[kind].table() and again.markers is None
    np.testing.assert_allclose(again.object_points, BOARDS[kind].points())


@pytest.fixture(scope="module", params=["charuco", "checkerboard", "aprilgrid"])
def rendered(request, tmp_path_factory):
    """Four frames of each board (seed 3, blur 0.8 px, noise 3 grey levels),
    tracked through the CLI."""
    root = tmp_path_factory.mktemp(request.param)
    world = board_world(BOARDS[request.param])
    frames = write_board_frames(world, root / "frames", 4, seed=3)
    (root / "setup.toml").write_text(dumps_toml(world.setup.to_dict()))
    assert main(["track", str(root / "frames"), "--setup", str(root / "setup.toml"),
                 "--out", str(root / "log")]) == 0
    return request.param, frames, read_log(root / "log")


def test_board_corners_are_found_and_accurate(rendered):
    kind, frames, log = rendered
    pixels = log.pixels
    found = np.isfinite(pixels[..., 0])
    assert (found & frames.visible).sum() >= 0.97 * frames.visible.sum()
    err = (pixels - frames.exact)[found]
    assert np.all(np.abs(err.mean(axis=0)) < BIAS)
    if kind != "aprilgrid":
        assert np.sqrt(np.mean(err ** 2)) <= CORNER_RMS
    scale = log.pixel_scale[found]
    assert np.all(np.isfinite(scale) & (scale > 0))


def test_the_spline_samples_pass_through_the_pixels():
    image = np.random.default_rng(0).integers(0, 256, (40, 50)).astype(np.uint8)
    centres = np.array([[25.0, 20.0], [30.0, 18.0]])
    coefficients, origins = _spline_coefficients(image, centres, 10)
    # an interpolating spline: at the pixels, their values (the prefilter's
    # truncation leaves under 1e-4 of the 255 grey levels' range)
    got = spline_window(coefficients, centres - origins, 6)
    assert np.max(np.abs(got[0] - image[14:27, 19:32])) < 0.03
    assert np.max(np.abs(got[1] - image[12:25, 24:37])) < 0.03


@pytest.mark.parametrize("turn", [0.0, 0.3])
def test_the_saddle_fit_does_not_lock_to_the_pixels(turn):
    """Corners at 8 x 8 places within a pixel, exactly integrated and not
    rounded: bilinear samples of the image moved the fit by up to 0.004
    (turn 0) and 0.007 px (turn 0.3 rad) with the corner's place in its
    pixel, 0.003-0.004 px RMS; the spline's samples leave a tenth of that."""
    errors = []
    for fx in np.arange(8) / 8:
        for fy in np.arange(8) / 8:
            c = np.array([32.0 + fx, 32.0 + fy])
            image = corner_image(c, turn, rounded=False)
            errors.append(refine_saddles(image, (c + 0.2)[None], np.array([5]))[0] - c)
    assert np.sqrt(np.mean(np.square(errors))) < 4e-4


def plain_board_image(kind, turn: float = 0.0, blur: float = 0.8):
    """One image of a board 170 units before the camera of ``board_world``,
    turned by ``turn`` about the board's normal, and its exact corners."""
    world = board_world(BOARDS[kind])
    cam = world.setup.rig.cameras[0]
    board = BOARDS[kind]
    flip = [1.0, 0, 0, 0] if kind == "aprilgrid" else [0, 0, 0, 1.0]   # printed face to it
    R = Rotation.from_rotvec([0.2, -0.15, turn]) * Rotation.from_quat(flip)
    centre = R.apply(board.points().mean(axis=0))
    T = transform(np.array([0.0, 0.0, 170.0]) - centre, R.as_quat())
    image = BoardRenderer(cam).render_board(board, T, blur=blur, noise=3.0,
                                            rng=np.random.default_rng(5))
    exact = cam.project(board.points() @ T[:3, :3].T + T[:3, 3])[0]
    return world, cam, image, exact


@pytest.mark.parametrize("turn", [0.0, np.pi / 2, np.pi, 1.5 * np.pi])
def test_checkerboard_corners_keep_the_board_order_however_it_is_turned(turn):
    world, cam, image, exact = plain_board_image("checkerboard", turn)
    out = BoardDetector(world.setup, cam)(image)
    assert np.all(np.isfinite(out[:, 0]))
    assert np.max(np.abs(out[:, :2] - exact)) < 0.5


def test_an_image_without_the_board_is_skipped_and_counted():
    world, cam, image, _ = plain_board_image("charuco")
    detector = BoardDetector(world.setup, cam)
    out = detector(np.full_like(image, 255))
    assert np.all(np.isnan(out)) and detector.skipped == {"board not found": 1}


@pytest.mark.parametrize("kind", ["charuco", "aprilgrid"])
def test_a_board_seen_in_part_gives_its_corners_and_too_small_a_part_none(kind):
    world, cam, image, exact = plain_board_image(kind)
    detector = BoardDetector(world.setup, cam)
    full = detector(image)
    # the left part of the board (up to its middle column) left in the image
    part = image.copy()
    middle = np.median(exact[:, 0])
    part[:, int(middle):] = 255
    half = detector(part)
    seen = np.isfinite(half[:, 0])
    assert 0 < seen.sum() < np.isfinite(full[:, 0]).sum()
    assert np.all(exact[seen, 0] < middle) and np.max(np.abs(half[seen, :2] - exact[seen])) < 0.5
    # a sliver with a marker or two: fewer than MIN_CORNERS corners, dropped and counted
    sliver = image.copy()
    order = np.sort(exact[:, 0])
    sliver[:, int(order[MIN_CORNERS - 2] + 3):] = 255
    out = detector(sliver)
    assert np.all(np.isnan(out))
    assert sum(detector.skipped.values()) == 1


def test_an_image_of_another_size_is_a_one_line_error(tmp_path):
    world, cam, image, _ = plain_board_image("charuco")
    frames = tmp_path / "frames"
    (frames / cam.name).mkdir(parents=True)
    cv2.imwrite(str(frames / cam.name / "00000.png"), cv2.resize(image, (800, 600)))
    (frames / "frames.csv").write_text("frame,t\n00000,0.0\n")
    n = world.setup.robot.n
    (frames / "joints.csv").write_text("t," + ",".join(f"q{i + 1}" for i in range(n)) + "\n"
                                       + "0.0," + ",".join(["0.0"] * n) + "\n"
                                       + "1.0," + ",".join(["0.0"] * n) + "\n")
    with pytest.raises(oc.LogError, match=r"image is 800x600, camera 'left' is 640x480") as e:
        track(frames, world.setup, tmp_path / "log")
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("kind", ["charuco", "aprilgrid"])
def test_eye_to_hand_frames_show_the_board_on_the_flange(tmp_path, kind):
    """Also the AprilGrid seen face-on, whose tag detector's corners are
    most of a cell off (io/boards.py GRID_WINDOW)."""
    world = board_world(BOARDS[kind])
    frames = write_eye_to_hand_frames(world, tmp_path, 4, seed=1)
    cam = world.setup.rig.cameras[0]
    detector = BoardDetector(world.setup, cam)
    out = np.array([detector(cv2.imread(str(tmp_path / cam.name / f"{k:05d}.png"),
                                        cv2.IMREAD_GRAYSCALE)) for k in range(4)])
    found = np.isfinite(out[..., 0])
    assert found.sum() >= 0.97 * frames.visible.sum() and frames.visible.all()
    err = out[found, :2] - frames.exact[:, 0][found]
    assert np.sqrt(np.mean(err ** 2)) <= CORNER_RMS


def test_simulate_writes_a_board_log_that_calibrates(tmp_path):
    r = run_cli("simulate", "--board", "checkerboard", "--samples", "30", "--out", "log",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert read_log(tmp_path / "log").setup.board.table() == BOARDS["checkerboard"].table()
    r = run_cli("calibrate", "log", "--out", "result.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "result.json").read_text())
    assert sum(p["identifiable"] for p in result["parameters"].values()) >= 8
    r = run_cli("simulate", "--board", "charuco", "--mount", "eye_to_hand", "--samples", "30",
                "--out", "e2h", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert read_log(tmp_path / "e2h").setup.sensor == "world"      # a fixed camera's pose log
