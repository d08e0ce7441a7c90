"""Active pose selection against uniformly random feasible poses: how many
frames the configurations ``Calibrator.suggest`` picks need to carry the
information random ones carry, and what a suggestion costs.

    python -m benchmarks.active [--setups ARM:RIG ...] [--seeds 3] [--first-seed 0]
        [--targets 30 60 100] [--candidates K] [--criterion trace|information]
        [--pixel-margin M] [--cost-candidates 2000] [--workers N]

A setup is ``ARM:RIG``: ARM ``paper_arm``, ``puma560`` or ``panda``; RIG

- ``stereo``: the arm's demo config (``demos/paper.toml``, ``puma560.toml``,
  ``panda.toml``): the image-plane stereo rig, the object rotating (Kay's
  setting), each candidate a configuration aimed at the object's pose of
  that frame so that every point lies inside both images;
- ``pixels``: the same with two pixel cameras whose usable view is
  narrowed to ``1 - --pixel-margin`` of the half image (every marker must
  stay inside it, which leaves the arm a thinner set of views);
- ``position``: a position device (:mod:`onlinecal_sim.devices`, 0.1 mm
  noise, lengths in the arm's unit), candidates uniform in +/-1.2 rad.

Both runs of a seed come from the simulator's ``[scenario] poses``: under
``"random"`` each frame is one random feasible configuration (the
scenario's schedule), under ``"active"`` the one the calibrator, stepped
with every frame so far, picks from ``--candidates`` such configurations
drawn for that frame under ``--criterion`` (``[scenario] pose_criterion``;
:func:`onlinecal_sim.stream.suggested`; a camera setup takes the first
candidate for its first ``planning.MIN_BUFFERED`` frames). The figure's
criterion is the
Cramér-Rao trace of the parameters the random run's calibrator estimates,
at the truth, each normalised by its prior 1-sigma: ``sum (crlb_i /
prior_i)^2`` (a camera setup's object motion a nuisance). For each target
N the figure is the number of active frames that reaches the trace the
random frames reach at N.

The NEES of the active runs' final estimates (against the truth in the
estimator's gauge) checks that choosing the poses does not bias them. A
camera setup also counts the candidates its suggestions found infeasible,
by reason (``Suggestion.infeasible``).
Device setups also time one ``suggest`` over ``--cost-candidates``
configurations on the active run's final calibrator, as a multiple of that
run's median steady ``step()`` (the frames after the first fit, replayed).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import Counter
from dataclasses import dataclass
from functools import partial

import numpy as np

import onlinecal as oc
from onlinecal.estimators.batch import BatchProblem, crlb_history
from onlinecal.model.config import POSE_CRITERIA
from onlinecal_sim.devices import DeviceScenario, build_device_world, device_bound
from onlinecal_sim.scenario import build_world, demo_config
from onlinecal_sim.stream import stream
from onlinecal_sim.study import (
    Executor,
    add_executor_arguments,
    nees_band,
    true_motion_point,
    truth_for,
)

ARMS = {"paper_arm": "paper", "puma560": "puma560", "panda": "panda"}
#: the device scenario's lengths (metres) in the arm's unit
UNIT = {"paper_arm": 1e3, "puma560": 1e3, "panda": 1.0}
DEFAULT_SETUPS = tuple(f"{arm}:{rig}" for arm in ARMS for rig in ("stereo", "pixels", "position"))


@dataclass(frozen=True)
class Options:
    targets: tuple
    candidates: int
    pixel_margin: float
    cost_candidates: int
    criterion: str = "trace"


@dataclass(frozen=True)
class Run:
    """One run: its frames, the calibrator after them, the world that made
    them, (devices) the replayed steps' times and (active camera runs) the
    infeasible candidates of all its suggestions by reason."""
    frames: list
    cal: oc.Calibrator
    world: object
    steps: np.ndarray | None = None
    infeasible: Counter = dataclasses.field(default_factory=Counter)


def normalised(std: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """``sum (std_i / prior_i)^2`` over axis 0; inf where a std is not finite."""
    t = np.sum((std / prior[:, None]) ** 2, axis=0)
    return np.where(np.isfinite(t), t, np.inf)


class CameraCase:
    """A camera setup: the arm's demo config, stereo or narrowed pixel cameras."""

    def __init__(self, arm: str, rig: str, opts: Options):
        self.cfg = demo_config(ARMS[arm])
        changes = dict(samples=max(opts.targets), pose_candidates=opts.candidates,
                       pose_criterion=opts.criterion)
        if rig == "pixels":
            changes.update(pixel_cameras=2, image_margin=opts.pixel_margin)
        self.scenario = dataclasses.replace(self.cfg.scenario, **changes)

    def run(self, seed: int, poses: str) -> Run:
        world = build_world(dataclasses.replace(self.scenario, seed=seed, poses=poses))
        cal = oc.Calibrator(world.setup, self.cfg)
        infeasible = Counter()

        def count(k, pool, pick):
            if pick is not None:
                infeasible.update(pick.infeasible)

        frames = list(stream(world, planner=cal, on_pick=count))
        return Run(frames, cal, world, infeasible=infeasible)

    @staticmethod
    def estimated(cal) -> list:
        return [n for n, v in cal.latest().link_std.items() if v is not None]

    def traces(self, base: Run, frames, counts) -> np.ndarray:
        """(len(counts),) the criterion after each count of ``frames``."""
        names = self.estimated(base.cal)
        truth = truth_for(base.world, [n for n in base.cal.params.names if n not in names])
        hist = crlb_history(BatchProblem(base.world.setup, frames),
                            true_motion_point(base.world), truth.errors, counts)
        std = np.array([hist[n] if hist[n] is not None else np.full(len(counts), np.nan)
                        for n in names])
        prior = dict(zip(base.cal.params.names, base.cal.params.prior_std(base.cal.cfg)))
        return normalised(std, np.array([prior[n] for n in names]))

    def nees(self, run: Run) -> float:
        names = self.estimated(run.cal)
        truth = truth_for(run.world, [n for n in run.cal.params.names if n not in names])
        est = run.cal.latest()
        e = np.array([est.link_errors[n] for n in names]) - truth.vector(names)
        return float(e @ np.linalg.solve(run.cal.link_covariance(names), e))


