"""Active pose selection against uniformly random poses, and the cost of a
suggestion, for a position device on the panda.

    python -m benchmarks.active [--seeds 3] [--candidates 2000] [--targets 30 60]

Per seed (:mod:`onlinecal_sim.devices`, ``seed`` = the seed): the random
baseline measures the scenario's uniformly random configurations; the
active run starts a fresh ``oc.Calibrator`` and at every frame measures
the configuration ``Calibrator.suggest(pool, k=1)`` picks from one pool of
``--candidates`` uniformly random configurations, then steps it. The
criterion is the Cramér-Rao trace of the identifiable parameters (at the
truth, under the true noise), each normalised by its prior 1-sigma:
``sum (crlb_i / prior_i)^2``. For each target N the figure is the number
of active frames that reaches the trace random frames reach at N.

The NEES of the active runs' final estimates (against the truth in the
estimator's gauge) checks that choosing the poses does not bias them.

Cost: one ``suggest`` over the pool (k=1) on the calibrator after the
active run, as a multiple of the median steady ``step()`` of that run
(frames after the first fit).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import onlinecal as oc
from onlinecal_sim.devices import DeviceScenario, build_device_world, device_bound
from onlinecal_sim.study import nees_band


def normalised_trace(world, frames, active, prior_std) -> float:
    """``sum (crlb_i / prior_i)^2`` over ``active``; inf while the frames
    cannot determine them."""
    if len(frames) * world.setup.meas_dim < active.size:
        return float("inf")
    try:
        with np.errstate(invalid="raise"):
            bound = device_bound(world, frames, active)
    except (np.linalg.LinAlgError, FloatingPointError):
        return float("inf")
    return float(np.sum((bound / prior_std[active]) ** 2))


def active_run(world, pool, frames_max, rng):
    """The active frames, the calibrator after them and its step times."""
    cal = oc.Calibrator(world.setup)
    frames, steps = [], []
    for k in range(frames_max):
        i = cal.suggest(pool, k=1).indices[0]
        (f,) = world.measurements(pool[i:i + 1], [k * world.setup.sample_interval], rng)
        t0 = time.perf_counter()
        cal.step(f)
        steps.append(time.perf_counter() - t0)
        frames.append(f)
    return frames, cal, np.array(steps)


def study(seed: int, candidates: int, targets) -> dict:
    world = build_device_world(DeviceScenario(robot="panda", kind="position",
                                              samples=max(targets), seed=seed))
    random_frames = world.frames(0)
    cal = oc.Calibrator(world.setup)
    for f in random_frames:
        cal.step(f)
    if cal.filter.P is None:
        raise SystemExit(f"--targets: the largest must reach the first fit (frame "
                         f"{cal.filter.identify_after})")
    active = cal.filter.active
    prior_std = cal.filter.prior_std
    goal = {N: normalised_trace(world, random_frames[:N], active, prior_std) for N in targets}
    rng = np.random.default_rng((seed, 1))
    pool = rng.uniform(-world.scenario.joint_range, world.scenario.joint_range,
                       (candidates, world.setup.robot.n))
    frames, act_cal, steps = active_run(world, pool, max(targets), rng)
    if not np.array_equal(act_cal.filter.active, active):
        raise RuntimeError("the active and the random run pinned different parameters")
    trace = [normalised_trace(world, frames[:j], active, prior_std)
             for j in range(1, len(frames) + 1)]
    reached = {N: next((j + 1 for j, v in enumerate(trace) if v <= goal[N]), None)
               for N in targets}
    f = act_cal.filter
    error = f.e[active] - world.gauge_errors[active]
    t0 = time.perf_counter()
    act_cal.suggest(pool, k=1)
    suggest_s = time.perf_counter() - t0
    after = steps[act_cal.filter.identify_after:]
    steady = float(np.median(after)) if after.size else float("nan")   # none: no cost
    return {"seed": seed, "reached": reached, "goal": goal, "k": active.size,
            "suggest_ms": 1e3 * suggest_s, "step_ms": 1e3 * steady,
            "cost_in_steps": suggest_s / steady,
            "nees": float(error @ np.linalg.solve(f.P, error))}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--candidates", type=int, default=2000)
    ap.add_argument("--targets", type=int, nargs="+", default=[30, 60])
    a = ap.parse_args(argv)
    rows = [study(s, a.candidates, a.targets) for s in range(a.seeds)]
    print(f"panda, position device, {rows[0]['k']} identifiable parameters, "
          f"{a.candidates} candidates, {a.seeds} seeds")
    for N in a.targets:
        got = [r["reached"][N] for r in rows]
        shown = ", ".join("-" if g is None else str(g) for g in got)
        done = [g for g in got if g is not None]
        ratio = f"median {np.median(done):.0f}, {N / np.median(done):.2f}x fewer" \
            if len(done) == len(got) else "not reached by every seed"
        print(f"  random N={N:3d}: active frames to the same trace {shown} "
              f"({ratio})")
    lo, hi = nees_band(a.seeds, rows[0]["k"])
    print(f"  NEES of the active runs' final estimates: mean "
          f"{np.mean([r['nees'] for r in rows]):.1f}, 95% band [{lo:.1f}, {hi:.1f}]")
    cost = np.array([[r["suggest_ms"], r["step_ms"], r["cost_in_steps"]] for r in rows])
    print(f"  suggest over {a.candidates}: {np.median(cost[:, 0]):.1f} ms, steady step "
          f"{np.median(cost[:, 1]):.2f} ms: {np.median(cost[:, 2]):.0f} steps "
          f"(per seed {', '.join(f'{c:.0f}' for c in cost[:, 2])})")


if __name__ == "__main__":
    main()
