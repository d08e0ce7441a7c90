"""``onlinecal bench``: what one ``Calibrator.step`` costs.

    onlinecal bench [--frames N] [--runs R] [--long] [--batch-sizes 100,1000]
    python -m benchmarks.latency ...   (the same)

Per robot (the demos/ configs) and estimator: median and p99 of the step
latency over N timed frames after the early refitted window, and of the
whole run from frame 0 its slowest step (the frame it falls on, and its
ratio to the steady median) and p99 (with ``--urdf`` also the full
estimator with the arm written as a URDF, :func:`.urdf_arm.as_urdf`, on
the same frames: the compiled chain's ``JOINTS`` kind against ``MDH``);
the same for a
minimal hand-written numpy EKF of identical state and measurement
dimensions (the floor) and the ratio; the cost of re-solving the batch
maximum-likelihood fit (:func:`onlinecal.estimators.batch.calibrate_batch`) at a frame,
for N frames, against one online step; the visualisation overhead per step
(:func:`visualisation_cost`); the step latency when the thread sleeps
before each step (``--idle-ms``, :func:`idle_latency`); with ``--long``,
flatness over 100,000 steps (median of the last 10,000 against the first
10,000, resident-memory growth).

Run it as a control loop runs, at real-time priority (``chrt -f 10
onlinecal bench``): on a shared machine other processes otherwise preempt
it in scheduler time slices and the p99 measures them, not the step. At
that priority it rests 60 ms (untimed) before it builds each calibrator
(``RT_REST``): Linux stops a real-time task that never sleeps for 50 ms of
every second.

Lives in sim/ because it needs simulated frames (onlinecal never imports
sim/); registered as an ``onlinecal.commands`` entry point like ``simulate``.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import importlib.util
import os
import tempfile
import time
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.estimators.batch import BatchProblem, calibrate_batch

from .cli import bench_arguments
from .scenario import build_world, demo_config
from .stream import stream
from .urdf_arm import as_urdf

__all__ = ["floor_step", "idle_latency", "main", "rest_if_real_time",
           "step_latencies", "visualisation_cost"]

ROBOTS = {"paper_arm": "paper", "puma560": "puma560", "panda": "panda"}   # -> demos/*.toml
ESTIMATORS = ("full", "two_stage")
#: the full estimator on the robot's arm written as a URDF (``--urdf``)
URDF_ROW = "full_urdf"
WARMUP = 80          # frames past the full estimator's early window (50) and the two-stage
                     # switch's spread work (to ~70): the steady state is timed
ONLINE_STEPS = 50    # online steps timed at each batch size


def estimator_available(name: str) -> bool:
    return name == "full" or importlib.util.find_spec(f"onlinecal.estimators.{name}") is not None


#: Linux stops a real-time task (``chrt -f``) that has run
#: ``/proc/sys/kernel/sched_rt_runtime_us`` (0.95 s by default) of a second
#: for the rest of that second: a timed loop that never sleeps would put a
#: ~50 ms stall into one step a second. The bench rests ``RT_REST`` seconds
#: (untimed) before it builds each calibrator, whose run then ends well
#: inside the second, and every ``RT_WORK`` seconds of a run longer than
#: that (:func:`flatness`). Not inside a run: the step after a sleep runs
#: cold (:func:`idle_latency`).
RT_REST, RT_WORK = 0.06, 0.4
_rested = [time.perf_counter()]


def rest_if_real_time(after: float = 0.0) -> None:
    """Under a real-time scheduling policy, sleep ``RT_REST`` if ``after``
    seconds have passed since the last rest."""
    now = time.perf_counter()
    if now - _rested[0] >= after:
        if os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR):
            time.sleep(RT_REST)
        _rested[0] = time.perf_counter()


def step_latencies(cal: oc.Calibrator, frames, pause: float = 0.0) -> np.ndarray:
    """Seconds per ``cal.step`` for each frame (the garbage collector left on:
    a control loop would not switch it off either), with a sleep of
    ``pause`` seconds before each (untimed)."""
    out = np.empty(len(frames))
    clock = time.perf_counter
    for k, s in enumerate(frames):
        if pause:
            time.sleep(pause)
        t0 = clock()
        cal.step(s)
        out[k] = clock() - t0
    return out


def floor_step(x, P, F, Q, H, R, z, eye):
    """A minimal hand-written numpy EKF step (predict, update, Joseph form)
    with given Jacobians: the least any EKF of these dimensions must do."""
    x = F @ x
    P = F @ P @ F.T + Q
    PHt = P @ H.T
    S = H @ PHt + R
    K = np.linalg.solve(S, PHt.T).T
    x = x + K @ (z - H @ x)
    IKH = eye - K @ H
    P = IKH @ P @ IKH.T + K @ R @ K.T
    return x, 0.5 * (P + P.T)


def floor_latencies(n: int, m: int, steps: int, seed: int = 0) -> np.ndarray:
    """Seconds per :func:`floor_step` for state dimension n, measurement m."""
    rng = np.random.default_rng(seed)
    F = np.eye(n) + 1e-3 * rng.standard_normal((n, n))
    H = rng.standard_normal((m, n))
    A = rng.standard_normal((n, n))
    P = A @ A.T / n + np.eye(n)
    Q, R, eye = 1e-6 * np.eye(n), np.eye(m), np.eye(n)
    x = rng.standard_normal(n)
    zs = rng.standard_normal((steps, m))
    out = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        t0 = clock()
        x, P = floor_step(x, P, F, Q, H, R, zs[k], eye)
        out[k] = clock() - t0
    return out


def visualisation_cost(cfg: oc.Config, samples: int, every: int = 1) -> dict:
    """What recording a run for Rerun (``onlinecal.viz.recorder.Recorder``, to
    a real .rrd in a temporary directory) adds to the steps, in microseconds:
    ``step_median``/``step_p99`` of the calibrator, ``record_median``/
    ``record_p99`` of the recorder per frame, ``finish`` (its last flush), and
    ``overhead`` = recorder total / calibrator total. Frames are simulated
    beforehand, so the simulator is not timed."""
    from onlinecal.viz.recorder import Recorder, open_recording

    world = build_world(cfg.scenario)
    frames = list(stream(world, samples=samples))
    rest_if_real_time()
    cal = oc.Calibrator(world.setup, cfg)
    with tempfile.TemporaryDirectory(prefix="onlinecal-bench-") as tmp:
        rec = open_recording(Path(tmp) / "bench.rrd")
        recorder = Recorder(world.setup, rec, truth=world.truth()["link_errors"],
                            true_motion=world.truth()["motion"], every=every)
        step, record = np.empty(samples), np.empty(samples)
        for k, s in enumerate(frames):
            t0 = time.perf_counter()
            est = cal.step(s)
            t1 = time.perf_counter()
            recorder.step(k, s, est, cal)
            t2 = time.perf_counter()
            step[k], record[k] = t1 - t0, t2 - t1
        t0 = time.perf_counter()
        recorder.finish()
        finish = time.perf_counter() - t0
        rec.disconnect()
    us = 1e6
    return {"samples": samples, "every": every,
            "step_median": float(np.median(step) * us),
            "step_p99": float(np.quantile(step, 0.99) * us),
            "record_median": float(np.median(record) * us),
            "record_p99": float(np.quantile(record, 0.99) * us), "finish": finish * us,
            "overhead": float((record.sum() + finish) / step.sum())}


def idle_latency(idle: float, steps: int = 150, robot: str = "paper_arm") -> dict:
    """``{estimator: {"idle": us, "warm": us}}``: the median step latency
    when the thread sleeps ``idle`` seconds before each step, as a control
    loop's thread sleeps between its ticks, and of the same steps back to
    back. An idle core loses its caches to other work (on a virtual machine,
    to other guests) and may wake at a lower clock: the first microseconds
    after a sleep run cold."""
    world = build_world(_config(robot, "full").scenario)
    frames = list(stream(world, samples=WARMUP + steps))
    return {est: {label: _us(np.median(step_latencies(_warmed_up(world, frames, robot, est)[0],
                                                      frames[WARMUP:], pause)))
                  for label, pause in (("warm", 0.0), ("idle", idle))}
            for est in ESTIMATORS if estimator_available(est)}


def _config(robot: str, estimator: str) -> oc.Config:
    cfg = demo_config(ROBOTS[robot])
    return dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, estimator=estimator))


def _us(seconds) -> float:
    return 1e6 * float(seconds)


def _warmed_up(world, frames, robot: str, estimator: str) -> tuple[oc.Calibrator, np.ndarray]:
    """A new calibrator of ``robot``'s demo config past the first ``WARMUP``
    frames, and the latencies of those first steps (frame 0 on)."""
    rest_if_real_time()
    cal = oc.Calibrator(world.setup, _config(robot, estimator))
    return cal, step_latencies(cal, frames[:WARMUP])


def _timed_run(world, frames, robot: str, estimator: str):
    """One run: the step latencies after the warm-up, the floor's of the
    same dimensions right after them, the calibrator, and the latencies of
    the warm-up steps before them."""
    cal, first = _warmed_up(world, frames, robot, estimator)
    gc.collect()
    t = step_latencies(cal, frames[WARMUP:])
    return t, floor_latencies(cal.state_dim, cal.meas_dim, t.size), cal, first


def latency_table(frames_timed: int, runs: int, robots, estimators) -> list[dict]:
    """One row per robot x estimator: medians over ``runs`` of the per-run
    median and p99, and the floor measured in the same runs."""
    rows = []
    for robot in robots:
        world = build_world(_config(robot, "full").scenario)
        frames = list(stream(world, samples=WARMUP + frames_timed))
        rows += _robot_rows(robot, world, frames, runs, estimators)
    return rows


def _robot_rows(robot: str, world, frames, runs: int, estimators) -> list[dict]:
    """:func:`latency_table`'s rows of one robot, the estimators' runs
    interleaved (run 1 of each, then run 2, ...)."""
    out = {est: [] for est in estimators}
    failed = {}
    with tempfile.TemporaryDirectory() as folder:
        worlds = {est: (world, est) for est in estimators}
        if URDF_ROW in estimators:
            worlds[URDF_ROW] = (dataclasses.replace(world, setup=as_urdf(world.setup,
                                                                         Path(folder))), "full")
        for est, (_, name) in worlds.items():
            if not estimator_available(name):
                failed[est] = "estimator not available in this build"
        for _ in range(runs):
            for est, (w, name) in worlds.items():
                if est in failed:
                    continue
                try:
                    out[est].append(_timed_run(w, frames, robot, name))
                except Exception as e:      # a harness: report a broken estimator, go on
                    failed[est] = f"failed: {type(e).__name__}: {e}"
    return [{"robot": robot, "estimator": est, "error": failed[est]} if est in failed
            else _summary({"robot": robot, "estimator": est}, out[est]) for est in estimators]


def _summary(row: dict, out) -> dict:
    """A row from its runs' ``(latencies, floor, calibrator, first)``."""
    med = [np.median(t) for t, _, _, _ in out]
    p99 = [np.percentile(t, 99) for t, _, _, _ in out]
    fl_med = [np.median(fl) for _, fl, _, _ in out]
    fl_p99 = [np.percentile(fl, 99) for _, fl, _, _ in out]
    whole = [np.concatenate([first, t]) for t, _, _, first in out]
    slowest = [w.max() for w in whole]
    typical = whole[int(np.argsort(slowest)[len(slowest) // 2])]   # the median run
    cal = out[-1][2]
    return row | {
        "state_dim": cal.state_dim, "meas_dim": cal.meas_dim,
        "median_us": _us(np.median(med)), "p99_us": _us(np.median(p99)),
        "p99_over_median": float(np.median(np.divide(p99, med))),
        "floor_median_us": _us(np.median(fl_med)), "floor_p99_us": _us(np.median(fl_p99)),
        "ratio_to_floor": float(np.median(np.divide(med, fl_med))),
        "runs_median_us": [round(_us(v), 1) for v in med],
        # the whole run, frame 0 on (the early window's fits and the
        # two-stage switch included), in the same runs
        "run_max_us": _us(np.median(slowest)),
        "run_max_frame": int(np.argmax(typical)),
        "run_p99_us": _us(np.median([np.percentile(w, 99) for w in whole])),
        "run_max_over_median": float(np.median(np.divide(slowest, med)))}


def batch_table(sizes, robot: str = "paper_arm") -> list[dict]:
    """Re-solving the batch ML fit over N frames (warm-started at the online
    estimate, as a re-solve at every frame would be) against one online step
    at the same N (the median of the next ``ONLINE_STEPS`` steps)."""
    world = build_world(_config(robot, "full").scenario)
    frames = list(stream(world, samples=max(sizes) + ONLINE_STEPS))
    cal = oc.Calibrator(world.setup, _config(robot, "full"))
    rows, done = [], 0
    for N in sorted(sizes):
        for s in frames[done:N]:
            cal.step(s)
        ref, errors = cal.motion_point(), cal.latest().link_errors
        t0 = time.perf_counter()
        calibrate_batch(BatchProblem(world.setup, frames[:N]), ref, errors)
        batch = time.perf_counter() - t0
        online = np.median(step_latencies(cal, frames[N:N + ONLINE_STEPS]))
        done = N + ONLINE_STEPS
        rows.append({"robot": robot, "N": N, "batch_s": batch, "online_us": _us(online),
                     "speedup": batch / online})
    return rows


def _rss_bytes() -> int:
    """Resident set size now (Linux ``/proc/self/statm``)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def flatness(steps: int = 100_000, window: int = 10_000) -> dict:
    """Median step of the first and last ``window`` of ``steps`` on the paper
    arm, and the resident-memory growth between them. The object spins at
    5 deg/s about a fixed axis without translating, so it is periodic with
    72 frames: one simulated period replayed with increasing time stamps is
    valid data for any number of steps."""
    cfg = _config("paper_arm", "full")
    scenario = dataclasses.replace(cfg.scenario, velocity=(0.0, 0.0, 0.0))
    world = build_world(scenario)
    period = round(2 * np.pi / scenario.rotation_rate / scenario.sample_interval)
    base = list(stream(world, samples=period))
    dt = scenario.sample_interval

    def frame(k):
        s = base[k % period]
        return oc.Sample(k * dt, s.q, s.uv_left, s.uv_right)

    rest_if_real_time()
    cal = oc.Calibrator(world.setup, cfg)
    for k in range(WARMUP):
        cal.step(frame(k))
    gc.collect()
    rss0 = _rss_bytes()
    t = np.empty(steps)
    clock = time.perf_counter
    for k in range(steps):
        s = frame(WARMUP + k)
        rest_if_real_time(RT_WORK)
        t0 = clock()
        cal.step(s)
        t[k] = clock() - t0
    gc.collect()
    rss1 = _rss_bytes()
    first, last = np.median(t[:window]), np.median(t[-window:])
    return {"steps": steps, "first_median_us": _us(first), "last_median_us": _us(last),
            "change": float(last / first - 1), "rss_growth_mb": (rss1 - rss0) / 2 ** 20,
            "rejected": sum(cal.rejected.values())}


def print_report(lat, batch, vis, flat, idle=None, idle_ms: float = 0.0) -> None:
    print(f"step latency after {WARMUP} warm-up frames (medians over runs; floor = "
          "hand-written numpy EKF of the same dimensions, same run); whole run = every step "
          "from frame 0: its slowest step, at which frame, and its p99")
    print(f"{'robot':>10} {'estimator':>10} {'dims':>7} {'median us':>10} {'p99 us':>8} "
          f"{'p99/med':>7} {'floor us':>9} {'floor p99':>9} {'ratio':>6} "
          f"{'run max us':>10} {'frame':>5} {'max/med':>8} {'run p99 us':>10}")
    for r in lat:
        if "error" in r:
            print(f"{r['robot']:>10} {r['estimator']:>10}   {r['error']}")
            continue
        print(f"{r['robot']:>10} {r['estimator']:>10} {r['state_dim']:>3}x{r['meas_dim']:<3} "
              f"{r['median_us']:>10.1f} {r['p99_us']:>8.1f} {r['p99_over_median']:>7.2f} "
              f"{r['floor_median_us']:>9.1f} {r['floor_p99_us']:>9.1f} "
              f"{r['ratio_to_floor']:>6.2f} {r['run_max_us']:>10.0f} {r['run_max_frame']:>5} "
              f"{r['run_max_over_median']:>8.0f} {r['run_p99_us']:>10.0f}   "
              f"runs {r['runs_median_us']}")
    steady = {(r["robot"], r["estimator"]): r["median_us"] for r in lat if "error" not in r}
    for (robot, est), us in steady.items():
        if est == URDF_ROW and (robot, "full") in steady:
            print(f"{robot:>10} URDF arm / its table: steady median "
                  f"{us / steady[robot, 'full']:.2f}x")
    if batch:
        print("\nre-solving the batch ML fit at a frame vs one online step")
        for b in batch:
            print(f"{b['robot']:>10}  N = {b['N']:>5}: batch {b['batch_s']:8.3f} s, online "
                  f"{b['online_us']:7.1f} us, speed-up {b['speedup']:,.0f}x")
    if vis:
        print(f"\nvisualisation overhead per step (paper_arm, {vis['samples']} frames, every "
              f"{vis['every']}): "
              f"recorder {vis['record_median']:.0f} us median per frame (p99 "
              f"{vis['record_p99']:.0f}), calibrator {vis['step_median']:.0f} us; recorder "
              f"total {100 * vis['overhead']:.1f}% of the calibrator's (final flush included)")
    if idle:
        print(f"\nafter {idle_ms:g} ms of sleep before each step (paper_arm, median): "
              + "; ".join(f"{e} {v['idle']:.0f} us (back to back {v['warm']:.0f})"
                          for e, v in idle.items()))
    if flat:
        print(f"\nflatness over {flat['steps']:,} steps: median first 10,000 "
              f"{flat['first_median_us']:.1f} us, last 10,000 {flat['last_median_us']:.1f} us "
              f"({100 * flat['change']:+.1f}%), resident memory {flat['rss_growth_mb']:+.2f} MB, "
              f"{flat['rejected']} frames rejected")


def _run(args) -> int:
    robots = args.robots.split(",")
    unknown = [r for r in robots if r not in ROBOTS]
    if unknown:
        raise oc.ConfigError(f"--robots: unknown {unknown}; choose from {list(ROBOTS)}")
    lat = latency_table(args.frames, args.runs, robots,
                        ESTIMATORS + ((URDF_ROW,) if args.urdf else ()))
    sizes = [int(v) for v in args.batch_sizes.split(",") if v]
    batch = batch_table(sizes) if sizes else []
    vis = (visualisation_cost(_config("paper_arm", "full"), args.vis_frames, args.vis_every)
           if args.vis_frames > 0 else None)
    flat = flatness() if args.long else None
    idle = idle_latency(args.idle_ms * 1e-3) if args.idle_ms > 0 else None
    print_report(lat, batch, vis, flat, idle, args.idle_ms)
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.latency",
                                description=__doc__.split("\n\n")[0])
    bench_arguments(p)
    args = p.parse_args(argv)
    return args.func(args)