class DeviceCase:
    """A position device on the arm (lengths scaled to its unit)."""

    def __init__(self, arm: str, rig: str, opts: Options):
        u = UNIT[arm]
        self.scenario = DeviceScenario(
            robot=arm, kind="position", samples=max(opts.targets), sigma_position=1e-4 * u,
            error_length=1e-3 * u, pose_length=0.01 * u, on_flange=(0.05 * u, 0.01 * u, 0.15 * u),
            in_world=(0.6 * u, -0.5 * u, 0.0), pose_candidates=opts.candidates,
            pose_criterion=opts.criterion)

    def run(self, seed: int, poses: str) -> Run:
        world = build_device_world(dataclasses.replace(self.scenario, seed=seed, poses=poses))
        cal, frames, steps = oc.Calibrator(world.setup), world.frames(), []
        for f in frames:
            t0 = time.perf_counter()
            cal.step(f)
            steps.append(time.perf_counter() - t0)
        return Run(frames, cal, world, np.array(steps))

    @staticmethod
    def estimated(cal) -> list:
        return list(cal.filter.active)

    def traces(self, base: Run, frames, counts) -> np.ndarray:
        f, world = base.cal.filter, base.world
        out = []
        for n in counts:
            if n * world.setup.meas_dim < f.active.size:
                out.append(np.full(f.active.size, np.inf))
                continue
            try:
                with np.errstate(invalid="raise"):
                    out.append(device_bound(world, frames[:n], f.active))
            except (np.linalg.LinAlgError, FloatingPointError):
                out.append(np.full(f.active.size, np.inf))
        return normalised(np.array(out).T, f.prior_std[f.active])

    @staticmethod
    def nees(run: Run) -> float:
        f = run.cal.filter
        e = f.e[f.active] - run.world.gauge_errors[f.active]
        return float(e @ np.linalg.solve(f.P, e))

    @staticmethod
    def cost(run: Run, candidates: int, seed: int) -> dict:
        """One ``suggest`` over ``candidates`` random configurations against the steady step."""
        s = run.world.scenario
        pool = np.random.default_rng((seed, 2)).uniform(
            -s.joint_range, s.joint_range, (candidates, run.world.setup.robot.n))
        t0 = time.perf_counter()
        run.cal.suggest(pool, k=1)
        took = time.perf_counter() - t0
        steady = float(np.median(run.steps[run.cal.filter.identify_after:]))
        return {"suggest_ms": 1e3 * took, "step_ms": 1e3 * steady, "in_steps": took / steady}


