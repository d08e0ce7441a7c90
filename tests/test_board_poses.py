"""A board seen by one camera as a pose device: the maximum-likelihood
board pose and its covariance (onlinecal.model.board_pose), eye-to-hand
and flange-pose logs from ``simulate`` through ``track`` and
``calibrate``, and their bad input (docs/formats.md "Boards, fixed
cameras, flange poses")."""

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from onlinecal.errors import LogError, SetupError
from onlinecal.io.logs import read_log, read_truth
from onlinecal.io.pose_log import read_flange_poses, write_pose_log
from onlinecal.model.board_pose import GATE, board_pose
from onlinecal.model.boards import Board
from onlinecal.model.cameras import Camera
from onlinecal.model.flange_poses import FlangePoseArm
from onlinecal.model.setup import setup_from_dict
from onlinecal.numerics.rotations import log_so3, transform
from onlinecal_sim.boards import (
    BOARDS,
    board_world,
    mounted_setup,
    write_board_frames,
    write_eye_to_hand_frames,
)
from tests.clirun import run_cli

#: a reported pose within this many of its 1-sigmas per entry: each entry
#: N(0, 1) if the 1-sigmas are honest, so P(|z| > 3) = 0.27% per entry and
#: at most 12 x 0.27% = 3.2% for any of a log's 12 (union bound)
SIGMAS = 3.0


def _camera():
    return Camera("c", 640, 480, 600.0, 600.0, 320.0, 240.0, "radtan",
                  [-0.25, 0.08, 0.001, -0.0005, 0.0], np.eye(4))


def test_board_pose_covariance_is_honest():
    """Monte Carlo of the ML pose under Gaussian corner noise: the NEES of
    M trials, each chi-square(6) if the covariance is right, has a mean
    whose 99% band is chi2(6 M) quantiles / M."""
    cam, board = _camera(), BOARDS["charuco"]
    P = board.points()
    q = np.array([0.2, 0.1, 0.05, 0.97])
    T = transform([-30.0, -20.0, 150.0], q / np.linalg.norm(q))
    exact = cam.project(P @ T[:3, :3].T + T[:3, 3])[0]
    rng = np.random.default_rng(3)
    sigma = 0.3 * rng.uniform(0.5, 2.0, len(P))          # per-corner noise, as pixel_scale
    M, nees = 400, []
    for _ in range(M):
        fit = board_pose(cam, P, exact + sigma[:, None] * rng.standard_normal(exact.shape),
                         sigma)
        e = np.r_[log_so3(fit.pose[:3, :3] @ T[:3, :3].T), fit.pose[:3, 3] - T[:3, 3]]
        nees.append(e @ np.linalg.solve(fit.cov, e))
    lo, hi = chi2.ppf([0.005, 0.995], 6 * M) / M
    assert lo <= np.mean(nees) <= hi


def test_the_corner_gate_drops_a_blunder_and_keeps_the_pose():
    """One corner 30 sigma off: without the gate it pulls the pose; with it,
    it alone is dropped and the pose error's NEES is within chi2(6) at
    0.999 (the other corners' noise alone)."""
    cam, board = _camera(), BOARDS["charuco"]
    P = board.points()
    T = transform([10.0, -5.0, 140.0], [0.0, 0.0, 0.0, 1.0]) @ transform(
        quaternion=[1.0, 0.0, 0.0, 0.0])
    exact = cam.project(P @ T[:3, :3].T + T[:3, 3])[0]
    uv = exact + 0.3 * np.random.default_rng(5).standard_normal(exact.shape)
    uv[7] += [9.0, 0.0]

    def nees(fit):
        e = np.r_[log_so3(fit.pose[:3, :3] @ T[:3, :3].T), fit.pose[:3, 3] - T[:3, 3]]
        return e @ np.linalg.solve(fit.cov, e)

    gated, plain = board_pose(cam, P, uv, 0.3, GATE), board_pose(cam, P, uv, 0.3)
    assert gated.dropped == 1 and gated.dof == plain.dof - 2
    assert nees(gated) <= chi2.ppf(0.999, 6) < nees(plain)


def test_board_pose_needs_four_corners_in_front():
    cam, P = _camera(), Board.checkerboard((9, 6), 8.0).points()
    uv = np.full((len(P), 2), np.nan)
    assert board_pose(cam, P, uv, 0.3) is None


def _normalised_errors(pose: dict, truth: dict) -> np.ndarray:
    """The 6 errors of a ``"poses"`` entry against truth over its 1-sigmas
    (right-hand rotation vector, then translation)."""
    rot = (Rotation.from_quat(truth["quaternion"]).inv()
           * Rotation.from_quat(pose["quaternion"])).as_rotvec()
    return np.r_[rot, np.subtract(pose["translation"], truth["translation"])] / pose["std"]


