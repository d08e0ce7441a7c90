"""A simulated 1 kHz control loop embedding the calibrator.

    python demos/control_loop.py [--config demos/paper.toml] [--seconds 20] [--seed 0]

The arm's work cycle moves to a new, widely different viewpoint every
100 ms (the simulator's joint schedule); at 1 kHz a pointing controller
(one Gauss-Newton step per tick: the resolved-rate law) turns the rig so
that its optical axis passes through the object, using the kinematics it
*believes*. The target comes from an ideal tracker that saw the object from
the configuration of the previous camera frame, so what remains is purely
the kinematic error between two configurations (the base gauge, which no
camera on the arm can see, cancels). At the end of each window the stereo
camera takes a frame (10 Hz) that feeds ``Calibrator.step``; the corrected
controller reads ``cal.latest().corrected_robot`` at its next tick.

Two controllers run side by side on the same viewpoints, one with the
nominal DH table and one with the live-corrected one; the table shows the
true pointing error of each (angle between the true optical axis and the
true direction to the object, mrad) over time, and the step latency.

The scenario is the config's, sped up 10x (frames every 0.1 s, rotation and
translation 10x faster), so each frame sees the same geometry as the
paper's 1 s frames. Everything lives in one ``PointingLoop``; no globals.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import sys
import time
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal_sim import build_world
from onlinecal_sim.schedule import aim
from onlinecal_sim.stream import noise_free_images

TICK = 1e-3                  # s, the control rate (1 kHz)
TICKS_PER_FRAME = 100        # camera at 10 Hz
SPEED_UP = 10.0              # the config's scenario, 10x faster


def sped_up(cfg: oc.Config) -> oc.Config:
    """The config with its scenario ``SPEED_UP`` times faster: one camera frame
    per ``TICKS_PER_FRAME`` ticks, rotation and translation rates scaled."""
    s = cfg.scenario
    scenario = dataclasses.replace(
        s, sample_interval=TICK * TICKS_PER_FRAME, rotation_rate=s.rotation_rate * SPEED_UP,
        body_rate=s.body_rate * SPEED_UP, velocity=tuple(SPEED_UP * np.asarray(s.velocity)))
    return dataclasses.replace(cfg, scenario=scenario)


def pointing_step(robot: oc.RobotModel, q, target) -> np.ndarray:
    """One Gauss-Newton step putting ``target`` (base frame of ``robot``) on
    the rig's optical axis (rig z): residual ``c_xy / c_z`` of the target in
    the rig frame; joint i is the left twist ``(z_i, o_i x z_i)``, so
    ``dc = -R^T (z_i x X + o_i x z_i) dq_i`` (the theta columns of the
    error Jacobian). Minimum-norm step (the arm is redundant for pointing)."""
    n = robot.n
    T = robot.fk(q)
    R, p = T[:3, :3], T[:3, 3]
    c = R.T @ (target - p)
    r = c[:2] / c[2]
    Jt = robot.error_jacobian(q)[:, :n]
    Jc = -R.T @ (np.cross(Jt[:3].T, target).T + Jt[3:])
    Jr = (Jc[:2] - np.outer(r, Jc[2])) / c[2]
    return q - np.linalg.lstsq(Jr, r, rcond=None)[0]


def pointing_error(robot: oc.RobotModel, q, target) -> float:
    """Angle (rad) between the rig's optical axis and the direction to target."""
    T = robot.fk(q)
    v = target - T[:3, 3]
    axis = T[:3, 2]
    return float(np.arctan2(np.linalg.norm(np.cross(axis, v)), axis @ v))


@dataclasses.dataclass
class Controller:
    """One pointing controller: what it believes, where it is, where it last saw the object."""
    q: np.ndarray
    anchor: np.ndarray

    def target(self, believed: oc.RobotModel, true: oc.RobotModel, X_true) -> np.ndarray:
        """The object as located from the anchor configuration through the
        believed kinematics: ``T_believed(anchor) T_true(anchor)^-1 X``."""
        Tb, Tt = believed.fk(self.anchor), true.fk(self.anchor)
        X_rig = Tt[:3, :3].T @ (X_true - Tt[:3, 3])
        return Tb[:3, :3] @ X_rig + Tb[:3, 3]


