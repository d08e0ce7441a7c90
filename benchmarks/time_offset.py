"""The camera-to-joint time offset: estimated as a state, and ignored.

    python -m benchmarks.time_offset [--runs 10] [--samples 200] [--offset 0.03]

Per run, a continuous recording (:func:`onlinecal_sim.recording.record`:
the arm on a spline through random waypoints, joints at 5x the 10 Hz frame
rate, images stamped ``--offset`` s before the joints' clock says they were
taken; its own waypoints and noise per seed), calibrated by the full
estimator with ``estimate_time_offset`` on and off. Reported: the offset's
error over its reported 1-sigma and that 1-sigma over the Cramér-Rao bound;
for the link errors the pooled RMS(error / CRLB) and the largest |error| /
CRLB; the frames used and the health watch at the end.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import onlinecal as oc
from onlinecal.model.config import Config
from onlinecal.model.parameters import TIME_OFFSET
from onlinecal_sim.recording import record


def run(seed: int, samples: int, offset: float, estimate: bool) -> dict:
    rec = record(dataclasses.replace(Config().scenario, seed=seed), samples, time_offset=offset)
    frames = rec.samples(Config().scenario.noise_px, seed)
    fc = dataclasses.replace(Config().filter, estimate_time_offset=estimate)
    cal = oc.Calibrator(rec.world.setup, fc)
    used = []
    t0 = time.perf_counter()
    for s in frames:
        est = cal.step(s)
        if est.accepted:
            used.append(s)
    seconds = time.perf_counter() - t0
    bound = rec.bound(used, cal.noise, fc.time_offset_std if estimate else None)
    truth = rec.world.truth()["link_errors"]
    z = np.array([(est.link_errors[n] - truth[n]) / bound[n] for n in est.link_errors
                  if est.identifiable[n] and bound[n]])
    out = {"used": cal.used, "health": est.health, "pooled": float(np.sqrt(np.mean(z ** 2))),
           "worst": float(np.abs(z).max()), "seconds": seconds}
    if estimate:
        off = est.time_offset
        out["offset_z"] = (off["value"] - offset) / off["std"]
        out["offset_std"] = off["std"]
        out["std_over_crlb"] = off["std"] / bound[TIME_OFFSET]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--samples", type=int, default=200)
    p.add_argument("--offset", type=float, default=0.03)
    args = p.parse_args(argv)
    print(f"{args.runs} recordings of {args.samples} frames, time offset {args.offset} s, "
          f"noise {Config().scenario.noise_px} px")
    print("seed | state: offset (error/std, std ms, std/CRLB), links pooled/worst, used, "
          "health | no state: links pooled/worst, used, health")
    rows = []
    for seed in range(args.runs):
        a = run(seed, args.samples, args.offset, True)
        b = run(seed, args.samples, args.offset, False)
        rows.append((a, b))
        print(f"{seed:4d} | {a['offset_z']:+.2f} {1e3 * a['offset_std']:.4f} "
              f"{a['std_over_crlb']:.3f}, {a['pooled']:.2f}/{a['worst']:.2f}, {a['used']}, "
              f"{a['health']} | {b['pooled']:.2f}/{b['worst']:.2f}, {b['used']}, {b['health']}")
    z = np.array([a["offset_z"] for a, _ in rows])
    print(f"offset: RMS(error/std) {np.sqrt(np.mean(z ** 2)):.2f}; median std/CRLB "
          f"{np.median([a['std_over_crlb'] for a, _ in rows]):.3f}")
    for name, k in (("with the state", 0), ("without", 1)):
        pooled = [r[k]["pooled"] for r in rows]
        print(f"links {name}: median pooled RMS(error/CRLB) {np.median(pooled):.2f} "
              f"(max {max(pooled):.2f}); runs ending inconsistent "
              f"{sum(r[k]['health'] != 'ok' for r in rows)} of {len(rows)}; median frames used "
              f"{np.median([r[k]['used'] for r in rows]):.0f}")
    print(f"calibrate time per run, with the state: median "
          f"{np.median([a['seconds'] for a, _ in rows]):.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
