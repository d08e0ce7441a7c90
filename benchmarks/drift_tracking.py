"""A warming-up arm tracked by the full estimator with its process noise
fitted online (``[filter.process_noise] link_angle = link_length =
"auto"``), against a stale batch calibration, a sliding-window batch refit
and the filter without process noise.

    python -m benchmarks.drift_tracking [--seeds 20] [--frames 2000]
                                        [--scenarios paper,puma560,panda] [--stale 200]
                                        [--window 200] [--steady-seeds 20] [--workers N]

The demo config of each arm (stereo, 0.5 px, one frame a second) with a
warm-up (``[scenario.drift] warmup``, ``warmup_time`` ``WARMUP_TIME``): every
joint offset but the first moves by ``OFFSET_DEG`` (alternating signs: the
zero offsets of harmonic drives) and every non-zero a and d but the base's
grows by ``EXPANSION`` of its length (12 um per metre per kelvin over 20 K).
Per noise seed, on the same schedule: the NEES of the link errors against
the moving truth in the estimator's gauge (the base four pinned: exact;
further pinned ones: the closest equivalent arm of the true arm at that
time, ``onlinecal_sim.scenario.equivalent_errors``) at the end of each
200-frame block, its mean over the seeds against the two-sided 95% band;
and at the last frame the tool-position error (RMS over
:func:`onlinecal.estimate.tool_test_set` of the rig origin's distance from
the true arm's) of the online estimate, of the batch fit of the first
``--stale`` frames kept fixed, of the batch fit of the last ``--window``
frames (both started at the truth in the filter's gauge, the parameters
it pins held there), and of the filter with zero process noise.

Every run has the change test off (``[filter] change_probability = 0``,
:func:`study_config`): the study measures the fitted noise alone.

Steady study (``--steady-seeds``): the arm without drift, N = 200 frames,
``"auto"`` against zero process noise: RMS over seeds and parameters of
error / Cramér-Rao bound.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from functools import partial

import numpy as np

import onlinecal as oc
from onlinecal.estimate import tool_test_set
from onlinecal.estimators.batch import BatchProblem, GaugeOptions, calibrate_batch
from onlinecal.model.parameters import ParameterSet
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.scenario import BASE_PARAMETERS, equivalent_errors
from onlinecal_sim.study import (
    SERIAL,
    Executor,
    add_executor_arguments,
    bound,
    nees_band,
    online_runs,
    true_motion_point,
    truth_for,
)

WARMUP_TIME = 600.0            # s
OFFSET_DEG = 0.03
EXPANSION = 2.4e-4
BLOCK = 200


def auto(filter_cfg: oc.FilterConfig) -> oc.FilterConfig:
    return dataclasses.replace(filter_cfg, q_link_angle="auto", q_link_length="auto")


def study_config(name: str) -> oc.Config:
    """The demo config ``name`` with the change test off (module doc: a
    drift is a run of small jumps, which the test would model one by one)."""
    cfg = demo_config(name)
    return dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter,
                                                               change_probability=0.0))


def drifting_world(name: str, frames: int):
    """The demo config ``name`` warming up (module doc), and its config."""
    cfg = study_config(name)
    robot = build_world(cfg.scenario).setup.robot
    warm = {f"theta{i}": np.radians(OFFSET_DEG) * (-1) ** i for i in range(2, robot.n + 1)}
    for kind, values, first in (("a", robot.a, 0), ("d", robot.d, 1)):
        for i, v in enumerate(values):
            if v and f"{kind}{i + first}" not in BASE_PARAMETERS:
                warm[f"{kind}{i + first}"] = EXPANSION * abs(v)
    sc = dataclasses.replace(cfg.scenario, samples=frames, drift_warmup=warm,
                             warmup_time=WARMUP_TIME)
    return build_world(sc), cfg


def filter_run(world, cfg, frames) -> dict:
    """Per block end (1-based frame count) ``(names, estimate, covariance)``
    of the identifiable link errors, and the last estimate's errors by name."""
    cal = oc.Calibrator(world.setup, cfg)
    out = {}
    for k, s in enumerate(frames, start=1):
        est = cal.step(s)
        if k % BLOCK == 0 and cal.motion_point() is not None:
            names = tuple(n for n in cal.params.names if est.identifiable[n])
            out[k] = (names, np.array([est.link_errors[n] for n in names]),
                      cal.link_covariance(names))
    return {"blocks": out, "last": dict(cal.latest().link_errors)}


def batch_errors(world, frames, truth_at) -> tuple[dict, tuple]:
    """The batch fit of ``frames`` started at the truth of the first one
    (``truth_at(t)``, the pinned parameters held there): its errors and the
    parameters its rank test pinned."""
    t = frames[0].t
    fit = calibrate_batch(BatchProblem(world.setup, frames), true_motion_point(world, t),
                          truth_at(t), GaugeOptions())
    return dict(fit.errors), tuple(n for n, s in fit.std.items() if s is None)


def seed_task(name: str, frames_n: int, stale: int, window: int, seed: int) -> dict:
    world, cfg = drifting_world(name, frames_n)
    frames = list(stream(world, noise_seed=seed))
    out = {"auto": filter_run(world, auto(cfg.filter), frames),
           "zero": filter_run(world, cfg.filter, frames)}
    names = out["auto"]["blocks"][max(out["auto"]["blocks"])][0]
    start = partial(gauge_truth, world, pinned_of(world, names))
    out.update(stale=batch_errors(world, frames[:stale], start),
               window=batch_errors(world, frames[-window:], start))
    return out


