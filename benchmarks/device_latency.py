"""Step latency of the device estimator from frame 0, through the API.

    python -m benchmarks.device_latency LOGDIR [LOGDIR ...] [--calibrators 3] [--as-urdf]
                                        [--clock wall|thread] [--gc-freeze]

For each device log (``onlinecal simulate --measurement pose|position``, or
a real one such as the FR3 log ``demos/fr3_eyeinhand.py`` writes) the
frames are read once, then ``--calibrators`` fresh calibrators in this
process step through all of them, every ``Calibrator.step`` timed: the
steady median (the frames after the filter's start and ``SETTLE`` more),
the numpy EKF floor of the same dimensions
(:func:`onlinecal_sim.latency.floor_latencies`) and the ratio, the slowest
step, its frame and its multiple of the steady median, and the frames over
which the first fit ran (``deferred``). ``--as-urdf`` also runs each
modified-DH log's frames with its arm written as a URDF
(:func:`onlinecal_sim.urdf_arm.as_urdf`, read back as a
:class:`onlinecal.model.chain.JointChain`: the same arm through the chain's
kinematics), the two setups' calibrators interleaved, and prints the URDF
arm's steady median over the table's. ``--clock thread`` times each step
in the thread's CPU time (``time.thread_time``) instead of the wall
clock's: on a shared machine the other jobs' preemptions then drop out,
and what is left is the step's own work (a garbage collection included).
``--gc-freeze`` calls ``gc.freeze()`` once each calibrator is built (its
kernels loaded): the objects alive then leave the collector's view, so its
full collections no longer walk them (docs/performance.md, "Inside a
control loop").
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import time
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.io.logs import read_log
from onlinecal_sim.latency import floor_latencies
from onlinecal_sim.urdf_arm import as_urdf

__all__ = ["main", "step_times"]

#: steps after the filter's start left out of the steady median
SETTLE = 10


#: ``--clock`` choices
CLOCKS = {"wall": time.perf_counter, "thread": time.thread_time}


def step_times(setup, frames, clock=time.perf_counter,
               freeze: bool = False) -> tuple[np.ndarray, int, list, oc.Calibrator]:
    """Seconds per step (by ``clock``) of a fresh calibrator over ``frames``,
    the first frame it estimates at, the frames whose step deferred work,
    and the calibrator (``freeze``: ``gc.freeze()`` once it is built)."""
    cal = oc.Calibrator(setup)
    if freeze:
        gc.freeze()
    out, started, deferred = np.empty(len(frames)), None, []
    for k, f in enumerate(frames):
        t0 = clock()
        est = cal.step(f)
        out[k] = clock() - t0
        if est.deferred:
            deferred.append(k)
        if started is None and cal.filter.x is not None:
            started = k
    return out, started, deferred, cal


def _row(name: str, run: int, setup, frames, timing: dict) -> float:
    """One calibrator's figures (``timing``: :func:`step_times`'s clock and
    freeze), printed; returns its steady median."""
    t, started, deferred, cal = step_times(setup, frames, **timing)
    steady = t[started + SETTLE:]
    floor = np.median(floor_latencies(cal.state_dim, cal.meas_dim, steady.size))
    med, k = np.median(steady), int(np.argmax(t))
    span = f"{deferred[0]}-{deferred[-1]}" if deferred else "-"
    print(f"{name[-24:]:24s} {run:>3} {med * 1e3:>9.2f} {floor * 1e6:>8.1f} "
          f"{med / floor:>6.1f} {t[k] * 1e3:>10.2f} {k:>5} {t[k] / med:>8.1f} {span:>15}")
    return med


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("logs", nargs="+")
    p.add_argument("--calibrators", type=int, default=3)
    p.add_argument("--as-urdf", action="store_true",
                   help="also run each log with its arm written as a URDF (interleaved)")
    p.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                   help="time the steps by the wall clock or the thread's CPU time")
    p.add_argument("--gc-freeze", action="store_true",
                   help="gc.freeze() once each calibrator is built")
    args = p.parse_args(argv)
    timing = {"clock": CLOCKS[args.clock], "freeze": args.gc_freeze}
    print(f"{'log':24s} {'run':>3} {'median ms':>9} {'floor us':>8} {'ratio':>6} "
          f"{'slowest ms':>10} {'frame':>5} {'x median':>8} {'fit over frames':>15}")
    for path in args.logs:
        log = read_log(path)
        frames = list(log.samples())
        with tempfile.TemporaryDirectory() as folder:
            chain = as_urdf(log.setup, Path(folder)) if args.as_urdf else None
            ratios = []
            for run in range(args.calibrators):
                med = _row(str(path), run, log.setup, frames, timing)
                if chain is not None:
                    ratios.append(_row(f"{path} (urdf)", run, chain, frames, timing) / med)
        if ratios:
            print(f"{str(path)[-24:]:24s} URDF / table steady median: "
                  + ", ".join(f"{r:.2f}" for r in ratios))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