def test_eye_to_hand_images_track_and_calibrate(tmp_path):
    r = run_cli("simulate", "--board", "charuco", "--mount", "eye_to_hand", "--images",
                "--samples", "30", "--out", "D", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli("track", "D/frames", "--setup", "D/setup.toml", "--out", "L", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "board posed in 30 frames" in r.stdout
    assert read_log(tmp_path / "L").setup.camera == "left"
    r = run_cli("calibrate", "L", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    truth = read_truth(tmp_path / "D")
    assert set(result["poses"]) == {"target", "camera_left"}
    # the renders' corners are good to 0.1 px (docs/accuracy.md "Boards, eye-in-hand")
    assert 0 < result["noise"]["pixel_sigma"] < 0.1
    for name, pose in result["poses"].items():
        assert np.abs(_normalised_errors(pose, truth[name])).max() <= SIGMAS, name


@pytest.mark.parametrize("mount, names", [("eye_in_hand", {"mount", "target"}),
                                          ("eye_to_hand", {"target", "camera_left"})])
def test_flange_pose_logs_give_the_hand_eye_poses(tmp_path, mount, names):
    r = run_cli("simulate", "--board", "charuco", "--mount", mount, "--flange-poses",
                "--samples", "40", "--out", "F", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "F" / "samples.npz") as z:
        assert "q" not in z.files and z["flange_pose"].shape == (40, 4, 4)
    r = run_cli("calibrate", "F", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    assert all(n.startswith(("mount_", "world_")) for n in result["parameters"])
    truth = read_truth(tmp_path / "F")
    assert set(result["poses"]) == names
    for name, pose in result["poses"].items():
        assert np.abs(_normalised_errors(pose, truth[name])).max() <= SIGMAS, name
    assert 0.7 <= result["consistency"]["nis_mean"] <= 1.3     # the PnP covariances honest


def test_a_flange_pose_that_is_not_rigid_is_a_one_line_error(tmp_path):
    r = run_cli("simulate", "--board", "checkerboard", "--flange-poses", "--samples", "10",
                "--out", "F", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    path = tmp_path / "F" / "samples.npz"
    with np.load(path) as z:
        arrays = dict(z)
    arrays["flange_pose"][3, :3, :3] *= 1.01
    np.savez(path, **arrays)
    with pytest.raises(LogError, match=r"flange_pose': frame 3 is not a rigid transform"):
        read_log(tmp_path / "F")
    r = run_cli("calibrate", "F", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 2 and "frame 3 is not a rigid" in r.stderr
    assert "Traceback" not in r.stderr


def _mounted_setup(cameras_on="world", object_on="flange", cameras=1) -> dict:
    board = BOARDS["checkerboard"]
    cam = {"name": "c", "width": 640, "height": 480, "fx": 600.0, "fy": 600.0, "cx": 320.0,
           "cy": 240.0, "translation": [0.0, 0.0, 0.0], "quaternion": [0.0, 0.0, 0.0, 1.0]}
    return {"cameras": {"pixel_sigma": 0.3, "on": cameras_on},
            "camera": [dict(cam, name=f"c{i}") for i in range(cameras)],
            "object": {**board.table(), "on": object_on,
                       "pose": {"translation": [1.0, 2.0, 3.0],
                                "quaternion": [0.0, 0.0, 0.0, 1.0]}}}


def test_mounted_setups_read_and_write_their_keys():
    s = setup_from_dict(_mounted_setup())
    assert (s.cameras_on, s.object_on, s.mounted) == ("world", "flange", True)
    assert s.object_pose[:3, 3].tolist() == [1.0, 2.0, 3.0]
    again = setup_from_dict(s.to_dict())
    assert (again.cameras_on, again.object_on) == ("world", "flange")
    assert "robot" not in s.to_dict()             # the frames give the flange poses


@pytest.mark.parametrize("changes, message", [
    ({"cameras_on": "wall"}, r"cameras\] on: 'wall' is not one of"),
    ({"object_on": "table"}, r"object\] on: 'table' is not one of"),
    ({"object_on": "world"}, r"leaves nothing moving .* use object.on = \"flange\""),
    ({"cameras_on": "flange"}, r"leaves nothing moving"),
    ({"cameras": 2}, r"one pixel camera"),
])
def test_a_bad_mounting_is_a_one_line_error(changes, message):
    with pytest.raises(SetupError, match=message) as e:
        setup_from_dict(_mounted_setup(**changes))
    assert "\n" not in str(e.value)


def test_a_mounted_camera_setup_is_not_calibrated_from_pixels():
    from onlinecal.calibrator import Calibrator
    with pytest.raises(SetupError, match=r"object.on = 'flange': .* onlinecal track") as e:
        Calibrator(setup_from_dict(_mounted_setup()))
    assert "\n" not in str(e.value)


def _pose_log(tmp_path, mount: str, flange_poses: bool, samples: int = 40, seed: int = 2):
    """A pose log of the exact corners with the setup's noise (no images),
    the arm without link errors; its truth."""
    world = board_world(BOARDS["charuco"], seed=seed, exact_arm=True)
    write = write_eye_to_hand_frames if mount == "eye_to_hand" else write_board_frames
    f = write(world, tmp_path / "frames", samples, seed=seed, images=False)
    setup, truth = mounted_setup(world, mount, flange_poses, seed)
    noise = setup.rig.image_sigma * np.random.default_rng(seed).standard_normal(f.exact.shape)
    write_pose_log(tmp_path / "log", setup, f.t, f.flange if flange_poses else f.q,
                   f.exact + noise)
    return truth


def test_eye_in_hand_with_joints_gives_the_mount_and_the_board(tmp_path):
    truth = _pose_log(tmp_path, "eye_in_hand", flange_poses=False)
    r = run_cli("calibrate", "log", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    assert any(n.startswith("theta") for n in result["parameters"])     # with the link errors
    for name, pose in result["poses"].items():
        assert np.abs(_normalised_errors(pose, truth[name])).max() <= SIGMAS, name


def test_a_flange_pose_calibrator_checkpoints_and_continues_bit_identically(tmp_path):
    from onlinecal.calibrator import Calibrator
    _pose_log(tmp_path, "eye_to_hand", flange_poses=True, samples=30)
    log = read_log(tmp_path / "log")
    frames = list(log.samples())
    whole, first = Calibrator(log.setup), Calibrator(log.setup)
    for s in frames:
        whole.step(s)
    for s in frames[:20]:
        first.step(s)
    again = Calibrator.restore(first.checkpoint(), log.setup)
    for s in frames[20:]:
        again.step(s)
    assert np.array_equal(again.filter.e, whole.filter.e)


def test_a_log_with_a_robot_and_flange_poses_takes_the_arm_as_exact(tmp_path):
    _pose_log(tmp_path, "eye_in_hand", flange_poses=True, samples=20)
    text = (tmp_path / "log" / "setup.toml").read_text()
    robot = ("[robot]\nalpha = [0.0, 1.5707963267948966]\na = [300.0, 300.0]\n"
             "theta_offset = [0.0, 0.0]\nd = [0.0, 0.0]\n\n")
    (tmp_path / "log" / "setup.toml").write_text(robot + text)
    log = read_log(tmp_path / "log")
    assert isinstance(log.setup.robot, FlangePoseArm) and log.q.shape == (20, 6)


def test_flange_poses_are_interpolated_at_the_frame_times(tmp_path):
    a, b = Rotation.from_rotvec([0.0, 0.0, 0.0]), Rotation.from_rotvec([0.0, 0.0, 0.4])
    rows = [[0.0, 0.0, 0.0, 0.0, *a.as_quat().tolist()],
            [2.0, 2.0, 4.0, 6.0, *b.as_quat().tolist()]]
    path = tmp_path / "flange_poses.csv"
    path.write_text("t,x,y,z,qx,qy,qz,qw\n" + "".join(",".join(map(repr, r)) + "\n"
                                                     for r in rows))
    T = read_flange_poses(path, [1.0, 3.0])
    assert np.allclose(T[0, :3, 3], [1.0, 2.0, 3.0])
    assert np.allclose(Rotation.from_matrix(T[0, :3, :3]).as_rotvec(), [0.0, 0.0, 0.2])
    assert np.isnan(T[1]).all()                                   # outside the file's span
    rows[1][5] = 0.9
    path.write_text("t,x,y,z,qx,qy,qz,qw\n" + "".join(",".join(map(repr, r)) + "\n"
                                                     for r in rows))
    with pytest.raises(LogError, match=r"line 3: qx qy qz qw is not a unit quaternion"):
        read_flange_poses(path, [1.0])


def test_a_nominal_pose_far_off_is_replaced_by_the_closed_form_solution(tmp_path):
    """The board's nominal pose on the flange 3 rad off (far beyond the
    estimator's 2-degree prior; from there its first fit does not
    converge): the pose log starts from the closed-form solution instead,
    and the poses come out as with a good nominal."""
    world = board_world(BOARDS["charuco"], seed=4, exact_arm=True)
    f = write_eye_to_hand_frames(world, tmp_path / "frames", 40, seed=4, images=False)
    setup, truth = mounted_setup(world, "eye_to_hand", True, 4)
    far = setup.object_pose @ transform(quaternion=Rotation.from_rotvec([3.0, 0.5, 0]).as_quat())
    setup = dataclasses.replace(setup, object_pose=far)
    noise = 0.3 * np.random.default_rng(4).standard_normal(f.exact.shape)
    log = write_pose_log(tmp_path / "log", setup, f.t, f.flange, f.exact + noise)
    assert list(log.replaced) == ["on_flange"] and log.replaced["on_flange"] > 2.5
    r = run_cli("calibrate", "log", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    for name, pose in result["poses"].items():
        assert np.abs(_normalised_errors(pose, truth[name])).max() <= SIGMAS, name
