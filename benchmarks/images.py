"""From images: render the paper scenario's frames, track them, calibrate.

    python -m benchmarks.images [--frames 200] [--cameras 2] [--refinement edges]
                                [--blur 0.8] [--noise 3] [--distortion radtan] [--out DIR]
                                [--workers N] [--ray [ADDRESS]]

The object is a cube of side 24 with an AprilTag 36h11 marker on each
face (24 object points); the cameras are 640x480 with a wide-angle radtan
distortion at the scenario's stereo poses (``onlinecal_sim.images``).
Each frame is rendered with Gaussian blur and sensor noise, written as a
FRAMES folder, tracked (``onlinecal.io.track``, the corner refinement
chosen by ``--refinement``) and calibrated twice by the full estimator:
with the measured corner error RMS as its pixel noise, and with
``pixel_sigma = "auto"``. Prints the share of visible corners found, the corner error (RMS per
coordinate, mean signed error along the marker's outward diagonal, max;
and by the corners' noise scale, ``onlinecal.io.corner_noise``), the
times, each identifiable link error in Cramér-Rao bounds at the measured
noise (every corner at the RMS error) and at each corner's noise (the
RMS times its scale), the NIS and NEES, and the auto noise estimate. The
two calibrations go to ``--workers`` local processes or Ray with the same
numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.io.logs import read_log
from onlinecal.io.track import REFINEMENTS, track
from onlinecal_sim.images import RADTAN, image_world, write_frames
from onlinecal_sim.study import Executor, add_executor_arguments, bound, run_online, truth_for


def corner_errors(tracked, exact, visible):
    """``(found, err, radial)``: the visible corners found, the errors
    (M, 2) of every corner found, and each one's component along its
    marker's outward diagonal (exact corners less their marker's centre)."""
    found = np.isfinite(tracked[..., 0])
    centre = np.repeat(exact.reshape(exact.shape[:-2] + (-1, 4, 2)).mean(-2), 4, axis=-2)
    out = exact - centre
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    err = tracked - exact
    return found & visible, err[found], np.sum(err * out, axis=-1)[found]


def calibrate(world, log, sigma, frames: int):
    """Online run of the tracked log with ``sigma`` (None: "auto")."""
    measured = dataclasses.replace(world, setup=dataclasses.replace(
        log.setup, rig=oc.CameraRig(log.setup.rig.cameras, sigma)))
    return run_online(measured, oc.Config(scenario=world.scenario), frames, (frames,),
                      frames=list(log.samples()), keep_frames=True), measured


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--cameras", type=int, default=2, choices=(1, 2))
    ap.add_argument("--refinement", default="edges", choices=tuple(REFINEMENTS))
    ap.add_argument("--blur", type=float, default=0.8, help="Gaussian blur sigma, pixels")
    ap.add_argument("--noise", type=float, default=3.0, help="sensor noise, grey levels")
    ap.add_argument("--distortion", default="radtan", choices=("radtan", "none"))
    ap.add_argument("--out", help="folder for the frames and the log (default: a temporary one)")
    add_executor_arguments(ap)
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="onlinecal-images-"))
    world = image_world(args.cameras, distortion=args.distortion,
                        coefficients=RADTAN if args.distortion == "radtan" else ())
    t0 = time.perf_counter()
    exact, visible = write_frames(world, out / "frames", args.frames, args.blur, args.noise)
    t1 = time.perf_counter()
    tracked = track(out / "frames", world.setup, out / "log", refinement=args.refinement)
    t2 = time.perf_counter()
    found, err, radial = corner_errors(tracked.pixels, exact, visible)
    sigma = float(np.sqrt(np.mean(err ** 2)))
    log = read_log(out / "log")
    (run, measured), (auto, _) = Executor.from_args(args).map(
        partial(calibrate, world, log, frames=args.frames), (sigma, None))
    t3 = time.perf_counter()
    names = run.names
    truth = truth_for(measured, [n for n in run.calibrator.params.names if n not in names])
    e = run.estimates[args.frames] - truth.vector(names)
    e_auto = auto.estimates[args.frames] - truth.vector(auto.names)
    flat = [dataclasses.replace(f, pixel_scale=None) for f in run.frames]
    bounds = {"the measured noise, every corner at it": flat,
              "each corner's noise (the scales)": run.frames}
    print(f"{args.frames} frames, {args.cameras} camera(s) 640x480 {args.distortion}, blur "
          f"{args.blur} px, noise {args.noise} grey levels, refinement {args.refinement}")
    print(f"visible corners found: {found.sum()} of {visible.sum()} "
          f"({100 * found.sum() / visible.sum():.1f}%); detections of corners not visible: "
          f"{int(np.isfinite(tracked.pixels[..., 0]).sum() - found.sum())}")
    print(f"corner error per coordinate: RMS {sigma:.3f} px, outward bias {radial.mean():+.3f} "
          f"px, max {np.abs(err).max():.2f} px")
    scale = tracked.scale[np.isfinite(tracked.pixels[..., 0])]
    print("by noise scale (scale: corners, RMS px, RMS over scale): " + "; ".join(
          f"{v:.3f}: {int((scale == v).sum())}, {np.sqrt(np.mean(err[scale == v] ** 2)):.4f}, "
          f"{np.sqrt(np.mean(err[scale == v] ** 2)) / v:.3f}" for v in np.unique(scale)))
    print(f"render {t1 - t0:.1f} s, track {t2 - t1:.1f} s, calibrate (both) {t3 - t2:.1f} s; "
          f"{run.calibrator.used} used, rejected {dict(run.calibrator.rejected)}")
    for label, frames in bounds.items():
        b = np.array([bound(measured, frames, truth)[n] for n in names])
        print(f"error / CRLB at {label}: " + ", ".join(
              f"{n} {r:+.2f}" for n, r in zip(names, e / b))
              + f"; RMS {np.sqrt(np.mean((e / b) ** 2)):.2f}; max {np.abs(e / b).max():.2f}; "
              f"\"auto\": RMS {np.sqrt(np.mean((e_auto / b) ** 2)):.2f}, "
              f"max {np.abs(e_auto / b).max():.2f}")
        print("  CRLB: " + ", ".join(f"{n} {v:.3g}" for n, v in zip(names, b)))
    print(f"NIS/dof {run.nis / max(run.nis_dof, 1):.2f} (noise stated), "
          f"{auto.nis / max(auto.nis_dof, 1):.2f} (\"auto\"); NEES of the link errors "
          f"{e @ np.linalg.solve(run.cov[args.frames], e):.1f}, "
          f"{e_auto @ np.linalg.solve(auto.cov[args.frames], e_auto):.1f} (\"auto\"; "
          f"{len(names)} dof)")
    print(f"pixel_sigma \"auto\": {auto.calibrator.noise.sigma:.3f} px (measured {sigma:.3f}, "
          f"ratio {auto.calibrator.noise.sigma / sigma:.2f}); {auto.calibrator.used} used, "
          f"rejected {dict(auto.calibrator.rejected)}")

if __name__ == "__main__":
    main()
