"""Hand-eye calibration from flange poses: onlinecal against OpenCV's
hand-eye methods on the same frames, with known truth.

    python -m benchmarks.hand_eye [--seeds 20] [--frames 40] [--sigma 0.3]
                                  [--board charuco] [--mount eye_in_hand,eye_to_hand]

Each seed simulates a printed board (``onlinecal_sim.boards``) seen by one
640x480 radtan camera, the camera on the paper arm's flange and the board
fixed on a table (eye-in-hand), or the camera fixed and the board on the
flange (eye-to-hand), ``--frames`` frames with the true flange poses and
the board's exact corners plus Gaussian noise of ``--sigma`` px. Every
method sees the same board poses: the maximum-likelihood pose of each
frame's corners (``onlinecal.model.board_pose``). onlinecal runs its
calibrator over the pose log (``onlinecal.io.pose_log``: the poses with
their corner-noise covariances, the arm exact); OpenCV's
``calibrateHandEye`` (Tsai, Park, Horaud, Andreff, Daniilidis; eye-to-hand
with the inverted flange poses, as its documentation says, giving the
camera's pose in the base frame) and ``calibrateRobotWorldHandEye`` (Shah,
Li; both poses) take the poses alone. Prints, per mounting, each method's
median over the seeds of the rotation error (mrad, the angle of
``R_est^T R_true``) and the translation error (length unit) of each pose
it gives, how many seeds onlinecal's error is at most the best OpenCV
method's, and the RMS of onlinecal's errors over its reported 1-sigmas.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import cv2
import numpy as np

from onlinecal.calibrator import Calibrator
from onlinecal.io.logs import read_log
from onlinecal.io.pose_log import write_pose_log
from onlinecal.io.result import device_poses
from onlinecal.numerics.rotations import invert, log_so3, transform
from onlinecal_sim.boards import (
    BOARDS,
    board_world,
    mounted_setup,
    write_board_frames,
    write_eye_to_hand_frames,
)

#: OpenCV's methods: name -> flag
HAND_EYE = {"tsai": cv2.CALIB_HAND_EYE_TSAI, "park": cv2.CALIB_HAND_EYE_PARK,
            "horaud": cv2.CALIB_HAND_EYE_HORAUD, "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
            "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}
ROBOT_WORLD = {"rwhe_shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
               "rwhe_li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}


def _pose(R, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.ravel(t)
    return T


def _parts(Ts):
    return [T[:3, :3] for T in Ts], [T[:3, 3].reshape(3, 1) for T in Ts]


def opencv_poses(mount: str, flange, board_in_camera) -> dict:
    """method -> {pose name: (4, 4)} from OpenCV: hand-eye gives the mount
    (eye-in-hand) or the camera in the base frame (eye-to-hand); the
    robot-world methods both poses (module doc)."""
    on_flange, in_world = ("mount", "target") if mount == "eye_in_hand" else \
        ("target", "camera_left")
    moving = flange if mount == "eye_in_hand" else [invert(T) for T in flange]
    out = {}
    for name, flag in HAND_EYE.items():
        R, t = cv2.calibrateHandEye(*_parts(moving), *_parts(board_in_camera), method=flag)
        out[name] = {on_flange if mount == "eye_in_hand" else in_world: _pose(R, t)}
    # robot-world: cT_w = cT_g gT_b bT_w with c the frame that sees (module doc)
    seen = board_in_camera if mount == "eye_in_hand" else [invert(Z) for Z in board_in_camera]
    for name, flag in ROBOT_WORLD.items():
        Rw, tw, Rg, tg = cv2.calibrateRobotWorldHandEye(
            *_parts(seen), *_parts([invert(T) for T in flange]), method=flag)
        out[name] = {in_world: invert(_pose(Rw, tw)), on_flange: invert(_pose(Rg, tg))}
    return out


def errors(T, truth: dict) -> tuple[float, float]:
    """(rotation error rad, translation error) of ``T`` against a truth table."""
    ref = transform(truth["translation"], truth["quaternion"])
    return (float(np.linalg.norm(log_so3(T[:3, :3].T @ ref[:3, :3]))),
            float(np.linalg.norm(T[:3, 3] - ref[:3, 3])))


def seed_run(mount: str, board: str, frames: int, sigma: float, seed: int, out: Path):
    """One seed: ``(errors, z)``, errors method -> pose -> (rad, length),
    ``z`` onlinecal's 12 errors over its 1-sigmas."""
    world = board_world(BOARDS[board], seed=seed, exact_arm=mount == "eye_to_hand")
    write = write_eye_to_hand_frames if mount == "eye_to_hand" else write_board_frames
    f = write(world, out / "frames", frames, seed=seed, images=False)
    setup, truth = mounted_setup(world, mount, True, seed)
    pixels = f.exact + sigma * np.random.default_rng([seed, 1]).standard_normal(f.exact.shape)
    write_pose_log(out / "log", setup, f.t, f.flange, pixels)
    log, _, ours = calibrated_poses(out / "log")
    flange = [log.setup.robot.flange(q) for q in log.q]
    found = {"onlinecal": {k: transform(v["translation"], v["quaternion"])
                           for k, v in ours.items()}}
    found.update(opencv_poses(mount, flange, list(log.z)))
    errs = {m: {k: errors(T, truth[k]) for k, T in poses.items()} for m, poses in found.items()}
    return errs, normalised_pose_errors(ours, truth)


