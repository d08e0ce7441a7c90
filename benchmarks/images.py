"""From images: render the paper scenario's frames, track them, calibrate.

    python -m benchmarks.images [--frames 200] [--cameras 2] [--refinement edges]
                                [--renderer ours|independent] [--seeds 0]
                                [--blur 0.8] [--noise 3] [--distortion radtan] [--out DIR]
                                [--workers N] [--ray [ADDRESS]]

The object is a cube of side 24 with an AprilTag 36h11 marker on each
face (24 object points); the cameras are 640x480 with a wide-angle radtan
distortion at the scenario's stereo poses (``onlinecal_sim.images``).
Each frame is rendered (``--renderer``: ``onlinecal_sim.render``, or the
independent ``onlinecal_sim.render_independent``) with blur and sensor
noise, written as a FRAMES folder, tracked (``onlinecal.io.track``, the
corner refinement chosen by ``--refinement``) and calibrated twice by the
full estimator: with the measured corner error RMS as its pixel noise
("stated"), and with ``pixel_sigma = "auto"``. Prints the share of
visible corners found, the corner error (RMS per coordinate, mean signed
error along the marker's outward diagonal, max; and by the corners'
noise scale, ``onlinecal.io.corner_noise``), the times, each identifiable
link error in Cramér-Rao bounds at the measured noise (every corner at
the RMS error) and at each corner's noise (the RMS times its scale), the
NIS and NEES, and the auto noise estimate. The two calibrations go to
``--workers`` local processes or Ray with the same numbers.

With ``--seeds`` (several scenario seeds: the joint schedule and the
sensor noise; ``--cameras 1`` and ``2`` both from one rendering each)
it prints instead one line per seed, rig and noise setting and a summary:
the corners' claims (each corner's error against its true projection over
the noise the log and the filter claim for it, ``pixel_sigma`` times its
``pixel_scale``: RMS, and how many lie beyond 10 of their sigmas), the
identifiable links' RMS of error over the reported 1-sigma, and their RMS
of error over the Cramér-Rao bound at the measured noise (nan: the
filter had not started by the last frame).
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
from onlinecal_sim.images import RADTAN, RENDERERS, image_world, write_frames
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


def mono(world):
    """``world`` seen by its first camera alone."""
    rig = oc.CameraRig(world.setup.rig.cameras[:1], world.setup.rig.image_sigma)
    return dataclasses.replace(world, setup=dataclasses.replace(world.setup, rig=rig))


def honesty(world, log, exact, frames: int) -> dict:
    """The claims of one tracked log, stated (``pixel_sigma`` the log's
    corners' RMS error) and "auto": per setting the corners' normalised
    error RMS and the count beyond 10 sigmas, the identifiable links' RMS
    of error over reported 1-sigma and over the CRLB at the measured noise."""
    found = np.isfinite(log.pixels[..., 0])
    err = (log.pixels - exact)[found]
    scale = log.pixel_scale[found]
    sigma = float(np.sqrt(np.mean(err ** 2)))
    out = {"sigma": sigma, "corners": int(found.sum())}
    for label, stated in (("stated", sigma), ("auto", None)):
        run, measured = calibrate(world, log, stated, frames)
        used = stated if stated is not None else run.calibrator.noise.sigma
        z = np.linalg.norm(err, axis=-1) / (used * scale)
        names = run.names
        if names is None:                           # the filter has not started
            out[label] = {"sigma": used, "z_rms": float(np.sqrt(np.mean(z ** 2) / 2)),
                          "beyond10": int(np.sum(z > 10)), "link_sigma": np.nan,
                          "link_crlb": np.nan}
            continue
        truth = truth_for(measured, [n for n in run.calibrator.params.names if n not in names])
        e = run.estimates[frames] - truth.vector(names)
        flat = [dataclasses.replace(f, pixel_scale=None) for f in run.frames]
        b = np.array([bound(measured, flat, truth)[n] for n in names])
        out[label] = {"sigma": used, "z_rms": float(np.sqrt(np.mean(z ** 2) / 2)),
                      "beyond10": int(np.sum(z > 10)),
                      "link_sigma": float(np.sqrt(np.mean((e / run.std[frames]) ** 2))),
                      "link_crlb": float(np.sqrt(np.mean((e / b) ** 2)))}
    return out


def seeds_study(args) -> None:
    """``--seeds``: the claims (:func:`honesty`) per seed and rig, and a summary."""
    rows = []
    for seed in args.seeds:
        out = Path(tempfile.mkdtemp(prefix="onlinecal-images-"))
        world = image_world(2, seed=seed)
        exact, _ = write_frames(world, out / "frames", args.frames, args.blur, args.noise,
                                seed=seed, renderer=args.renderer)
        for cameras, w in ((2, world), (1, mono(world))):
            track(out / "frames", w.setup, out / f"log{cameras}", refinement=args.refinement)
            h = honesty(w, read_log(out / f"log{cameras}"), exact[:, :cameras], args.frames)
            for label in ("stated", "auto"):
                r = h[label]
                rows.append((cameras, label, r))
                print(f"seed {seed} {'stereo' if cameras == 2 else 'mono'} {label}: corners "
                      f"{h['corners']}, RMS {h['sigma']:.3f} px, sigma {r['sigma']:.3f}; "
                      f"corner z RMS {r['z_rms']:.2f}, beyond 10: {r['beyond10']}; link "
                      f"RMS(e/1-sigma) {r['link_sigma']:.2f}, RMS(e/CRLB) {r['link_crlb']:.2f}",
                      flush=True)
    print(f"{args.renderer} renderer, {args.frames} frames, seeds {args.seeds}:")
    for cameras in (2, 1):
        for label in ("stated", "auto"):
            rs = [r for c, lab, r in rows if c == cameras and lab == label]
            ls, zs = np.array([r["link_sigma"] for r in rs]), [r["z_rms"] for r in rs]
            print(f"  {'stereo' if cameras == 2 else 'mono'} {label}: link RMS(e/1-sigma) "
                  f"median {np.nanmedian(ls):.2f}, max {np.nanmax(ls):.2f}; corner z RMS "
                  f"{min(zs):.2f}-{max(zs):.2f}; beyond 10 sigmas "
                  f"{sum(r['beyond10'] for r in rs)}; link RMS(e/CRLB) median "
                  f"{np.nanmedian([r['link_crlb'] for r in rs]):.2f}, "
                  f"max {np.nanmax([r['link_crlb'] for r in rs]):.2f}; not started "
                  f"{int(np.isnan(ls).sum())}")


def single_run(args) -> None:
    """One rendering, tracked and calibrated (module doc)."""
    out = Path(args.out or tempfile.mkdtemp(prefix="onlinecal-images-"))
    world = image_world(args.cameras, distortion=args.distortion,
                        coefficients=RADTAN if args.distortion == "radtan" else ())
    t0 = time.perf_counter()
    exact, visible = write_frames(world, out / "frames", args.frames, args.blur, args.noise,
                                  renderer=args.renderer)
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
    print(f"{args.frames} frames, {args.cameras} camera(s) 640x480 {args.distortion}, "
          f"{args.renderer} renderer, blur {args.blur} px, noise {args.noise} grey levels, "
          f"refinement {args.refinement}")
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


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--cameras", type=int, default=2, choices=(1, 2))
    ap.add_argument("--refinement", default="edges", choices=tuple(REFINEMENTS))
    ap.add_argument("--renderer", default="ours", choices=tuple(RENDERERS))
    ap.add_argument("--seeds", type=int, nargs="+", help="scenario seeds: the claims study")
    ap.add_argument("--blur", type=float, default=0.8, help="blur (the renderer's), pixels")
    ap.add_argument("--noise", type=float, default=3.0, help="sensor noise, grey levels")
    ap.add_argument("--distortion", default="radtan", choices=("radtan", "none"))
    ap.add_argument("--out", help="folder for the frames and the log (default: a temporary one)")
    add_executor_arguments(ap)
    args = ap.parse_args(argv)
    (seeds_study if args.seeds else single_run)(args)


if __name__ == "__main__":
    main()
