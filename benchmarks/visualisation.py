"""Per-step cost of recording a calibration for Rerun, for ``onlinecal bench``.

    python -m benchmarks.visualisation [--robots paper,puma560,panda] [--samples 200] [--every 1]

Streams a demo config's frames (simulated beforehand, so the simulator is
not timed) through a Calibrator and times, per frame, ``Calibrator.step``
and ``Recorder.step`` separately; the recording goes to a real .rrd file in
a temporary directory. The overhead is the recorder's total time (its final
flush and blueprint included) over the calibrator's.
"""

from __future__ import annotations

import argparse

from onlinecal_sim import demo_config
from onlinecal_sim.latency import visualisation_cost


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="paper,puma560,panda")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--every", type=int, default=1, help="record every K-th frame")
    args = ap.parse_args(argv)
    print(f"{'robot':>8} {'every':>5} {'step median':>12} {'step p99':>10} {'record median':>14} "
          f"{'record p99':>11} {'overhead':>9}   (microseconds; overhead = record / step total)")
    for name in args.robots.split(","):
        cfg = demo_config(name)
        r = visualisation_cost(cfg, args.samples, args.every)
        print(f"{name:>8} {r['every']:>5} {r['step_median']:12.0f} {r['step_p99']:10.0f} "
              f"{r['record_median']:14.0f} {r['record_p99']:11.0f} {100 * r['overhead']:8.1f}%")


if __name__ == "__main__":
    main()