def study(opts: Options, task) -> dict:
    """One seed of one setup: the active frames to each target's trace, the NEES."""
    setup, seed = task
    arm, rig = setup.split(":")
    case = (DeviceCase if rig == "position" else CameraCase)(arm, rig, opts)
    base, act = case.run(seed, "random"), case.run(seed, "active")
    if case.estimated(base.cal) != case.estimated(act.cal):
        raise RuntimeError(f"{setup} seed {seed}: the active and the random run estimate "
                           "different parameters")
    goal = dict(zip(opts.targets, case.traces(base, base.frames, opts.targets)))
    trace = case.traces(base, act.frames, range(1, len(act.frames) + 1))
    reached = {N: next((j + 1 for j, v in enumerate(trace) if v <= goal[N]), None)
               for N in opts.targets}
    out = {"setup": setup, "seed": seed, "reached": reached, "nees": case.nees(act),
           "k": len(case.estimated(act.cal))}
    if rig != "position":
        out["infeasible"] = dict(act.infeasible)
    if rig == "position" and opts.cost_candidates:
        out["cost"] = case.cost(act, opts.cost_candidates, seed)
    return out


def report(setup: str, rows: list, opts: Options) -> None:
    """Print one setup's table rows, NEES and (devices) the suggestion's cost."""
    print(f"{setup}: {rows[0]['k']} estimated parameters, {opts.candidates} candidates a "
          f"frame, criterion {opts.criterion}, {len(rows)} seeds "
          f"({min(r['seed'] for r in rows)}-{max(r['seed'] for r in rows)})")
    for N in opts.targets:
        got = [r["reached"][N] for r in rows]
        done = [g for g in got if g is not None]
        ratio = f"median {np.median(done):.0f}, N / median {N / np.median(done):.2f}" \
            if len(done) == len(got) else f"not reached by {len(got) - len(done)} seeds"
        print(f"  random N={N:3d}: active frames {min(done, default=0)}-"
              f"{max(done, default=0)} ({ratio})")
    for r in rows:
        frames = ", ".join(str(r["reached"][N]) for N in opts.targets)
        print(f"  seed {r['seed']}: active frames {frames}, NEES {r['nees']:.1f}")
    if "infeasible" in rows[0]:
        infeasible = sum((Counter(r["infeasible"]) for r in rows), Counter())
        print(f"  infeasible candidates over all suggestions: {dict(infeasible) or 'none'}")
    lo, hi = nees_band(len(rows), rows[0]["k"])
    print(f"  NEES of the active runs' final estimates: mean "
          f"{np.mean([r['nees'] for r in rows]):.1f}, 95% band [{lo:.1f}, {hi:.1f}]")
    if "cost" in rows[0]:
        c = np.array([[r["cost"]["suggest_ms"], r["cost"]["step_ms"], r["cost"]["in_steps"]]
                      for r in rows])
        print(f"  suggest over {opts.cost_candidates}: {np.median(c[:, 0]):.1f} ms, steady "
              f"step {np.median(c[:, 1]):.2f} ms: {np.median(c[:, 2]):.0f} steps (per seed "
              f"{', '.join(f'{v:.0f}' for v in c[:, 2])})")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--setups", nargs="+", default=list(DEFAULT_SETUPS),
                    choices=DEFAULT_SETUPS, metavar="ARM:RIG")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first-seed", type=int, default=0, help="seeds run from this one")
    ap.add_argument("--targets", type=int, nargs="+", default=[30, 60, 100])
    ap.add_argument("--candidates", type=int, default=30,
                    help="candidate configurations per frame (default 30)")
    ap.add_argument("--criterion", choices=POSE_CRITERIA, default="trace",
                    help="what an active pick maximises (default trace)")
    ap.add_argument("--pixel-margin", type=float, default=0.4,
                    help="pixel setups: the image margin, a fraction of the half image")
    ap.add_argument("--cost-candidates", type=int, default=2000,
                    help="device setups: candidates of the timed suggestion (0: none)")
    add_executor_arguments(ap)
    a = ap.parse_args(argv)
    opts = Options(tuple(a.targets), a.candidates, a.pixel_margin, a.cost_candidates,
                   a.criterion)
    tasks = [(s, seed) for s in a.setups
             for seed in range(a.first_seed, a.first_seed + a.seeds)]
    rows = Executor.from_args(a).map(partial(study, opts), tasks)
    for s in a.setups:
        report(s, [r for r in rows if r["setup"] == s], opts)


if __name__ == "__main__":
    main()
