"""From images of a printed board, eye-in-hand or eye-to-hand: render, track, calibrate.

    python -m benchmarks.boards [--board charuco|checkerboard|aprilgrid] [--frames 150]
                                [--mount eye_in_hand|eye_to_hand] [--seeds 0,1,2]
                                [--blur 0.8] [--noise 3] [--out DIR] [--reuse] [--workers 1]
    python -m benchmarks.boards --detector-speed [--frames 200]
    python -m benchmarks.boards --noise-free

The board (``onlinecal_sim.boards.BOARDS``) lies fixed on a table (the
``static`` motion model: its pose is the object pose, 6 unknowns), one
640x480 camera with a wide-angle radtan distortion rides on the paper
arm's flange. Each seed renders ``--frames`` frames with Gaussian blur and
sensor noise, tracks them (``onlinecal.io.track``, the board's detector
``onlinecal.io.boards``) and calibrates the log twice with the full
estimator: at the measured corner error RMS, and with ``pixel_sigma =
"auto"``. Prints per seed the share of visible corners found, the corner
error against the exact projections (mean per coordinate, RMS, max), the
images skipped, each identifiable link error over its Cramér-Rao bound at
the measured noise (pooled RMS and max), the links' NEES under the
filter's covariance and the auto noise against the corner RMS; then the
pooled figures over the seeds and the median NEES against its 95% band.

``--mount eye_to_hand``: the camera fixed in the world 150 in front of the
board on the flange (``onlinecal_sim.boards.write_eye_to_hand_frames``:
the joints spread 0.15 rad about zero, too little motion to tell the link
errors, so the arm has none and ``truth.toml``'s two poses are the truth
in any gauge). ``onlinecal track`` of such a setup writes a pose log
(``onlinecal.io.pose_log``), calibrated at the measured corner RMS and
with ``"auto"``; the figures are those of the 12 entries of the two poses
(the board's on the flange, the camera's in the world): error over the
reported 1-sigma, which with the arm exact is the posterior's, to first
order the Cramér-Rao bound at that noise. ``--workers N`` runs N seeds at
once.

``--detector-speed``: ``onlinecal track`` of a folder of 1280x720 ChArUco
frames against OpenCV's own ``CharucoDetector.detectBoard`` over the same
images (read once, in memory, before its clock starts; the reading is
timed too), one run each.

``--noise-free``: the saddle fit (``onlinecal.io.boards.refine_saddles``)
on exactly integrated images of a blurred chessboard corner
(``onlinecal_sim.boards.corner_image``: two perpendicular edges blurred
by 0.8 px, each pixel's area integrated by 16 x 16 samples), and on the
simulator's checkerboard renders without sensor noise, seen square to
the pixel rows and turned about the board's normal: corner RMS against the exact corner per turn.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import cv2
import numpy as np
from scipy.stats import chi2

from onlinecal.io.boards import BoardDetector, refine_saddles
from onlinecal.io.logs import read_log
from onlinecal.io.pose_log import write_pose_log
from onlinecal.io.track import track
from onlinecal.model.cameras import CameraRig
from onlinecal.numerics.rotations import exp_so3
from onlinecal_sim.boards import (
    BOARDS,
    BoardRenderer,
    board_world,
    corner_image,
    mounted_setup,
    write_board_frames,
    write_eye_to_hand_frames,
)
from onlinecal_sim.study import bound, truth_for

from .hand_eye import calibrated_poses, normalised_pose_errors
from .images import calibrate


def seed_study(board: str, frames: int, seed: int, blur: float, noise: float, out: Path,
               reuse: bool = False) -> dict:
    """One seed of the study (module doc): its figures, printed and returned;
    ``reuse``: the log already tracked in ``out`` (from the same seed's
    renders) is calibrated again, the frames not rendered again."""
    world = board_world(BOARDS[board], seed=seed)
    again = reuse and (out / "log").is_dir()
    rendered = write_board_frames(world, out / "frames", frames, blur, noise, seed,
                                  images=not again)
    exact, visible = rendered.exact, rendered.visible
    skipped = "(reused log)" if again else \
        track(out / "frames", world.setup, out / "log").skipped or "none"
    log = read_log(out / "log")
    found = np.isfinite(log.pixels[..., 0])
    err = (log.pixels - exact)[found]
    sigma = float(np.sqrt(np.mean(err ** 2)))
    # each corner's mean error over the frames: the part that does not average out
    with np.errstate(invalid="ignore"):
        own = np.nanmean(np.where(found[..., None], log.pixels - exact, np.nan), axis=0)
    run, measured = calibrate(world, log, sigma, frames)
    auto, _ = calibrate(world, log, None, frames)
    names = run.names
    truth = truth_for(measured, [n for n in run.calibrator.params.names if n not in names])
    b = np.array([bound(measured, run.frames, truth)[n] for n in names])
    ratio = (run.estimates[frames] - truth.vector(names)) / b
    auto_ratio = (auto.estimates[frames] - truth.vector(auto.names)) / b
    nees = [float(e @ np.linalg.solve(r.cov[frames], e)) for r in (run, auto)
            for e in [r.estimates[frames] - truth.vector(names)]]
    share = (found & visible).sum() / visible.sum()
    print(f"  seed {seed}: found {100 * share:.1f}% of {visible.sum()} visible corners "
          f"({int((found & ~visible).sum())} not visible); corner error mean "
          f"{np.round(err.mean(axis=0), 3).tolist()} px, RMS {sigma:.3f}, max "
          f"{np.abs(err).max():.2f}; each corner's mean over the frames RMS "
          f"{np.sqrt(np.nanmean(own ** 2)):.4f} (noise alone "
          f"{sigma / np.sqrt(found.sum(axis=0).mean()):.4f}); skipped {skipped}; "
          f"{run.calibrator.used} frames used, rejected {dict(run.calibrator.rejected)}")
    print(f"    error / CRLB of {len(names)} links: RMS {np.sqrt(np.mean(ratio ** 2)):.2f}, "
          f"max {np.abs(ratio).max():.2f} (\"auto\": RMS "
          f"{np.sqrt(np.mean(auto_ratio ** 2)):.2f}); NEES {nees[0]:.2f} (\"auto\" "
          f"{nees[1]:.2f}); pixel_sigma \"auto\" {auto.calibrator.noise.sigma:.3f} px, ratio "
          f"{auto.calibrator.noise.sigma / sigma:.2f}")
    return {"share": share, "sigma": sigma, "ratio": ratio, "auto_ratio": auto_ratio,
            "auto": auto.calibrator.noise.sigma / sigma, "nees": nees}


def eye_to_hand_seed(board: str, frames: int, seed: int, blur: float, noise: float, out: Path,
                     reuse: bool = False) -> dict:
    """One eye-to-hand seed (module doc): its figures, printed and returned;
    ``reuse``: the corners tracked in ``out`` before calibrated again."""
    world = board_world(BOARDS[board], seed=seed, exact_arm=True)
    again = reuse and (out / "corners.npz").is_file()
    rendered = write_eye_to_hand_frames(world, out / "frames", frames, blur, noise, seed,
                                        images=not again)
    setup, truth = mounted_setup(world, "eye_to_hand", False, seed)
    if not again:
        tracked = track(out / "frames", setup, out / "log")
        np.savez(out / "corners.npz", t=tracked.t, pixels=tracked.pixels, scale=tracked.scale)
    with np.load(out / "corners.npz") as z:
        t, pixels, scale = z["t"], z["pixels"], z["scale"]
    found = np.isfinite(pixels[..., 0])
    err = (pixels - rendered.exact)[found]
    sigma = float(np.sqrt(np.mean(err ** 2)))
    ratios, used = {}, {}
    for label, stated in (("measured", sigma), ("auto", None)):
        mounted = dataclasses.replace(setup, rig=CameraRig(setup.rig.cameras, stated))
        used[label] = write_pose_log(out / label, mounted, t, rendered.q, pixels, scale).sigma
        _, cal, poses = calibrated_poses(out / label)
        ratios[label] = normalised_pose_errors(poses, truth)
    share = (found & rendered.visible).sum() / rendered.visible.sum()
    ratio = ratios["measured"]
    print(f"  seed {seed}: found {100 * share:.1f}% of {rendered.visible.sum()} visible corners; "
          f"corner error mean {np.round(err.mean(axis=0), 3).tolist()} px, RMS {sigma:.3f}, max "
          f"{np.abs(err).max():.2f}; {cal.used} frames used, rejected {dict(cal.rejected)}")
    print(f"    error / 1-sigma of the {ratio.size} pose entries: RMS "
          f"{np.sqrt(np.mean(ratio ** 2)):.2f}, max {np.abs(ratio).max():.2f} (\"auto\": RMS "
          f"{np.sqrt(np.mean(ratios['auto'] ** 2)):.2f}); pixel_sigma \"auto\" "
          f"{used['auto']:.3f} px, ratio {used['auto'] / sigma:.2f}")
    return {"share": share, "sigma": sigma, "ratio": ratio, "auto_ratio": ratios["auto"],
            "auto": used["auto"] / sigma, "nees": None}


def _one_seed(args, root: Path, seed: int) -> dict:
    """The study of ``seed`` in the mounting ``args.mount`` (module doc)."""
    study = eye_to_hand_seed if args.mount == "eye_to_hand" else seed_study
    return study(args.board, args.frames, seed, args.blur, args.noise, root / f"seed{seed}",
                 args.reuse)


def accuracy(args) -> None:
    root = Path(args.out or tempfile.mkdtemp(prefix="onlinecal-boards-"))
    seeds = [int(s) for s in args.seeds.split(",")]
    print(f"{args.board} board {args.mount.replace('_', '-')}, 1 camera 640x480 radtan, "
          f"{args.frames} frames, blur {args.blur} px, noise {args.noise} grey levels, "
          f"seeds {seeds}", flush=True)
    with ProcessPoolExecutor(args.workers) as pool:
        runs = list(pool.map(partial(_one_seed, args, root), seeds))
    dof = runs[0]["ratio"].size
    if runs[0]["nees"] is not None:
        print(f"NEES median over the seeds {np.median([r['nees'][0] for r in runs]):.2f} "
              f"(\"auto\" {np.median([r['nees'][1] for r in runs]):.2f}); 95% band of "
              f"chi-square ({dof}) {chi2.ppf(0.025, dof):.2f}..{chi2.ppf(0.975, dof):.2f}")
    ratio = np.concatenate([r["ratio"] for r in runs])
    auto = np.concatenate([r["auto_ratio"] for r in runs])
    bound = "CRLB" if runs[0]["nees"] is not None else "1-sigma"
    print(f"pooled: found {100 * min(r['share'] for r in runs):.1f}% (worst seed); corner RMS "
          f"{min(r['sigma'] for r in runs):.3f}..{max(r['sigma'] for r in runs):.3f} px; "
          f"RMS(error / {bound}) {np.sqrt(np.mean(ratio ** 2)):.2f}, max "
          f"{np.abs(ratio).max():.2f} (\"auto\" {np.sqrt(np.mean(auto ** 2)):.2f}, "
          f"{np.abs(auto).max():.2f}); \"auto\" / corner RMS "
          f"{min(r['auto'] for r in runs):.2f}..{max(r['auto'] for r in runs):.2f}")


def detector_speed(args) -> None:
    root = Path(args.out or tempfile.mkdtemp(prefix="onlinecal-boards-speed-"))
    world = board_world(BOARDS["charuco"], width=1280, height=720)
    if not (args.reuse and (root / "frames").is_dir()):
        write_board_frames(world, root / "frames", args.frames, seed=0)
    cam = world.setup.rig.cameras[0]
    t0 = time.perf_counter()
    images = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
              for p in sorted((root / "frames" / cam.name).glob("*.png"))]
    t1 = time.perf_counter()
    detector = cv2.aruco.CharucoDetector(BOARDS["charuco"].opencv_board())
    for image in images:
        detector.detectBoard(image)
    t2 = time.perf_counter()
    track(root / "frames", world.setup, root / "log")
    t3 = time.perf_counter()
    print(f"{len(images)} ChArUco images 1280x720: reading them {t1 - t0:.2f} s, OpenCV "
          f"CharucoDetector.detectBoard {t2 - t1:.2f} s (images in memory), onlinecal track "
          f"{t3 - t2:.2f} s (reading the PNGs, writing the log); ratio {(t3 - t2) / (t2 - t1):.2f} "
          f"({(t3 - t2) / (t2 - t0):.2f} to reading and detecting)")


def noise_free(args) -> None:
    rng = np.random.default_rng(0)
    world = board_world(BOARDS["checkerboard"], seed=0)
    setup, cam = world.setup, world.setup.rig.cameras[0]
    renderer, detector = BoardRenderer(cam), BoardDetector(setup, cam)
    centre = setup.object_points.mean(axis=0)
    for degrees in (0.0, 0.5, 2.0, 10.0, 30.0, 45.0):
        turn = np.radians(degrees)
        c = 32.0 + rng.uniform(-0.5, 0.5, (30, 2))
        start = c + rng.uniform(-0.3, 0.3, c.shape)
        fit = np.array([refine_saddles(corner_image(ck, turn), sk[None], np.array([5]))[0]
                        for ck, sk in zip(c, start)])
        errors = []
        for _ in range(4):
            R = exp_so3(np.radians([rng.uniform(-3, 3), rng.uniform(-3, 3), degrees]))
            t = -R @ centre + [rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(140, 160)]
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            out = detector(renderer.render_board(setup.board, T, blur=0.8))
            errors.append(out[:, :2] - cam.project(setup.object_points @ R.T + t)[0])
        print(f"turn {degrees:4.1f} deg: saddle fit on exact corners RMS "
              f"{np.sqrt(np.mean((fit - c) ** 2)):.4f} px; on renders "
              f"{np.sqrt(np.nanmean(np.square(errors))):.4f} px")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--board", default="charuco", choices=tuple(BOARDS))
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--mount", default="eye_in_hand", choices=("eye_in_hand", "eye_to_hand"),
                    help="the camera on the flange and the board on a table, or the camera "
                         "fixed and the board on the flange (module doc)")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--workers", type=int, default=1, help="seeds run at once")
    ap.add_argument("--blur", type=float, default=0.8, help="Gaussian blur sigma, pixels")
    ap.add_argument("--noise", type=float, default=3.0, help="sensor noise, grey levels")
    ap.add_argument("--out", help="folder for the frames and the logs (default: a temporary one)")
    ap.add_argument("--reuse", action="store_true",
                    help="calibrate the logs already tracked in --out again (same seeds); "
                         "--detector-speed: time the frames already rendered there")
    ap.add_argument("--detector-speed", action="store_true",
                    help="time onlinecal track against OpenCV's CharucoDetector (module doc)")
    ap.add_argument("--noise-free", action="store_true",
                    help="the saddle fit on exact corners and on renders (module doc)")
    args = ap.parse_args(argv)
    (detector_speed if args.detector_speed else noise_free if args.noise_free else accuracy)(args)


if __name__ == "__main__":
    main()
