"""Robustness of the calibrator.

    python -m benchmarks.robustness [--runs 20] [--samples 300] [--fuzz 1000]
                                    [--long 100000] [--robots paper,puma560]
                                    [--workers N] [--ray [ADDRESS]]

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

The fault and fuzz runs go to ``--workers`` local processes or Ray with the
same numbers (each run is seeded by its number).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from functools import partial

import numpy as np

import onlinecal as oc
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.faults import expected_counts, fuzz_stream, inject, standard_faults
from onlinecal_sim.stream import noise_free_images
from onlinecal_sim.study import SERIAL, Executor, add_executor_arguments, numerics_watch, truth_for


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


def fault_run(world, cfg, samples: int, seed: int) -> dict:
    """One seed of :func:`fault_study`: the clean and the faulty stream
    calibrated; the final errors, the clean 1-sigmas, the faults injected
    and counted, the clean run's false alarms and the joint glitches the
    gate let in (frame, NIS, dof, image shift)."""
    clean = list(stream(world, samples=samples, noise_seed=seed))
    faulty, faults, origin = inject(clean, standard_faults(world), seed=seed)
    out = {"kinds": Counter(f.kind for f in faults if f.kind != "jitter"),
           "injected": Counter(expected_counts(faults)), "inside": []}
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
        out["inside"] += [(seed, k, nis, dof, image_shift(world, s, clean[k]))
                          for k, s, nis, dof in taken.values()]
        out["names"], out[label] = final_errors(world, est)
        alarms = Counter(cal.rejected)
        alarms["points_rejected"] += cal.points_rejected
        out["false_alarms" if label == "clean" else "counted"] = alarms
        if label == "clean":
            out["std"] = [est.link_std[n] for n in out["names"]]
    return out


def _total(counters) -> Counter:
    """The counts of ``counters`` added (zero counts kept, unlike ``sum``)."""
    total = Counter()
    for c in counters:
        total.update(c)
    return total


def fault_study(name: str, runs: int, samples: int, executor: Executor = SERIAL):
    cfg = demo_config(name)
    world = build_world(cfg.scenario)
    t0 = time.time()
    out = executor.map(partial(fault_run, world, cfg, samples), range(runs))
    errs = {label: [r[label] for r in out] for label in ("clean", "faulty")}
    stds = [r["std"] for r in out]
    names = out[-1]["names"]
    inside = [g for r in out for g in r["inside"]]
    counted, injected, kinds, false_alarms = (_total(r[key] for r in out) for key in
                                              ("counted", "injected", "kinds", "false_alarms"))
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


def fuzz_run(world, frames, seed: int) -> tuple[Counter, int]:
    """One fuzzed stream: the rejection reasons and the frames used."""
    cal = oc.Calibrator(world.setup)
    for s in fuzz_stream(frames, np.random.default_rng(seed)):
        est = cal.step(s)
        values = list(est.link_errors.values()) + [v for v in est.link_std.values() if v]
        assert np.all(np.isfinite(values)), (seed, est)
    return Counter(cal.rejected), cal.used


def fuzz(world, streams: int, executor: Executor = SERIAL):
    frames = list(stream(world, samples=60))
    t0 = time.time()
    out = executor.map(partial(fuzz_run, world, frames), range(streams))
    reasons, used = _total(r for r, _ in out), sum(u for _, u in out)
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
    add_executor_arguments(ap)
    args = ap.parse_args(argv)
    for name in filter(None, args.robots.split(",")):
        fault_study(name, args.runs, args.samples, Executor.from_args(args))
    if args.fuzz:
        fuzz(build_world(demo_config("paper").scenario), args.fuzz, Executor.from_args(args))
    if args.long:
        long_run(args.long)


if __name__ == "__main__":
    main()
