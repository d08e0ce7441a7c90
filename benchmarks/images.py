"""From images: render the paper scenario's frames, track them, calibrate.

    python -m benchmarks.images [--frames 60] [--cameras 1] [--refinement subpix] [--out DIR]

The object is a cube of side 24 with a 16-unit AprilTag 36h11 marker on
each face (24 object points); the cameras are the scenario's, as undistorted
640-px pixel cameras. Each frame is rendered (``onlinecal_sim.render``, no
image noise), written as a FRAMES folder with the joint angles at the frame
times, tracked (``onlinecal.io.track``, the detector's corner refinement
chosen by ``--refinement``) and calibrated by the full estimator with the
measured corner error RMS as its pixel noise. Prints the corner error
(RMS, mean, max, against the exact projections), the times, and each
identifiable link error in Cramér-Rao bounds at that noise.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

import onlinecal as oc
from onlinecal.io.logs import read_log
from onlinecal.io.track import track
from onlinecal.model.config import Scenario
from onlinecal.model.markers import Markers
from onlinecal.numerics.rotations import invert, transform
from onlinecal_sim import build_world
from onlinecal_sim.render import render_markers
from onlinecal_sim.stream import stream
from onlinecal_sim.study import bound, run_online, truth_for

FACES = ([0, 0, 0], [0, np.pi / 2, 0], [0, np.pi, 0], [0, -np.pi / 2, 0], [-np.pi / 2, 0, 0],
         [np.pi / 2, 0, 0])


def marker_cube(side: float = 16.0, half: float = 12.0) -> Markers:
    """A marker on each face of a cube of side ``2 half``, facing out."""
    turns = [Rotation.from_rotvec(r) for r in FACES]
    return Markers("DICT_APRILTAG_36h11", tuple(range(6)), (side,) * 6,
                   tuple(transform(R.apply([0, 0, half]), R.as_quat()) for R in turns))


def write_frames(world, setup, frames: Path, samples: int) -> np.ndarray:
    """Render ``samples`` frames into a FRAMES folder; the exact pixels (N, C, P, 2)."""
    for cam in setup.rig.cameras:
        (frames / cam.name).mkdir(parents=True, exist_ok=True)
    rows, joints, exact = [], [], []
    for k, s in enumerate(stream(world, samples=samples, noise=False)):
        to_base = invert(world.true_robot.fk(s.q)) @ world.object_pose(s.t)
        for cam in setup.rig.cameras:
            cv2.imwrite(str(frames / cam.name / f"{k:05d}.png"),
                        render_markers(cam, setup.markers, invert(cam.pose) @ to_base))
        exact.append(s.pixels)
        rows.append(f"{k:05d},{s.t!r}\n")
        joints.append(",".join(map(repr, [s.t, *s.q.tolist()])) + "\n")
    (frames / "frames.csv").write_text("frame,t\n" + "".join(rows))
    names = ",".join(f"q{i + 1}" for i in range(setup.robot.n))
    (frames / "joints.csv").write_text(f"t,{names}\n" + "".join(joints))
    return np.array(exact)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--cameras", type=int, default=1, choices=(1, 2))
    ap.add_argument("--refinement", default="subpix", choices=("subpix", "apriltag", "contour"))
    ap.add_argument("--out", help="folder for the frames and the log (default: a temporary one)")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="onlinecal-images-"))
    markers = marker_cube()
    world = build_world(dataclasses.replace(
        Scenario(), pixel_cameras=args.cameras, pixels=640,
        object_points=tuple(map(tuple, markers.points().tolist()))))
    setup = dataclasses.replace(world.setup, markers=markers)
    t0 = time.perf_counter()
    exact = write_frames(world, setup, out / "frames", args.frames)
    t1 = time.perf_counter()
    refinement = getattr(cv2.aruco, f"CORNER_REFINE_{args.refinement.upper()}")
    tracked = track(out / "frames", setup, out / "log", progress=None, refinement=refinement)
    t2 = time.perf_counter()
    found = np.isfinite(tracked.pixels[..., 0])
    err = (tracked.pixels - exact)[found]
    sigma = float(np.sqrt(np.mean(err ** 2)))
    log = read_log(out / "log")
    measured = dataclasses.replace(world, setup=dataclasses.replace(
        log.setup, rig=oc.CameraRig(log.setup.rig.cameras, sigma)))
    run = run_online(measured, oc.Config(scenario=world.scenario), args.frames, (args.frames,),
                     frames=list(log.samples()), keep_frames=True)
    t3 = time.perf_counter()
    names = run.names
    truth = truth_for(measured, [n for n in run.calibrator.params.names if n not in names])
    b = np.array([bound(measured, run.frames, truth)[n] for n in names])
    ratio = (run.estimates[args.frames] - truth.vector(names)) / b
    print(f"{args.frames} frames, {args.cameras} camera(s), refinement {args.refinement}: "
          f"{int(found.sum())} corners found")
    print(f"corner error per coordinate: RMS {sigma:.3f} px, mean {err.mean(0).round(3)}, "
          f"max {np.abs(err).max():.2f} px")
    print(f"render {t1 - t0:.1f} s, track {t2 - t1:.1f} s, calibrate {t3 - t2:.1f} s; "
          f"{run.calibrator.used} used, rejected {dict(run.calibrator.rejected)}")
    print("error / CRLB at the measured noise: " + ", ".join(
        f"{n} {r:+.2f}" for n, r in zip(names, ratio))
          + f"; RMS {np.sqrt(np.mean(ratio ** 2)):.2f}; NIS/dof "
          f"{run.nis / max(run.nis_dof, 1):.2f}")


if __name__ == "__main__":
    main()
