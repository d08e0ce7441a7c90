"""Efficiency and consistency of the device estimator (pose and position
measurements), online and in batch, with the noise known and estimated.

    python -m benchmarks.devices [--runs 50] [--samples 100] [--workers N] [--ray [ADDRESS]]

Monte Carlo over ``--runs`` noise draws on one joint schedule per case
(:mod:`onlinecal_sim.devices`): per estimated parameter the RMS error over
its Cramér-Rao bound (at the truth, under the true noise), the sampling
spread an exactly efficient estimator shows over as many runs, the online
estimate against the batch maximum likelihood of the same frames (median
|difference| / bound), the mean NEES against its 95% band and the
estimated noise. The runs go to ``--workers`` local processes or Ray with
the same numbers (``ms/frame`` is then the wall time per frame of them all).
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np

from onlinecal.factors.device import DeviceFactor
from onlinecal_sim.devices import DeviceScenario, build_device_world, device_bound, run_device
from onlinecal_sim.study import (
    SERIAL,
    Executor,
    add_executor_arguments,
    efficient_ratios,
    nees_band,
)

from . import device_latency

CASES = (("pose", "flange"), ("position", "world"))


def study(kind: str, sensor: str, auto: bool, runs: int, samples: int,
          executor: Executor = SERIAL) -> dict:
    world = build_device_world(DeviceScenario(kind=kind, sensor=sensor, estimate_noise=auto,
                                              samples=samples))
    t0 = time.perf_counter()
    out = executor.map(partial(run_device, world), range(runs))
    seconds = time.perf_counter() - t0
    active = out[0].active
    truth = world.gauge_errors[active]
    bound = device_bound(world, world.frames(0), active)
    err = np.array([r.online - truth for r in out])
    ratio = np.sqrt(np.mean(err ** 2, axis=0)) / bound
    diff = np.median(np.abs(np.array([r.online - r.batch for r in out])), axis=0) / bound
    nees = np.mean([e @ np.linalg.solve(r.covariance, e) for e, r in zip(err, out)])
    spread = efficient_ratios(np.mean([r.covariance for r in out], axis=0), runs)
    lo_each, hi_each = np.quantile(spread, [0.0005, 0.9995], axis=0)
    band = nees_band(runs, active.size)
    groups = sorted(set(DeviceFactor(world.setup).groups))
    sig = {g: float(np.median([r.sigmas[g] for r in out])) for g in groups}
    return {"kind": kind, "sensor": sensor, "auto": auto, "k": active.size,
            "median_ratio": float(np.median(ratio)), "max_ratio": float(ratio.max()),
            "outside_spread": int(np.sum((ratio < lo_each) | (ratio > hi_each))),
            "online_vs_batch": float(np.median(diff)), "online_vs_batch_max": float(diff.max()),
            "nees": float(nees), "band": band, "sigmas": sig,
            "step_ms": 1e3 * seconds / (runs * samples)}


def step_times(kind: str, sensor: str, auto: bool, samples: int) -> np.ndarray:
    """Seconds of every ``Calibrator.step`` of one run, frame 0 on
    (:func:`benchmarks.device_latency.step_times`)."""
    world = build_device_world(DeviceScenario(kind=kind, sensor=sensor, estimate_noise=auto,
                                              samples=samples))
    return device_latency.step_times(world.setup, world.frames(0))[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--samples", type=int, default=100)
    add_executor_arguments(p)
    args = p.parse_args(argv)
    print(f"{args.runs} runs x {args.samples} frames per case; bounds at the truth")
    print(f"{'case':>16} {'noise':>6} {'k':>3} {'RMS/CRLB med':>12} {'max':>6} "
          f"{'outside':>7} {'|on-batch|/CRLB med':>19} {'max':>6} {'NEES':>7} "
          f"{'95% band':>15} {'ms/frame':>8}  estimated noise (median)")
    for kind, sensor in CASES:
        for auto in (False, True):
            r = study(kind, sensor, auto, args.runs, args.samples, Executor.from_args(args))
            lo, hi = r["band"]
            noise = ", ".join(f"{g} {v:.4g}" for g, v in r["sigmas"].items()) if auto else "-"
            print(f"{kind + '/' + sensor:>16} {'auto' if auto else 'known':>6} {r['k']:3d} "
                  f"{r['median_ratio']:12.3f} {r['max_ratio']:6.3f} {r['outside_spread']:7d} "
                  f"{r['online_vs_batch']:19.4f} {r['online_vs_batch_max']:6.3f} "
                  f"{r['nees']:7.2f} [{lo:6.2f}, {hi:6.2f}] {r['step_ms']:8.2f}  {noise}")
    print("outside: parameters whose RMS/CRLB lies outside the 99.9% range an exactly "
          "efficient estimator shows over as many runs (per parameter)")
    print(f"\nCalibrator.step, one run of {args.samples} frames (ms): median after the first "
          "fit, the first fit's step, the slowest step")
    for kind, sensor in CASES:
        for auto in (False, True):
            t = 1e3 * step_times(kind, sensor, auto, args.samples)
            start = int(np.argmax(t[:40]))
            print(f"{kind + '/' + sensor:>16} {'auto' if auto else 'known':>6} "
                  f"median {np.median(t[start + 1:]):6.2f}  first fit (frame {start}) "
                  f"{t[start]:7.1f}  max {t.max():7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