def calibrated_poses(folder):
    """``(log, calibrator, poses)``: the pose log in ``folder`` read, a
    calibrator stepped through all of it, and its ``result.json``
    ``"poses"`` entries."""
    log = read_log(folder)
    cal = Calibrator(log.setup)
    for s in log.samples():
        cal.step(s)
    f = cal.filter
    return log, cal, device_poses(log.setup, cal.factor, f.e, f.active, f.P)


def normalised_pose_errors(poses: dict, truth: dict) -> np.ndarray:
    """(6 K,) the errors of the ``result.json`` ``"poses"`` entries
    ``poses`` against ``truth`` (the same names) over their 1-sigmas: per
    pose the right-hand rotation vector, then the translation."""
    z = []
    for k, v in poses.items():
        ref = transform(truth[k]["translation"], truth[k]["quaternion"])
        est = transform(v["translation"], v["quaternion"])
        z += list(np.r_[log_so3(ref[:3, :3].T @ est[:3, :3]), est[:3, 3] - ref[:3, 3]]
                  / v["std"])
    return np.array(z)


def study(mount: str, board: str, frames: int, sigma: float, seeds: int) -> None:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(seeds):
            runs.append(seed_run(mount, board, frames, sigma, seed, Path(tmp) / str(seed)))
    methods = list(runs[0][0])
    names = list(runs[0][0]["onlinecal"])
    print(f"\n{mount}: {board}, {frames} frames, {sigma:g} px, {seeds} seeds; median errors "
          "(rotation mrad / translation)")
    print(f"{'method':>12} " + " ".join(f"{n:>24}" for n in names))
    for m in methods:
        cells = []
        for n in names:
            e = [r[0][m][n] for r in runs if n in r[0][m]]
            cells.append(f"{1e3 * np.median([a for a, _ in e]):11.4f} / "
                         f"{np.median([b for _, b in e]):9.4f}" if e else f"{'-':>24}")
        print(f"{m:>12} " + " ".join(f"{c:>24}" for c in cells))
    for n in names:
        for i, what in enumerate(("rotation", "translation")):
            best = [min(r[0][m][n][i] for m in methods[1:] if n in r[0][m]) for r in runs]
            wins = sum(r[0]["onlinecal"][n][i] <= b for r, b in zip(runs, best))
            print(f"{n}: onlinecal's {what} error <= the best OpenCV method's on {wins} of "
                  f"{len(runs)} seeds")
    z = np.concatenate([r[1] for r in runs])
    print(f"onlinecal: RMS(error / reported 1-sigma) over {z.size} entries "
          f"{np.sqrt(np.mean(z ** 2)):.3f}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--sigma", type=float, default=0.3, help="corner noise, px per coordinate")
    p.add_argument("--board", default="charuco", choices=sorted(BOARDS))
    p.add_argument("--mount", default="eye_in_hand,eye_to_hand")
    args = p.parse_args(argv)
    for mount in args.mount.split(","):
        study(mount, args.board, args.frames, args.sigma, args.seeds)


if __name__ == "__main__":
    main()