def pinned_of(world, names) -> tuple:
    """The link errors not in ``names`` (the identifiable ones)."""
    return tuple(n for n in world.setup.robot.parameter_names if n not in names)


def exact_truth(world, t: float) -> dict:
    """The true errors at ``t`` with the base four at 0 (their gauge)."""
    names = world.setup.robot.parameter_names
    truth = dict(zip(names, world.truth_errors(t)[0, :len(names)].tolist()))
    return {**truth, **dict.fromkeys(BASE_PARAMETERS, 0.0)}


def gauge_truth(world, pinned, t: float) -> dict:
    """The truth at ``t`` in the gauge that pins ``pinned`` (module doc)."""
    if set(pinned) == set(BASE_PARAMETERS):
        return exact_truth(world, t)
    params = ParameterSet(world.setup.robot)
    return dict(zip(params.names, equivalent_errors(params, world.robot_at(t), pinned)))


def tool_error(params: ParameterSet, errors: dict, truth: dict) -> float:
    """RMS over the tool test set of the rig origin's distance between two arms."""
    Q = tool_test_set(params.robot)
    a = params.model(params.vector(errors)).fk(Q)[:, :3, 3]
    b = params.model(params.vector(truth)).fk(Q)[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def drift_study(name: str, seeds: int, frames_n: int, stale: int, window: int,
                executor: Executor) -> None:
    t0 = time.time()
    runs = executor.map(partial(seed_task, name, frames_n, stale, window), range(seeds))
    world, _ = drifting_world(name, frames_n)
    params = ParameterSet(world.setup.robot)
    ends = sorted(runs[0]["auto"]["blocks"])
    names = runs[0]["auto"]["blocks"][ends[-1]][0]
    pinned = pinned_of(world, names)
    dt = world.scenario.sample_interval
    truths = {k: gauge_truth(world, pinned, (k - 1) * dt) for k in ends}
    print(f"\n== {name}: warm-up drift, {seeds} seeds x {frames_n} frames, {len(names)} "
          f"identifiable, pinned {pinned} ({time.time() - t0:.0f} s)")
    lo, hi = nees_band(seeds, len(names))
    for kind in ("auto", "zero"):
        line = []
        for k in ends:
            nees = []
            for r in runs:
                n, e, C = r[kind]["blocks"][k]
                err = e - np.array([truths[k][m] for m in n])
                nees.append(err @ np.linalg.solve(C, err))
            line.append(f"{np.mean(nees):.1f}")
        print(f"  mean NEES, {kind:>4}, at frames {ends}: {', '.join(line)} "
              f"(band {lo:.2f}-{hi:.2f})")
    end = truths[ends[-1]]
    tool = {kind: [tool_error(params, r[kind]["last"], end) for r in runs]
            for kind in ("auto", "zero")}
    tool.update({kind: [tool_error(params, r[kind][0], end) for r in runs]
                 for kind in ("stale", "window")})
    other = sum(set(r[k][1]) != set(pinned) for r in runs for k in ("stale", "window"))
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in tool.items()}
    print(f"  tool error at frame {frames_n} (RMS over seeds): auto {rms['auto']:.4g}, "
          f"zero process noise {rms['zero']:.4g}, stale batch of frames 1-{stale} "
          f"{rms['stale']:.4g}, batch of the last {window} {rms['window']:.4g}; "
          f"auto / stale {rms['auto'] / rms['stale']:.3f}, per seed max "
          f"{max(a / s for a, s in zip(tool['auto'], tool['stale'])):.3f}; batch fits "
          f"pinning other parameters: {other}")


def steady_study(name: str, seeds: int, executor: Executor) -> None:
    cfg = study_config(name)
    world = build_world(cfg.scenario)
    ratios = {}
    for kind, fc in (("zero", cfg.filter), ("auto", auto(cfg.filter))):
        out = online_runs(world, dataclasses.replace(cfg, filter=fc), 200, {200},
                          range(seeds), executor=executor)
        names = out[0].names
        params = out[0].calibrator.params
        truth = truth_for(world, [n for n in params.names if n not in names])
        crlb = bound(world, out[0].frames[:200], truth)
        z = np.array([(r.estimates[200] - truth.vector(names)) / [crlb[n] for n in names]
                      for r in out])
        per = np.sqrt(np.mean(z ** 2, axis=0))
        ratios[kind] = float(np.sqrt(np.mean(z ** 2)))
        rates = [r.calibrator.filter._process_noise for r in out]
        raised = sum(bool(f is not None and f.rates.any()) for f in rates)
        print(f"  steady {name}, {kind}: RMS(error / CRLB) at N = 200 over {seeds} seeds "
              f"and {len(names)} parameters {ratios[kind]:.4f} (per parameter max "
              f"{per.max():.3f}, median {np.median(per):.3f}); runs with a rate > 0 at "
              f"N = 200: {raised}")
    print(f"  steady {name}: auto / zero {ratios['auto'] / ratios['zero']:.4f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=20)
    p.add_argument("--frames", type=int, default=2000)
    p.add_argument("--scenarios", default="paper,puma560,panda")
    p.add_argument("--stale", type=int, default=200)
    p.add_argument("--window", type=int, default=200)
    p.add_argument("--steady-seeds", type=int, default=20)
    add_executor_arguments(p)
    args = p.parse_args(argv)
    executor = Executor.from_args(args) if (args.workers or args.ray is not None) else SERIAL
    for name in args.scenarios.split(","):
        if args.seeds:
            drift_study(name, args.seeds, args.frames, args.stale, args.window, executor)
        if args.steady_seeds:
            steady_study(name, args.steady_seeds, executor)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
