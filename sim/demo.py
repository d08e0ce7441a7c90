"""``onlinecal demo``: the simulator streamed through the calibrator, recorded
for Rerun, with a summary table against the truth (docs/formats.md).

The truth is expressed in the calibrator's gauge (``onlinecal_sim.study.truth_for``):
the pinned parameters at 0 and the others those of the closest equivalent
arm, so "error" means what the calibrator can estimate. The Cramér-Rao
bound is evaluated at the truth on the frames the calibrator used
(``onlinecal.estimators.batch.crlb_history``).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass

import numpy as np

import onlinecal as oc
from onlinecal.cli import check_output
from onlinecal.estimators.batch import BatchProblem, GaugeOptions, crlb_history
from onlinecal.model.config import Config
from onlinecal.viz.recorder import ANGLE_GROUPS, DEG, Recorder, group_of, open_recording, viewer_url

from .cli import DEFAULT_RRD
from .pacing import Pacer, frame_rate
from .scenario import BASE_PARAMETERS, World, build_world
from .stream import stream
from .study import true_motion_point, truth_change, truth_for

__all__ = ["DemoResult", "run_demo", "summary_table"]


@dataclass
class DemoResult:
    world: World
    calibrator: oc.Calibrator
    estimate: oc.Estimate
    truth: dict
    bound: dict
    frames: int
    seconds: float


class Progress:
    """A one-line progress bar on stderr, drawn only on a terminal."""

    def __init__(self, total: int, stream=None):
        self.total, self.out = total, stream or sys.stderr
        self.on = self.out.isatty()

    def __call__(self, done: int, est) -> None:
        if not self.on or (done % 5 and done != self.total):
            return
        width = 30
        fill = width * done // self.total
        self.out.write(f"\r[{'#' * fill}{'.' * (width - fill)}] {done}/{self.total} frames, "
                       f"stage {est.stage}  ")
        if done == self.total:
            self.out.write("\n")
        self.out.flush()


def run_demo(cfg: Config, rrd=None, viewer: str | None = None, samples: int | None = None,
             seed: int | None = None, every: int = 1, progress=None,
             rate: float | None = None) -> DemoResult:
    """Stream the scenario through a Calibrator, recording to ``rrd`` and/or a
    live ``viewer``: ``"spawn"`` (one it starts) or the gRPC url of one
    running (neither: no recording). ``rate``: frames per second sent to
    the recording (:func:`.pacing.frame_rate`; None: real time to a viewer,
    as fast as possible to a file), each frame's rows sent at its slot
    (:class:`.pacing.Pacer`)."""
    t0 = time.perf_counter()
    scenario = cfg.scenario if seed is None else dataclasses.replace(cfg.scenario, seed=seed)
    world = build_world(scenario)
    total = scenario.samples if samples is None else samples
    cal = oc.Calibrator(world.setup, cfg)
    rec = None
    if rrd is not None or viewer is not None:
        rec = open_recording(rrd, viewer == "spawn",
                             connect=None if viewer in (None, "spawn") else viewer)
    pacer = Pacer(frame_rate(rate, viewer is not None, scenario.sample_interval)
                  if rec is not None else 0.0)
    # truth in the gauge of the base four until the rank test says more
    names, mount = cal.params.names, cal.params.mount
    gauge = truth_for(world, BASE_PARAMETERS, mount)
    truth = gauge.errors
    recorder = None
    if rec is not None:
        recorder = Recorder(world.setup, rec, truth=truth,
                            true_motion=world.truth()["motion"], every=every)
    used, used_at = [], []
    pinned = est = None

    def picked(k, pool, suggestion):            # [scenario] poses = "active"
        if recorder is not None and suggestion is not None:
            recorder.log_suggestion(k, k * scenario.sample_interval, pool, suggestion,
                                    cal.corrected_robot())

    for k, s in enumerate(stream(world, samples=total, planner=cal, on_pick=picked)):
        est = cal.latest()                      # the stream stepped cal with s
        if est.accepted:
            used.append(s)
            used_at.append(k)
        if pinned is None and est.stage != "initialising":
            pinned = [n for n in names if not est.identifiable[n]]
            gauge = truth_for(world, pinned, mount)
            truth = gauge.errors
            if recorder is not None:
                recorder.truth = truth
        if recorder is not None:
            if scenario.changes:                # the truth moves: plotted beside the estimate
                recorder.truth_change = truth_change(world, gauge, float(s.t))
            recorder.step(k, s, est, cal)
            if pacer.period:        # this frame's rows leave at its slot
                pacer.wait()
                recorder.flush()
        if progress is not None:
            progress(k + 1, est)
    if est is None:
        raise oc.ConfigError("[scenario] samples: the demo needs at least one frame")
    if scenario.changes:                        # the summary: against the truth at the end
        moved = truth_change(world, gauge, float(s.t))
        truth = {n: v + moved.get(n, 0.0) for n, v in truth.items()}
    bound = _bound(cfg, world, cal, (used, used_at), truth, every, recorder)
    if recorder is not None:
        recorder.finish()
        rec.disconnect()
    return DemoResult(world, cal, est, truth, bound, total, time.perf_counter() - t0)


def _bound(cfg, world, cal, frames, truth, every, recorder) -> dict:
    """Name -> the Cramér-Rao bound at the truth on the frames the calibrator
    used (``frames``: them and their indices; None where not determined),
    its history from the rank test's window on logged into ``recorder``
    (every ``every``-th frame) when there is one."""
    used, used_at = frames
    names = cal.params.names
    if not used or cal.motion_point() is None:
        return dict.fromkeys(names)
    window = cfg.filter.identification_frames(world.setup.motion_model)
    counts = [j + 1 for j, k in enumerate(used_at) if k % every == 0 and j + 1 >= window]
    errors = np.array([truth[n] for n in names])
    history = crlb_history(BatchProblem(world.setup, used), true_motion_point(world), errors,
                           counts or [len(used)],
                           GaugeOptions(cfg.filter.identifiability_threshold, cal.params.mount))
    if recorder is not None and counts:
        ks = [used_at[c - 1] for c in counts]
        recorder.log_bound(ks, [used[c - 1].t for c in counts], history)
    return {n: (None if v is None or not np.isfinite(v[-1]) else float(v[-1]))
            for n, v in history.items()}


def _fmt(value, scale):
    return "—" if value is None else f"{value * scale + 0.0:.3g}"


def summary_table(result: DemoResult) -> str:
    """Per parameter: initial and final error (estimate − truth, the
    calibrator's gauge), filter 1-sigma, Cramér-Rao bound, identifiable."""
    est = result.estimate
    header = (f"{'parameter':<10} {'unit':<6} {'initial error':>14} {'final error':>12} "
              f"{'1-sigma':>10} {'CRLB':>10}  identifiable")
    lines = [header, "-" * len(header)]
    for n in result.calibrator.params.names:
        angle = group_of(n) in ANGLE_GROUPS
        scale, unit = (DEG, "deg") if angle else (1.0, "length")
        ident = est.identifiable[n]
        lines.append(
            f"{n:<10} {unit:<6} {_fmt(-result.truth[n], scale):>14} "
            f"{_fmt(est.link_errors[n] - result.truth[n], scale):>12} "
            f"{_fmt(est.link_std[n], scale):>10} {_fmt(result.bound[n], scale):>10}  "
            f"{'yes' if ident else 'no (pinned: gauge)'}")
    return "\n".join(lines)


def _run(args) -> int:
    cfg = oc.load_config(args.config)
    live = args.spawn or args.connect is not None
    rrd = None if live else (args.rrd or DEFAULT_RRD)
    check_output("--rrd", rrd)
    connect = None if args.connect is None else viewer_url(args.connect)
    total = cfg.scenario.samples if args.samples is None else args.samples
    r = run_demo(cfg, rrd=rrd, viewer="spawn" if args.spawn else connect,
                 samples=args.samples, seed=args.seed, every=args.log_every,
                 progress=Progress(total), rate=args.rate)
    cal, s = r.calibrator, r.world.scenario
    print(f"onlinecal demo: {s.robot.model}, {r.frames} frames "
          f"({cal.used} used, {sum(cal.rejected.values())} rejected), estimator "
          f"{cal.estimator}, seed {s.seed if args.seed is None else args.seed}, "
          f"{r.seconds:.1f} s")
    print("errors are estimate − truth in the calibrator's gauge; angles in degrees, "
          "lengths in the robot's unit")
    print(summary_table(r))
    nis = cal.nis_sum / cal.nis_dof_sum if cal.nis_dof_sum else float("nan")
    print(f"NIS per degree of freedom {nis:.3f} (1 for a consistent filter)")
    for c in cal.changes:
        print("change declared: " + ", ".join(
            f"{n} by {c['size'][n] * DEG:.3g} ± {c['std'][n] * DEG:.2g} deg"
            if group_of(n) in ANGLE_GROUPS else f"{n} by {c['size'][n]:.3g} ± {c['std'][n]:.2g}"
            for n in c["parameters"]) + f" from frame {c['frame']} (t = {c['t']:g} s)")
    print("recording streamed to the viewer" if live else
          f"wrote {rrd} (open it with: rerun {rrd})")
    return 0
