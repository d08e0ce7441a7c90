"""The online filter's 1-sigmas on continuous bag recordings against the
batch posterior of the same frames, and its NEES against the truth.

    python -m benchmarks.bag_honesty [--seeds 20] [--frames 150] [--offset 0.03]
        [--noise auto|stated] [--corners tracked|exact] [--blur PX] [--grey-noise G]

Per seed, a continuous recording (:func:`onlinecal_sim.recording.record`:
the paper arm on a spline through random waypoints, joints at 5x the
10 Hz frame rate, images stamped ``--offset`` s before the joints' clock,
its own waypoints per seed) is written as a ROS bag (images with
``--blur`` px of blur and ``--grey-noise`` grey levels of sensor noise;
default none, as ``onlinecal simulate --bag`` writes it) and tracked
(:func:`onlinecal.io.track.track_bag`); ``--corners exact`` takes the
recording's exact corners plus ``--pixel-noise`` px of white noise
instead, which leaves the filter alone under test. The log is calibrated
as ``onlinecal calibrate`` does one with its joint stream: the full
estimator, with ``estimate_time_offset`` unless ``--offset 0``, a first
pass for the offset, then the run that counts with the joints read at the
stamps plus that offset. ``--noise auto``: ``pixel_sigma = "auto"``;
``stated``: the setup's 0.5 px (exact corners: ``--pixel-noise``).

The batch posterior is the MAP fit of the frames the filter accepted
(each frame's outlier points dropped by its pose test, as ``onlinecal
calibrate --batch`` does) under the filter's final noise model, its
priors (``full.priors.fit_priors``, those of its window fits)
and its gauge (the parameters it estimates, the time offset included),
started at its final estimate. Reported per seed: the frames used (and
how many moved the estimate), the noise, per identifiable link online
1-sigma / batch 1-sigma (min-max), the NEES of the final link errors
under the online covariance and under the batch's; pooled over seeds the
ratio's median and extremes and the mean NEES against the two-sided 95%
band of the pooled chi-square.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.cli import _first_offset
from onlinecal.io.logs import read_log
from onlinecal.io.track import track_bag
from onlinecal.model.config import Config
from onlinecal_sim.recording import record
from onlinecal_sim.study import filter_posterior, nees_band

TOPICS = ("/left/image_raw", "/right/image_raw")


def recorded_log(seed: int, args, where: Path):
    """The recording of ``seed`` and its log: the bag tracked, or (``--corners
    exact``) its exact corners plus ``--pixel-noise``; returns ``(log, truth)``."""
    rec = record(dataclasses.replace(Config().scenario, seed=seed), args.frames,
                 time_offset=args.offset)
    setup = rec.world.setup
    if args.noise == "auto":
        setup = dataclasses.replace(setup, rig=dataclasses.replace(setup.rig, image_sigma=None))
    truth = rec.world.truth()["link_errors"]
    if args.corners == "exact":
        if args.noise != "auto":
            setup = dataclasses.replace(setup, rig=dataclasses.replace(
                setup.rig, image_sigma=args.pixel_noise))
        return rec.log(args.pixel_noise, seed, setup), truth
    rec.write_bag(where / "bag", topics=TOPICS, blur=args.blur, noise=args.grey_noise,
                  seed=seed)
    track_bag(where / "bag", setup, where / "log", "/joint_states", TOPICS)
    return read_log(where / "log"), truth


def calibrated(log, cfg: Config):
    """The calibrator after the log's frames, as ``onlinecal calibrate`` runs
    a log with its joint stream, the frames it accepted, and how many of
    them moved the estimate (a frame waiting in the early window for a fit
    is accepted and moves nothing until the fit ends)."""
    samples = list(log.samples())
    if cfg.filter.estimate_time_offset:
        held = np.zeros(len(samples), bool)
        samples = list(log.samples(joints_at=_first_offset(log.setup, cfg, samples, held)))
    cal, used, moved, last = oc.Calibrator(log.setup, cfg), [], 0, None
    for s in samples:
        est = cal.step(s)
        if est.accepted:
            used.append(s)
            moved += est.link_errors != last
            last = est.link_errors
    return cal, used, moved


def run(seed: int, args) -> dict:
    fc = dataclasses.replace(Config().filter, estimate_time_offset=args.offset != 0,
                             refit_until=args.refit_until or Config().filter.refit_until)
    cfg = dataclasses.replace(Config(), filter=fc)
    with tempfile.TemporaryDirectory(prefix="bag_honesty") as tmp:
        t0 = time.perf_counter()
        log, truth = recorded_log(seed, args, Path(tmp))
        t1 = time.perf_counter()
        cal, used, moved = calibrated(log, cfg)
        t2 = time.perf_counter()
        names, e_batch, P_batch, dropped = filter_posterior(cal, used)
        t3 = time.perf_counter()
    est = cal.latest()
    P = cal.link_covariance(names)
    err = np.array([est.link_errors[n] - truth[n] for n in names])
    err_batch = e_batch - np.array([truth[n] for n in names])
    ratio = np.sqrt(np.diag(P) / np.diag(P_batch))
    return {"names": names, "ratio": ratio, "used": cal.used, "moved": moved,
            "rejected": sum(cal.rejected.values()), "sigma": cal.noise.sigma,
            "nees": float(err @ np.linalg.solve(P, err)),
            "nees_batch": float(err_batch @ np.linalg.solve(P_batch, err_batch)),
            "z": err / np.sqrt(np.diag(P)), "dropped": dropped,
            "seconds": (t1 - t0, t2 - t1, t3 - t2)}


def report(rows, args) -> None:
    ratio = np.concatenate([r["ratio"] for r in rows])
    dof = sum(len(r["names"]) for r in rows)
    band = nees_band(len(rows), dof / len(rows))
    nees = np.mean([r["nees"] for r in rows])
    nees_batch = np.mean([r["nees_batch"] for r in rows])
    print(f"online / batch 1-sigma over {ratio.size} (link, seed) pairs: median "
          f"{np.median(ratio):.3f}, min {ratio.min():.3f}, max {ratio.max():.3f}; outside "
          f"[0.9, 1.1]: {np.sum(np.abs(ratio - 1) > 0.1)}")
    names = rows[0]["names"]
    if all(r["names"] == names for r in rows):
        per = np.array([r["ratio"] for r in rows])
        print("per link, median (min-max) over seeds: " + ", ".join(
            f"{n} {np.median(per[:, k]):.3f} ({per[:, k].min():.3f}-{per[:, k].max():.3f})"
            for k, n in enumerate(names)))
    print(f"mean NEES {nees:.2f} online, {nees_batch:.2f} batch ({dof / len(rows):g} links; "
          f"95% band of the mean over {len(rows)} seeds {band[0]:.2f}-{band[1]:.2f})")
    z = np.concatenate([r["z"] for r in rows])
    print(f"RMS(error / online 1-sigma) {np.sqrt(np.mean(z ** 2)):.3f} over {z.size}")
    secs = np.array([r["seconds"] for r in rows]).sum(axis=0)
    print(f"seconds: simulate+track {secs[0]:.0f}, calibrate {secs[1]:.0f}, batch {secs[2]:.0f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--first-seed", type=int, default=0)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--offset", type=float, default=0.03,
                   help="camera-to-joint time offset, s (0: none, and no offset state)")
    p.add_argument("--blur", type=float, default=0.0, help="image blur sigma, px")
    p.add_argument("--grey-noise", type=float, default=0.0, help="sensor noise, grey levels")
    p.add_argument("--noise", choices=("auto", "stated"), default="auto",
                   help="pixel_sigma \"auto\", or stated (the setup's 0.5 px; with exact "
                   "corners --pixel-noise)")
    p.add_argument("--corners", choices=("tracked", "exact"), default="tracked",
                   help="the bag's images tracked, or the exact corners plus --pixel-noise")
    p.add_argument("--pixel-noise", type=float, default=0.5,
                   help="with --corners exact: Gaussian noise per coordinate, px")
    p.add_argument("--refit-until", type=int, default=0,
                   help="[filter] refit_until (0: the default)")
    args = p.parse_args(argv)
    corners = (f"tracked (blur {args.blur} px, sensor noise {args.grey_noise} grey levels)"
               if args.corners == "tracked" else f"exact + {args.pixel_noise} px")
    print(f"{args.seeds} bag recordings x {args.frames} frames, offset {args.offset} s, "
          f"corners {corners}, noise {args.noise}")
    print("seed | used rejected | sigma px | online/batch 1-sigma min-max | NEES online, "
          "batch (links) | points the pose test drops")
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        r = run(seed, args)
        rows.append(r)
        print(f"{seed:4d} | {r['used']:4d} ({r['moved']:4d}) {r['rejected']:3d} | "
              f"{r['sigma']:.4f} | {r['ratio'].min():.3f}-{r['ratio'].max():.3f} | "
              f"{r['nees']:8.2f} {r['nees_batch']:8.2f} ({len(r['names'])}) | "
              f"{r['dropped'][0]}, {r['dropped'][1]}", flush=True)
    report(rows, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
