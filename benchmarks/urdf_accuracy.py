"""Accuracy of URDF arms calibrated from simulated device logs: the four
real URDFs of the test extra (Franka Panda and UR5 from example-robot-data,
KUKA LBR iiwa 14 and the PUMA 560 from rtb-data), a pose sensor on the
flange and a position sensor in the world.

    python -m benchmarks.urdf_accuracy [--seeds 20] [--draws 5] [--samples 100]

Per arm, case and seed (the joint schedule and the true errors,
:mod:`onlinecal_sim.devices` with ``urdf``): ``--draws`` noise draws, each
calibrated online; per seed the pooled RMS(error / CRLB) over the
identifiable parameters and the draws (the bound at the truth, under the
true noise; the error against the truth in the run's own gauge,
``DeviceWorld.truth_in_gauge``) and the mean NEES of the draws' final
estimates against its 95% band. Printed: the median over seeds of both,
the largest pooled ratio, and how many seeds' NEES lie inside their band.
"""

from __future__ import annotations

import argparse
from importlib.metadata import distribution
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal_sim.devices import DeviceScenario, build_device_world, device_bound
from onlinecal_sim.study import nees_band

__all__ = ["ARMS", "main", "seed_figures"]


def _arms() -> dict:
    """name -> (file, base_link, tip_link) of the installed URDFs."""
    robots = Path(distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots"))
    xacro = Path(distribution("rtb-data").locate_file("rtbdata/xacro"))
    return {
        "panda": (str(robots / "panda_description/urdf/panda.urdf"), "panda_link0",
                  "panda_link8"),
        "ur5": (str(robots / "ur_description/urdf/ur5_robot.urdf"), "base_link", "tool0"),
        "iiwa14": (str(xacro / "kuka_description/kuka_lbr_iiwa/urdf/lbr_iiwa_14_r820.urdf"),
                   "base_link", "tool0"),
        "puma560": (str(xacro / "unimation_puma560_description/urdf/puma560_robot.urdf"),
                    "link1", "link7"),
    }


ARMS = ("panda", "ur5", "iiwa14", "puma560")
CASES = (("pose", "flange"), ("position", "world"))


def seed_figures(urdf, kind: str, sensor: str, seed: int, draws: int,
                 samples: int) -> tuple[float, float, tuple]:
    """``(pooled RMS(error / CRLB), mean NEES, its 95% band)`` of one seed."""
    world = build_device_world(DeviceScenario(kind=kind, sensor=sensor, samples=samples,
                                              seed=seed, urdf=urdf))
    z2, k, sq = [], 0, []
    gauges = {}         # active set -> (truth in that gauge, its bound): one fit each
    for d in range(draws):
        cal = oc.Calibrator(world.setup)
        for f in world.frames(1000 * seed + d):
            cal.step(f)
        est = cal.filter
        active = est.active
        if tuple(active) not in gauges:
            # the truth in the run's own gauge (a tie of parallel joints may pin the other one)
            gauges[tuple(active)] = (world.truth_in_gauge(active)[active],
                                     device_bound(world, world.frames(0), active))
        truth, bound = gauges[tuple(active)]
        e = est.e[active] - truth
        sq.append(np.sum((e / bound) ** 2))
        z2.append(e @ np.linalg.solve(est.P, e))
        k += active.size
    return float(np.sqrt(np.sum(sq) / k)), float(np.mean(z2)), nees_band(draws, k / draws)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--draws", type=int, default=5)
    p.add_argument("--samples", type=int, default=100)
    p.add_argument("--arms", default=",".join(ARMS))
    args = p.parse_args(argv)
    arms = _arms()
    print(f"{args.seeds} seeds x {args.draws} noise draws x {args.samples} frames per case")
    print(f"{'arm':>8} {'case':>15} {'RMS/CRLB median':>15} {'max':>6} {'NEES median':>11} "
          f"{'seeds in band':>13}")
    cases = [(arm, kind, sensor) for arm in args.arms.split(",") for kind, sensor in CASES]
    for arm, kind, sensor in cases:
        out = [seed_figures(arms[arm], kind, sensor, s, args.draws, args.samples)
               for s in range(args.seeds)]
        ratio, nees, band = (np.array(v) for v in zip(*out))
        inside = int(np.sum((band[:, 0] <= nees) & (nees <= band[:, 1])))
        print(f"{arm:>8} {kind + '/' + sensor:>15} {np.median(ratio):15.3f} {ratio.max():6.3f} "
              f"{np.median(nees):11.2f} {inside:>6}/{args.seeds}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
