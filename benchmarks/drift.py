"""Knocks: how often the change test finds a jump of one joint offset,
names the joint and sizes the jump, and how often it fires on a steady
arm; on device logs and through the full estimator.

    python -m benchmarks.drift [--seeds 50] [--size-deg 0.2] [--kind pose|position]
                               [--steady-runs 50] [--steady-frames 10000] [--latency]
                               [--full-latency]
                               [--full SEEDS [--arm paper|puma560]] [--pixels SEEDS]

Knock study: per seed a panda with a pose sensor on its flange (or a
position sensor in the world, ``--kind position``)
(:mod:`onlinecal_sim.devices`, the seed drawing the arm's errors, the
schedule and the noise), a knock of ``--size-deg`` on one joint offset
(``theta2`` .. ``theta6`` in turn: the pinned first and last offsets
excluded) at frame 60 of 80. Reported: detected within 10 frames, the
right joint named, the jump within 2 sigma of the truth, the delay, and
the estimate at the last frame against the moving truth (in the
estimator's gauge) within 2 sigma. Steady study: ``--steady-runs`` arms
of ``--steady-frames`` frames without a change, the alarms counted
against the bound ``frames x change_probability``. ``--latency``: the
median and 99th percentile of a step's time (frames 100 to 300 of a steady
arm; ``--full-latency``: the full estimator on the stereo paper scenario),
with the change test and without (``change_probability = 0``), each
twice, alternating.

``--full SEEDS``: the full estimator on the stereo scenario of ``--arm``
(the paper arm: ``theta2`` and ``theta3`` knocked in turn, the only
offsets it estimates; puma560: ``theta2`` .. ``theta5``), the seed
drawing the arm's errors, the motion and the noise, a knock at frame 120
of 200 (its early window closes near frame 50). Reported as for the
device, with the changes declared before the knock and the frames
rejected after it. ``--pixels SEEDS``: the same on the paper arm seen by
two pixel cameras (``[scenario.pixels] cameras = 2``, radtan distortion).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

import onlinecal as oc
from onlinecal_sim import build_world, demo_config, stream
from onlinecal_sim.devices import DeviceScenario, build_device_world

JOINTS = ("theta2", "theta3", "theta4", "theta5", "theta6")
AT, AFTER = 60, 20
#: the full estimator's study: the knocked offsets, the knock's frame (and
#: second: sample interval 1 s) and the run's length
FULL_JOINTS = {"paper": ("theta2", "theta3"), "puma560": ("theta2", "theta3", "theta4", "theta5")}
FULL_AT, FULL_SAMPLES = 120, 200
#: the pixel cameras' radtan distortion (k1, k2, p1, p2, k3)
PIXEL_DISTORTION = (-0.1, 0.01, 0.001, -0.001, 0.0)


def scenario(kind: str, **fields) -> DeviceScenario:
    """The device scenario of ``kind``: a pose sensor on the flange or a position sensor
    in the world."""
    return DeviceScenario(kind=kind, sensor="flange" if kind == "pose" else "world", **fields)


def knock_run(seed: int, parameter: str, size: float, kind: str = "pose") -> dict:
    """One knocked run: the first change the calibrator reports, and the
    final estimate of the knocked parameter against the truth."""
    world = build_device_world(scenario(kind, samples=AT + AFTER, seed=seed,
                                        knocks=((float(AT), parameter, size),)))
    cal = oc.Calibrator(world.setup)
    steps = [cal.step(f) for f in world.frames()]
    k = world.setup.parameters().names.index(parameter)
    truth = world.truth_errors()[-1][k] - world.true_errors[k] + world.gauge_errors[k]
    final = steps[-1]
    out = {"changes": len(cal.changes),
           "final_z": (final.link_errors[parameter] - truth) / final.link_std[parameter]}
    first = next((i for i, est in enumerate(steps) if est.health == "changed"), None)
    if first is not None:
        c = steps[first].change
        named = c["parameters"] == [parameter]
        out.update(delay=first - AT, named=named, frame=c["frame"],
                   size_z=(c["size"][parameter] - size) / c["std"][parameter] if named
                   else np.nan)
    return out


def steady_alarms(seed: int, frames: int, kind: str = "pose") -> int:
    """Changes reported on a steady arm of ``frames`` frames."""
    world = build_device_world(scenario(kind, samples=frames, seed=1000 + seed))
    cal = oc.Calibrator(world.setup)
    for f in world.frames():
        cal.step(f)
    return len(cal.changes)


def knock_study(seeds: int, size: float, kind: str) -> dict:
    runs = [knock_run(s, JOINTS[s % len(JOINTS)], size, kind) for s in range(seeds)]
    found = [r for r in runs if "delay" in r and 0 <= r["delay"] < 10]
    named = [r for r in found if r["named"]]
    return {"seeds": seeds, "detected": len(found), "named": len(named),
            "within_2sigma": sum(abs(r["size_z"]) < 2 for r in named),
            "delays": sorted({r["delay"] for r in found}),
            "extra_changes": sum(r["changes"] - 1 for r in runs if r["changes"] > 1),
            "final_within_2sigma": sum(abs(r["final_z"]) < 2 for r in runs),
            "rms_size_z": float(np.sqrt(np.mean([r["size_z"] ** 2 for r in named])))
            if named else np.nan,
            "rms_final_z": float(np.sqrt(np.mean([r["final_z"] ** 2 for r in runs])))}


def step_latency(setup, frames, label: str) -> None:
    """Print the step times with the change test and without (module doc)."""
    for probability in (0.0, 1e-4, 0.0, 1e-4):
        cal = oc.Calibrator(setup, dataclasses.replace(
            oc.Config().filter, change_probability=probability))
        times = []
        for f in frames:
            t0 = time.perf_counter()
            cal.step(f)
            times.append(time.perf_counter() - t0)
        ms = 1e3 * np.array(times[100:])
        print(f"{label} step, change_probability {probability:g}: median "
              f"{np.median(ms):.2f} ms, p99 {np.quantile(ms, 0.99):.2f} ms")


def latency_runs(kind: str, full: bool):
    """``(setup, frames, label)`` of the timed run: a steady device arm of
    ``kind``, or (``full``) the stereo paper scenario, 300 frames each."""
    if full:
        cfg = demo_config("paper")
        world = build_world(dataclasses.replace(cfg.scenario, samples=300, seed=5))
        return world.setup, list(stream(world)), "full, stereo paper"
    world = build_device_world(scenario(kind, samples=300, seed=5))
    return world.setup, world.frames(), f"device, {kind}"


def full_knock_run(seed: int, parameter: str, size: float, arm: str = "paper",
                   pixels: int = 0) -> dict:
    """One knocked run of the full estimator (module doc): the first change
    after the knock, the changes before it, the frames rejected after it,
    and the knocked parameter's final estimate against the moving truth."""
    cfg = demo_config(arm)
    scenario = dataclasses.replace(cfg.scenario, samples=FULL_SAMPLES, seed=seed,
                                   knocks=((float(FULL_AT), parameter, size),))
    if pixels:
        scenario = dataclasses.replace(scenario, pixel_cameras=pixels, distortion="radtan",
                                       distortion_coefficients=PIXEL_DISTORTION)
    cfg = dataclasses.replace(cfg, scenario=scenario)
    world = build_world(cfg.scenario)
    cal = oc.Calibrator(world.setup, cfg)
    steps = [cal.step(s) for s in stream(world)]
    truth = world.truth_errors([float(FULL_SAMPLES - 1)])[0, world.truth_names.index(parameter)]
    final = steps[-1]
    out = {"before": sum(c["frame"] < FULL_AT for c in cal.changes),
           "after": sum(c["frame"] >= FULL_AT for c in cal.changes),
           "rejected": sum(not e.accepted for e in steps[FULL_AT:]),
           "final_z": (final.link_errors[parameter] - truth) / final.link_std[parameter]}
    first = next((i for i, e in enumerate(steps[FULL_AT:]) if e.health == "changed"), None)
    if first is not None:
        c = steps[FULL_AT + first].change
        named = c["parameters"] == [parameter]
        out.update(delay=first, named=named,
                   size_z=(c["size"][parameter] - size) / c["std"][parameter] if named
                   else np.nan, std=c["std"][c["parameters"][0]])
    return out