class PointingLoop:
    """The simulated loop: world, calibrator, two controllers, the random streams."""

    def __init__(self, world, cfg: oc.Config, seed: int):
        self.world, s = world, world.scenario
        self.cal = oc.Calibrator(world.setup, cfg)
        # what is alive now (the calibrator's loaded kernels among it) leaves
        # the garbage collector's view: its full collections, which would
        # walk all of it inside some step, no longer do (docs/performance.md)
        gc.freeze()
        self.rng = np.random.default_rng(seed)
        self.half = 0.5 * s.image_width * (1 - s.image_margin)
        self.step_us: list[float] = []

    def object_points(self, t) -> np.ndarray:
        pose = self.world.object_pose(t)
        return self.world.setup.object_points @ pose[:3, :3].T + pose[:3, 3]

    def viewpoint(self, t) -> np.ndarray:
        s, w = self.world.scenario, self.world
        return aim(w.true_robot, w.setup.rig, self.object_points(t), self.rng,
                   depth_min=s.depth_min, depth_max=s.depth_max, half_width=self.half,
                   joint_range=s.joint_range)

    def camera_frame(self, t, q) -> oc.Sample:
        uv = noise_free_images(self.world, t, q)
        uv = uv + self.world.setup.rig.image_sigma * self.rng.standard_normal(uv.shape)
        return oc.Sample(t, q.copy(), uv[0], uv[1])

    def run(self, frames: int):
        """Yield per frame window ``(t, estimate, nominal errors, corrected errors)``."""
        true, nominal = self.world.true_robot, self.world.setup.robot
        q0 = self.viewpoint(0.0)
        ctl = {"nominal": Controller(q0.copy(), q0.copy()),
               "corrected": Controller(q0.copy(), q0.copy())}
        for k in range(frames):
            t0 = k * TICK * TICKS_PER_FRAME
            view = self.viewpoint(t0)
            snap = self.cal.latest()
            believed = {"nominal": nominal,
                        "corrected": nominal if snap is None else snap.corrected_robot}
            for c in ctl.values():
                c.q = view.copy()
            errs = {name: [] for name in ctl}
            for j in range(TICKS_PER_FRAME):
                t = t0 + j * TICK
                X = self.object_points(t).mean(axis=0)
                for name, c in ctl.items():
                    c.q = pointing_step(believed[name], c.q, c.target(believed[name], true, X))
                    errs[name].append(pointing_error(true, c.q, X))
            # the camera frame, taken where the live (corrected) controller points
            frame = self.camera_frame(t, ctl["corrected"].q)
            started = time.perf_counter()
            est = self.cal.step(frame)
            self.step_us.append(1e6 * (time.perf_counter() - started))
            for c in ctl.values():
                c.anchor = c.q.copy()
            yield t, est, np.array(errs["nominal"]), np.array(errs["corrected"])


def main(argv=None) -> int:
    here = Path(__file__).resolve().parent
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default=str(here / "paper.toml"))
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    cfg = sped_up(oc.load_config(args.config))
    loop = PointingLoop(build_world(cfg.scenario), cfg, args.seed)
    frames = round(args.seconds / (TICK * TICKS_PER_FRAME))
    print(f"1 kHz pointing loop, camera at 10 Hz, {args.seconds:g} s; pointing error = angle "
          "between the true optical axis and the object (median over each second, mrad)")
    print(f"{'t s':>5} {'frames':>6} {'stage':>12} {'nominal':>9} {'corrected':>9}")
    nom, cor = [], []
    for k, (t, est, e_nom, e_cor) in enumerate(loop.run(frames), start=1):
        # the first ticks of a window converge from the new viewpoint; judge the settled ones
        nom.append(e_nom[10:])
        cor.append(e_cor[10:])
        if k % 10 == 0:
            print(f"{t:5.1f} {est.frames_used:>6} {est.stage:>12} "
                  f"{1e3 * np.median(np.concatenate(nom)):9.3f} "
                  f"{1e3 * np.median(np.concatenate(cor)):9.3f}")
            nom, cor = [], []
    us = np.array(loop.step_us[loop.cal.cfg.refit_until + 10:])
    if us.size:
        print(f"Calibrator.step inside the loop (after the early window): median "
              f"{np.median(us):.0f} us, max {us.max():.0f} us of the {1e3 * TICK:g} ms tick")
    return 0


if __name__ == "__main__":
    sys.exit(main())
