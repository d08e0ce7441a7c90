"""The full estimator's change test on steady arms: the changes it declares
against the bound its configured false-alarm rate sets.

    python -m benchmarks.false_alarms [--runs 50] [--frames 10000] [--arm paper|puma560|panda]
                                      [--first-run 0] [--workers N]

Per run the arm's demo config (stereo, 0.5 px, one frame a second), no
drift and no knock, the seed (``1000 + run``) drawing the arm's errors, the
motion and the noise, ``--frames`` frames, the change test at the default
``[filter] change_probability``. The test runs once the early window has
closed; its Bonferroni rule bounds the false-alarm probability of a tested
frame by ``change_probability`` (docs/robustness.md, "Changes"), so the
bound on the changes of a run is its tested frames times that probability.
Reported: the changes per run, their sum against the summed bound, and the
Poisson probability of at least as many changes at the bound (a rate at
the bound would exceed the count that often).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from functools import partial

import numpy as np
from scipy.stats import poisson

import onlinecal as oc
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.study import Executor, add_executor_arguments


def steady_run(arm: str, frames: int, run: int) -> dict:
    """One steady run: the changes declared and the frames the test saw
    (those the filter runs it on, once its early window has closed)."""
    cfg = demo_config(arm)
    world = build_world(dataclasses.replace(cfg.scenario, samples=frames, seed=1000 + run))
    cal = oc.Calibrator(world.setup, cfg)
    tested = 0
    for s in stream(world):
        tested += cal.filter.x is not None and cal.filter._tests_changes()
        cal.step(s)
    return {"changes": len(cal.changes), "tested": tested,
            "frames": [c["frame"] for c in cal.changes]}


def report(args, runs: list, probability: float, seconds: float) -> str:
    """The study's summary: the changes against the bound (module doc)."""
    changes = sum(r["changes"] for r in runs)
    tested = [r["tested"] for r in runs]
    bound = sum(tested) * probability
    last = args.first_run + args.runs - 1
    return (f"full, {args.arm}, stereo, steady, runs {args.first_run}-{last}: {changes} "
            f"changes in {args.runs} runs x {args.frames} frames ({sum(tested)} tested), "
            f"bound {bound:.3g} at change_probability {probability:g}; P(>= {changes} | "
            f"Poisson at the bound) {poisson.sf(changes - 1, bound):.3g} ({seconds:.0f} s)\n"
            f"  changes per run {[r['changes'] for r in runs]}; at frames "
            f"{[f for r in runs for f in r['frames']]}; tested frames per run: min "
            f"{min(tested)}, median {np.median(tested):.0f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=50)
    p.add_argument("--frames", type=int, default=10000)
    p.add_argument("--arm", default="paper")
    p.add_argument("--first-run", type=int, default=0,
                   help="the first run's number (a study split into parts)")
    add_executor_arguments(p)
    args = p.parse_args(argv)
    executor = Executor.from_args(args)
    t0 = time.perf_counter()
    numbers = range(args.first_run, args.first_run + args.runs)
    runs = executor.map(partial(steady_run, args.arm, args.frames), numbers)
    print(report(args, runs, demo_config(args.arm).filter.change_probability,
                 time.perf_counter() - t0))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