def full_knocks(seeds: int, size: float, arm: str = "paper", pixels: int = 0,
                first: int = 0) -> None:
    """Print the full estimator's knock study (module doc) of the seeds
    from ``first`` on."""
    t0 = time.perf_counter()
    joints = FULL_JOINTS[arm]
    runs = []
    for seed in range(first, first + seeds):
        runs.append(full_knock_run(seed, joints[seed % len(joints)], size, arm, pixels))
        r = runs[-1]
        print(f"  seed {seed} {joints[seed % len(joints)]}: delay {r.get('delay')}, named "
              f"{r.get('named')}, jump z {r.get('size_z', np.nan):.2f}, final z "
              f"{r['final_z']:.2f}", flush=True)
    found = [r for r in runs if "delay" in r and r["delay"] < 10]
    named = [r for r in found if r["named"]]
    z = [r["size_z"] for r in named]
    sensor = f"pixels ({pixels} camera{'s' * (pixels > 1)})" if pixels else "stereo"
    print(f"full, {arm}, {sensor}: knock {np.degrees(size):g} deg at frame {FULL_AT} of "
          f"{FULL_SAMPLES}, {seeds} seeds ({time.perf_counter() - t0:.0f} s):")
    print(f"  detected within 10 frames {len(found)}/{seeds} (delays "
          f"{sorted(r['delay'] for r in found)}), right joint named {len(named)}/{seeds}, "
          f"jump within 2 sigma {sum(abs(v) < 2 for v in z)}/{len(named)} (RMS z "
          f"{np.sqrt(np.mean(np.square(z))) if z else np.nan:.2f}, median 1-sigma "
          f"{np.degrees(np.median([r['std'] for r in named])) if named else np.nan:.4f} deg)")
    print(f"  changes before the knock {sum(r['before'] for r in runs)}, further changes "
          f"after it {sum(max(r['after'] - 1, 0) for r in runs)}; frames rejected after it "
          f"{sum(r['rejected'] for r in runs)}/{seeds * (FULL_SAMPLES - FULL_AT)}; final "
          f"estimate within 2 sigma of the moving truth "
          f"{sum(abs(r['final_z']) < 2 for r in runs)}/{seeds} (RMS z "
          f"{np.sqrt(np.mean([r['final_z'] ** 2 for r in runs])):.2f})")


