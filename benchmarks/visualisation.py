"""Per-step cost of recording a calibration for Rerun (issue 5), for ``onlinecal bench``.

    python -m benchmarks.visualisation [--robots paper,puma560,panda] [--samples 200] [--every 1]

Streams a demo config's frames (simulated beforehand, so the simulator is
not timed) through a Calibrator and times, per frame, ``Calibrator.step``
and ``Recorder.step`` separately; the recording goes to a real .rrd file in
a temporary directory. The overhead is the recorder's total time (its final
flush and blueprint included) over the calibrator's.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.visualisation import Recorder, open_recording
from sim import build_world, stream

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = {"paper": "paper.toml", "puma560": "puma560.toml", "panda": "panda.toml"}


def visualisation_overhead(robot: str = "paper", samples: int = 200, every: int = 1) -> dict:
    """Latencies in microseconds: ``step_median``/``step_p99`` of the
    calibrator, ``record_median``/``record_p99`` of the recorder per frame,
    ``finish`` of its last flush; ``overhead`` = recorder total / calibrator total."""
    cfg = oc.load_config(ROOT / "demos" / CONFIGS[robot])
    world = build_world(cfg.scenario)
    frames = list(stream(world, samples=samples))
    cal = oc.Calibrator(world.setup, cfg)
    with tempfile.TemporaryDirectory(prefix="onlinecal-bench-") as tmp:
        rec = open_recording(Path(tmp) / "bench.rrd")
        recorder = Recorder(world.setup, rec, truth=world.truth()["link_errors"],
                            true_motion=world.truth()["motion"], every=every)
        step, record = np.empty(samples), np.empty(samples)
        for k, s in enumerate(frames):
            t0 = time.perf_counter()
            est = cal.step(s)
            t1 = time.perf_counter()
            recorder.step(k, s, est, cal)
            t2 = time.perf_counter()
            step[k], record[k] = t1 - t0, t2 - t1
        t0 = time.perf_counter()
        recorder.finish()
        finish = time.perf_counter() - t0
        rec.disconnect()
    us = 1e6
    return {"robot": robot, "samples": samples, "every": every,
            "step_median": float(np.median(step) * us),
            "step_p99": float(np.quantile(step, 0.99) * us),
            "record_median": float(np.median(record) * us),
            "record_p99": float(np.quantile(record, 0.99) * us), "finish": finish * us,
            "overhead": float((record.sum() + finish) / step.sum())}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="paper,puma560,panda")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--every", type=int, default=1, help="record every K-th frame")
    args = ap.parse_args(argv)
    print(f"{'robot':>8} {'every':>5} {'step median':>12} {'step p99':>10} {'record median':>14} "
          f"{'record p99':>11} {'overhead':>9}   (microseconds; overhead = record / step total)")
    for name in args.robots.split(","):
        r = visualisation_overhead(name, args.samples, args.every)
        print(f"{name:>8} {r['every']:>5} {r['step_median']:12.0f} {r['step_p99']:10.0f} "
              f"{r['record_median']:14.0f} {r['record_p99']:11.0f} {100 * r['overhead']:8.1f}%")


if __name__ == "__main__":
    main()
