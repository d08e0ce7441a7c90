"""The slowest step of whole runs, timed from outside as a control loop sees it.

    python -m benchmarks.whole_run [--robots paper,puma560] [--estimators full,two_stage]
                                   [--frames 200] [--calibrators 3]

Per demo config and estimator, ``--calibrators`` fresh calibrators in one
process each step ``--frames`` frames through ``Calibrator.step``, every
step timed; printed per calibrator: the median of frames 60 on, the
slowest step, its ratio to that median and the frames of the four
slowest. Run it at real-time priority (``chrt -f 10``), as
``onlinecal bench`` (it rests as that does, before each calibrator:
``onlinecal_sim.latency.RT_REST``).
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import onlinecal as oc
from onlinecal_sim.latency import rest_if_real_time, step_latencies
from onlinecal_sim.scenario import build_world, demo_config
from onlinecal_sim.stream import stream

#: the steady median is taken from this frame on
STEADY_FROM = 60


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="paper,puma560", help="demos/NAME.toml, comma-separated")
    ap.add_argument("--estimators", default="full,two_stage")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--calibrators", type=int, default=3)
    args = ap.parse_args(argv)
    for robot in args.robots.split(","):
        base = demo_config(robot)
        world = build_world(base.scenario)
        frames = list(stream(world, samples=args.frames))
        for estimator in args.estimators.split(","):
            cfg = dataclasses.replace(base, filter=dataclasses.replace(base.filter,
                                                                       estimator=estimator))
            for k in range(args.calibrators):
                rest_if_real_time()
                t = step_latencies(oc.Calibrator(world.setup, cfg), frames)
                median = np.median(t[STEADY_FROM:])
                slowest = np.argsort(t)[::-1][:4]
                print(f"{robot:8s} {estimator:9s} calibrator {k}: median {1e6 * median:6.1f} us,"
                      f" slowest {1e3 * t.max():5.2f} ms = {t.max() / median:4.1f} x (frames "
                      f"{', '.join(str(int(i)) for i in slowest)})", flush=True)


if __name__ == "__main__":
    main()
