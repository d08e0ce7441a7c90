"""The slowest step of whole runs, timed from outside as a control loop sees it.

    python -m benchmarks.whole_run [--robots paper,puma560] [--estimators full,two_stage]
                                   [--frames 200] [--calibrators 3]

Per demo config, the simulated stream is written as a recorded log. Per
estimator, a fresh process reads it, as a user's does: it never runs the
simulator, whose own calls would load kernels that a user's first steps
load. In it, ``--calibrators`` fresh calibrators each step ``--frames``
frames through ``Calibrator.step``, every step timed; printed per
calibrator: the median of frames 60 on, the slowest step, its ratio to
that median and the frames of the four slowest. Run it at real-time
priority (``chrt -f 10``), as ``onlinecal bench`` (it rests as that does,
before each calibrator: ``onlinecal_sim.latency.RT_REST``).
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.io.logs import read_log
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.latency import rest_if_real_time, step_latencies
from onlinecal_sim.scenario import demo_config

#: the steady median is taken from this frame on
STEADY_FROM = 60


def time_log(logdir, robot: str, estimator: str, calibrators: int) -> None:
    """Time ``calibrators`` fresh calibrators of ``demos/<robot>.toml``'s
    filter (its estimator set to ``estimator``) over the log at ``logdir``."""
    base = demo_config(robot)
    cfg = dataclasses.replace(base, filter=dataclasses.replace(base.filter,
                                                               estimator=estimator))
    log = read_log(logdir)
    frames = list(log.samples())
    for k in range(calibrators):
        rest_if_real_time()
        t = step_latencies(oc.Calibrator(log.setup, cfg), frames)
        median = np.median(t[STEADY_FROM:])
        slowest = np.argsort(t)[::-1][:4]
        print(f"{robot:8s} {estimator:9s} calibrator {k}: median {1e6 * median:6.1f} us,"
              f" slowest {1e3 * t.max():5.2f} ms = {t.max() / median:4.1f} x (frames "
              f"{', '.join(str(int(i)) for i in slowest)})", flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", default="paper,puma560", help="demos/NAME.toml, comma-separated")
    ap.add_argument("--estimators", default="full,two_stage")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--calibrators", type=int, default=3)
    ap.add_argument("--log", help=argparse.SUPPRESS)     # the timing process's own
    args = ap.parse_args(argv)
    if args.log:
        time_log(args.log, args.robots, args.estimators, args.calibrators)
        return
    with tempfile.TemporaryDirectory() as tmp:
        for robot in args.robots.split(","):
            logdir = Path(tmp) / robot
            write_simulated_log(demo_config(robot).scenario, logdir, samples=args.frames)
            for estimator in args.estimators.split(","):
                subprocess.run([sys.executable, "-m", "benchmarks.whole_run", "--log", logdir,
                                "--robots", robot, "--estimators", estimator,
                                "--calibrators", str(args.calibrators)], check=True)


if __name__ == "__main__":
    main()