def report_knocks(args) -> None:
    t0 = time.perf_counter()
    k = knock_study(args.seeds, np.radians(args.size_deg), args.kind)
    print(f"{args.kind}: knock {args.size_deg:g} deg at frame {AT}, {k['seeds']} seeds "
          f"({time.perf_counter() - t0:.0f} s):")
    print(f"  detected within 10 frames {k['detected']}/{k['seeds']} (delays {k['delays']}), "
          f"right joint named {k['named']}/{k['seeds']}, jump within 2 sigma "
          f"{k['within_2sigma']}/{k['named']} (RMS z {k['rms_size_z']:.2f}), "
          f"further changes reported {k['extra_changes']}")
    print(f"  estimate at frame {AT + AFTER - 1} within 2 sigma of the moving truth "
          f"{k['final_within_2sigma']}/{k['seeds']} (RMS z {k['rms_final_z']:.2f})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=50)
    p.add_argument("--size-deg", type=float, default=0.2)
    p.add_argument("--kind", choices=("pose", "position"), default="pose")
    p.add_argument("--steady-runs", type=int, default=50)
    p.add_argument("--steady-frames", type=int, default=10000)
    p.add_argument("--latency", action="store_true")
    p.add_argument("--full", type=int, default=0, metavar="SEEDS",
                   help="the full estimator's knock study on the stereo scenario")
    p.add_argument("--first-seed", type=int, default=0, help="the first seed of --full")
    p.add_argument("--full-latency", action="store_true",
                   help="--latency of the full estimator (stereo paper scenario)")
    p.add_argument("--arm", choices=tuple(FULL_JOINTS), default="paper",
                   help="the arm of --full")
    p.add_argument("--pixels", type=int, default=0, metavar="SEEDS",
                   help="the same on the two-camera pixel scenario (paper arm)")
    args = p.parse_args(argv)
    if args.full:
        full_knocks(args.full, np.radians(args.size_deg), args.arm, first=args.first_seed)
    if args.pixels:
        full_knocks(args.pixels, np.radians(args.size_deg), pixels=2)
    if args.latency or args.full_latency:
        step_latency(*latency_runs(args.kind, args.full_latency))
    if args.seeds:
        report_knocks(args)
    if args.steady_runs:
        t0 = time.perf_counter()
        alarms = [steady_alarms(s, args.steady_frames, args.kind)
                  for s in range(args.steady_runs)]
        frames = args.steady_runs * args.steady_frames
        bound = frames * oc.Config().filter.change_probability
        print(f"steady: {sum(alarms)} changes in {args.steady_runs} runs x "
              f"{args.steady_frames} frames (bound {bound:g} at change_probability "
              f"{oc.Config().filter.change_probability:g}; "
              f"{time.perf_counter() - t0:.0f} s; per run {alarms})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
