"""Robustness of the calibrator.

    python -m benchmarks.robustness [--runs 20] [--samples 300] [--fuzz 1000]
                                    [--long 100000] [--robots paper,puma560]

* Fault injection (``onlinecal_sim.faults.standard_faults``: 20% frames dropped,
  time-stamp jitter 10% of the interval, 1% frames with one joint off by
  1 deg, 5% with one outlier point at 100 sigma, 2% frame-wide garbage) on
  each demo config at N = ``--samples``, ``--runs`` noise draws: RMS of the
  identifiable parameters, faulty over clean (acceptance <= 1.5), and the
  counts per reason against the faults injected.
* ``--fuzz`` fuzzed streams of 200 frames (``onlinecal_sim.faults.fuzz_stream``): no
  exception, no NaN in any estimate.
* ``--long`` steps of valid data (a 0.02 s interval keeps the object in
  reach): the minimum eigenvalue of the covariance, its relative asymmetry
  and the attitude's orthonormality, worst over the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter

import numpy as np

import onlinecal as oc
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.faults import expected_counts, fuzz_stream, inject, standard_faults
from onlinecal_sim.stream import noise_free_images
from onlinecal_sim.study import numerics_watch, truth_for


def final_errors(world, est) -> tuple[list, np.ndarray]:
    names = [n for n in world.setup.robot.parameter_names if est.identifiable[n]]
    truth = truth_for(world, [n for n in world.setup.robot.parameter_names if n not in names])
    return names, np.array([est.link_errors[n] - truth.errors[n] for n in names])


def image_shift(world, glitched, clean) -> float:
    """How far a joint glitch moves the frame's image points, in sigma (the
    root sum of squares over every coordinate; noise free)."""
    d = noise_free_images(world, glitched.t, glitched.q) - noise_free_images(world, glitched.t,
                                                                            clean.q)
    return float(np.sqrt(np.nansum(d ** 2)) / world.setup.rig.image_sigma)


def fault_study(name: str, runs: int, samples: int):
    cfg = demo_config(name)
    world = build_world(cfg.scenario)
    errs = {"clean": [], "faulty": []}
    stds = []
    counted, injected, kinds, false_alarms = Counter(), Counter(), Counter(), Counter()
    inside = []                 # joint glitches the gate let in: (seed, frame, nis, dof, shift)
    t0 = time.time()
    for seed in range(runs):
        clean = list(stream(world, samples=samples, noise_seed=seed))
        faulty, faults, origin = inject(clean, standard_faults(world), seed=seed)
        kinds.update(f.kind for f in faults if f.kind != "jitter")
        injected.update(expected_counts(faults))
        glitches = {f.index for f in faults if f.kind == "joint_glitch"}
        for label, frames in (("clean", clean), ("faulty", faulty)):
            cal = oc.Calibrator(world.setup, cfg)
            taken = {}
            for s, k in zip(frames, origin if label == "faulty" else range(len(frames))):
                late = cal._filter.late_rejected
                est = cal.step(s)
                if label == "faulty" and k in glitches and est.accepted:
                    taken[s.t] = (k, s, est.nis, est.nis_dof)
                if label == "faulty" and cal._filter.late_rejected > late:
                    kept = {w.t for w in cal._filter._window}   # a refit removed the others
                    taken = {t: v for t, v in taken.items() if t in kept}
            inside += [(seed, k, nis, dof, image_shift(world, s, clean[k]))
                       for k, s, nis, dof in taken.values()]
            names, e = final_errors(world, est)
            errs[label].append(e)
            if label == "clean":
                stds.append([est.link_std[n] for n in names])
                false_alarms.update(cal.rejected)
                false_alarms["points_rejected"] += cal.points_rejected
            else:
                counted.update(cal.rejected)
                counted["points_rejected"] += cal.points_rejected
    rms = {k: np.sqrt(np.mean(np.square(v), axis=0)) for k, v in errs.items()}
    ratio = rms["faulty"] / rms["clean"]
    scale = np.mean(stds, axis=0)
    pooled = np.sqrt(np.mean(np.square(np.array(errs["faulty"]) / scale))
                     / np.mean(np.square(np.array(errs["clean"]) / scale)))
    print(f"\n== {name}: {runs} runs x {samples} samples ({time.time() - t0:.0f} s)")
    print(f"{'param':>8} {'RMS clean':>12} {'RMS faulty':>12} {'ratio':>6}")
    for j, n in enumerate(names):
        f = 180 / np.pi if n.startswith(("theta", "alpha")) else 1.0
        unit = "deg" if f != 1.0 else ""
        print(f"{n:>8} {rms['clean'][j] * f:12.4g} {rms['faulty'][j] * f:12.4g} "
              f"{ratio[j]:6.3f} {unit}")
    print(f"RMS faulty/clean: pooled (in clean 1-sigma units) {pooled:.3f}, per parameter "
          f"max {ratio.max():.3f}, median {np.median(ratio):.3f} (acceptance <= 1.5; "
          f"20% frames dropped alone gives {np.sqrt(1 / 0.8):.3f})")
    print(f"faults injected: {dict(kinds)}")
    print(f"expected counts: {dict(injected)}; counted: {dict(counted)}; on the clean runs "
          f"(false alarms, {runs * samples} frames): {dict(false_alarms)}")
    for seed, k, nis, dof, shift in inside:
        print(f"joint glitch inside the gate (a good frame to the chi2 test): seed {seed} frame "
              f"{k}, image shift {shift:.1f} sigma over all coordinates, NIS {nis} / {dof} dof")
    return pooled, ratio, injected, counted


def fuzz(world, streams: int):
    frames = list(stream(world, samples=60))
    t0, reasons, used = time.time(), Counter(), 0
    for seed in range(streams):
        cal = oc.Calibrator(world.setup)
        for s in fuzz_stream(frames, np.random.default_rng(seed)):
            est = cal.step(s)
            values = list(est.link_errors.values()) + [v for v in est.link_std.values() if v]
            assert np.all(np.isfinite(values)), (seed, est)
        reasons.update(cal.rejected)
        used += cal.used
    print(f"\n== fuzz: {streams} streams x 200 frames, no exception, no NaN "
          f"({time.time() - t0:.0f} s); used {used}, rejected {dict(sorted(reasons.items()))}")


def long_run(steps: int):
    cfg = demo_config("paper")
    world = build_world(dataclasses.replace(cfg.scenario, sample_interval=0.02))
    t0 = time.time()
    worst = numerics_watch(world.setup, stream(world, samples=steps), every=1)
    print(f"\n== {steps} valid steps ({time.time() - t0:.0f} s): min eigenvalue / max "
          f"{worst['min_eig']:.3g} (> 0 required), relative asymmetry {worst['asymmetry']:.3g} "
          f"(< 1e-12), |R^T R - I| {worst['orthogonality']:.3g}, "
          f"| |q| - 1 | {worst['quaternion_norm']:.3g}")
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--fuzz", type=int, default=1000)
    ap.add_argument("--long", type=int, default=100_000)
    ap.add_argument("--robots", default="paper,puma560")
    args = ap.parse_args(argv)
    for name in filter(None, args.robots.split(",")):
        fault_study(name, args.runs, args.samples)
    if args.fuzz:
        fuzz(build_world(demo_config("paper").scenario), args.fuzz)
    if args.long:
        long_run(args.long)


if __name__ == "__main__":
    main()
