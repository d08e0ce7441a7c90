"""The simulator's commands on the ``onlinecal`` command line: ``simulate``
(here), ``demo`` (:mod:`.demo`) and ``bench`` (:mod:`.latency`).

``onlinecal simulate --config FILE --out LOGDIR [--samples N] [--seed S]``, and
``onlinecal simulate --measurement pose|position [--sensor flange|world] [--auto-noise]
--out LOGDIR``: a device log (:mod:`.devices`); ``onlinecal simulate --bag [--time-offset S]
--out DIR``: a ROS bag of a continuous recording (:mod:`.recording`); ``onlinecal simulate
--board charuco|checkerboard|aprilgrid [--mount eye_in_hand|eye_to_hand] [--flange-poses]
[--images] --out DIR``: a printed board seen by a camera on the flange, or carried by the arm
before a fixed camera (:mod:`.boards`).

The registrations (``register_*``, the ``onlinecal.commands`` entry points)
declare the arguments only: the command's module, and with it numba, the
kernels and Rerun, is imported when the command runs, so ``--help`` and an
argument error answer at once.
"""

from __future__ import annotations

import dataclasses
from importlib import import_module
from pathlib import Path

import onlinecal as oc
from onlinecal.cli import check_config, positive_int

from .pacing import rate_argument

__all__ = ["DEFAULT_RRD", "bench_arguments", "register_bench", "register_demo",
           "register_simulate", "scenario_parser", "write_simulated_log"]

#: the recording ``onlinecal demo`` writes without ``--rrd`` or ``--spawn``
DEFAULT_RRD = "onlinecal-demo.rrd"


def write_simulated_log(scenario, out, samples=None, seed=None, filter_cfg=None):
    """Simulate a scenario and write it as a recorded log with its truth
    (``filter_cfg``: the planner's, for ``[scenario] poses = "active"``)."""
    import numpy as np

    from onlinecal.io.logs import PixelArrays, write_log, write_pixel_log

    from .stream import simulate
    world, t, q, images = simulate(scenario, samples, seed, filter_cfg)
    changing = (world.truth_names, world.truth_errors(t)) if scenario.changes else None
    if scenario.pixel_cameras:
        # qdot: the joint velocity at the frame, as a tracked log has it (the
        # simulated schedule jumps between frames; no estimator reads it)
        qdot = np.gradient(q, t, axis=0) if len(t) > 1 else np.zeros_like(q)
        write_pixel_log(out, world.setup, PixelArrays(t, q, qdot, images), truth=world.truth(),
                        truth_errors=changing)
    else:
        write_log(out, world.setup, t, q, images[:, 0], images[:, 1], truth=world.truth(),
                  truth_errors=changing)
    return world, t


def _copied_urdf(args, out: Path) -> tuple | None:
    """``--urdf``: the arm's URDF (a xacro expanded) copied into the log
    folder, as ``DeviceScenario.urdf`` (file, base link, tip link)."""
    if args.urdf is None:
        return None
    if not (args.base_link and args.tip_link):
        raise oc.SetupError("--urdf: give --base-link and --tip-link, the links the arm's "
                            "chain runs between")
    from onlinecal.model.urdf import urdf_text
    text = urdf_text(args.urdf)
    out.mkdir(parents=True, exist_ok=True)
    copy = out / (Path(args.urdf).name.removesuffix(".xacro").removesuffix(".urdf") + ".urdf")
    copy.write_text(text, encoding="utf-8")
    return str(copy), args.base_link, args.tip_link


def _device_changes(config) -> dict:
    """A device scenario's drift and knocks from the config's
    ``[scenario.drift]`` and ``[[scenario.knock]]``, and its ``[scenario]
    poses``, ``pose_candidates`` and ``pose_criterion`` (None: none, the defaults)."""
    if config is None:
        return {}
    sc = oc.load_config(config).scenario
    return {"drift_rate": tuple(sc.drift_rate.items()),
            "drift_warmup": tuple(sc.drift_warmup.items()), "warmup_time": sc.warmup_time,
            "knocks": sc.knocks, "poses": sc.poses, "pose_candidates": sc.pose_candidates,
            "pose_criterion": sc.pose_criterion}


def _run_device(args, out: Path) -> int:
    from onlinecal.io.logs import write_device_log

    from .devices import DeviceScenario, build_device_world
    s = DeviceScenario(kind=args.measurement, sensor=args.sensor,
                       estimate_noise=args.auto_noise, urdf=_copied_urdf(args, out),
                       **_device_changes(args.config))
    s = dataclasses.replace(s, **{k: v for k, v in (("samples", args.samples),
                                                    ("seed", args.seed)) if v is not None})
    world = build_device_world(s)
    frames = world.frames()
    write_device_log(out, world.setup, [f.t for f in frames], world.q, [f.z for f in frames],
                     truth=world.truth_dict(), truth_errors=world.changing_truth())
    print(f"wrote {out}/: {len(frames)} {s.kind} measurements, sensor on the {s.sensor}, "
          f"{s.robot if s.urdf is None else Path(s.urdf[0]).name} arm, "
          f"sigma_position {s.sigma_position:g}"
          + (f", sigma_rotation {s.sigma_rotation:g}" if s.kind == "pose" else "")
          + (" (setup says \"auto\")" if s.estimate_noise else "") + f", seed {s.seed}")
    print("  files: setup.toml samples.npz truth.toml")
    return 0


def _run_bag(args, scenario, out: Path) -> int:
    from onlinecal.io.logs import dumps_toml, write_atomic

    from .recording import record
    if (out / "bag").exists():
        raise oc.LogError(f"{out}/bag: exists; a bag is written to a new path")
    rec = record(scenario, args.samples or 100, time_offset=args.time_offset)
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "setup.toml", dumps_toml(rec.world.setup.to_dict()))
    write_atomic(out / "truth.toml", dumps_toml({**rec.world.truth(),
                                                 "time_offset": rec.time_offset}))
    rec.write_bag(out / "bag")
    joint_rate = 1 / (rec.t_joints[1] - rec.t_joints[0])
    print(f"wrote {out}/: bag (ROS 2 MCAP: /joint_states at {joint_rate:g} Hz, "
          f"/left/image_raw and /right/image_raw at {1 / rec.world.setup.sample_interval:g}"
          f" Hz, {rec.t.size} frames), setup.toml, truth.toml (time offset {rec.time_offset:g} s)")
    print(f"  onlinecal track {out}/bag --setup {out}/setup.toml --out LOG --joints /joint_states "
          "--images /left/image_raw,/right/image_raw")
    return 0


def _run_board(args, out: Path) -> int:
    import numpy as np

    from onlinecal.io.logs import PixelArrays, dumps_toml, write_atomic, write_pixel_log

    from .boards import BOARDS, board_world, write_board_frames
    samples, seed = args.samples or 100, 0 if args.seed is None else args.seed
    world = board_world(BOARDS[args.board], seed=seed, exact_arm=args.mount == "eye_to_hand")
    if args.mount == "eye_to_hand" or args.flange_poses:
        return _run_mounted_board(args, out, world, samples, seed)
    frames = write_board_frames(world, out / "frames", samples, seed=seed, images=args.images)
    write_atomic(out / "truth.toml", dumps_toml(world.truth()))
    cams = world.setup.rig.cameras
    if args.images:
        write_atomic(out / "setup.toml", dumps_toml(world.setup.to_dict()))
        print(f"wrote {out}/: frames/ ({samples} frames of {args.board} board, camera "
              f"{cams[0].name!r} {cams[0].width}x{cams[0].height} on the flange, the board "
              f"fixed in the world), setup.toml, truth.toml; seed {seed}")
        print(f"  onlinecal track {out}/frames --setup {out}/setup.toml --out LOG")
        return 0
    sigma = world.setup.rig.image_sigma
    exact = frames.exact
    pixels = exact + sigma * np.random.default_rng(seed).standard_normal(exact.shape)
    write_pixel_log(out, world.setup,
                    PixelArrays(frames.t, frames.q, np.zeros_like(frames.q), pixels),
                    truth=world.truth())
    print(f"wrote {out}/: {samples} frames of the {args.board} board's corners (projections "
          f"with {sigma:g} px noise, no images), setup.toml, samples.npz, truth.toml; seed {seed}")
    return 0


def _run_mounted_board(args, out: Path, world, samples: int, seed: int) -> int:
    """``--board`` eye-to-hand, or either mounting with ``--flange-poses``:
    the frames (``--images``: rendered, for ``onlinecal track``), or the
    pose log of the exact corners with the setup's pixel noise."""
    import numpy as np

    from onlinecal.io.logs import dumps_toml, write_atomic
    from onlinecal.io.pose_log import write_pose_log
    from onlinecal.model.cameras import CameraRig

    from .boards import (
        mounted_setup,
        write_board_frames,
        write_eye_to_hand_frames,
        write_flange_poses,
    )
    write = write_eye_to_hand_frames if args.mount == "eye_to_hand" else write_board_frames
    frames = write(world, out / "frames", samples, seed=seed, images=args.images)
    if args.flange_poses:
        write_flange_poses(out / "frames", frames)
    setup, truth = mounted_setup(world, args.mount, args.flange_poses, seed)
    if args.images:     # a render's corner noise is the detector's: estimated from the fits
        setup = dataclasses.replace(setup, rig=CameraRig(setup.rig.cameras, None))
    where = ("on the flange, seen by a camera fixed in the world" if args.mount == "eye_to_hand"
             else "fixed in the world, seen by a camera on the flange")
    given = "flange poses" if args.flange_poses else "joint angles"
    if args.images:
        write_atomic(out / "setup.toml", dumps_toml(setup.to_dict()))
        write_atomic(out / "truth.toml", dumps_toml(truth))
        print(f"wrote {out}/: frames/ ({samples} frames of the {args.board} board {where}; "
              f"{given}), setup.toml, truth.toml (the poses); seed {seed}")
        print(f"  onlinecal track {out}/frames --setup {out}/setup.toml --out LOG")
        return 0
    sigma = setup.rig.image_sigma
    pixels = frames.exact + sigma * np.random.default_rng(seed).standard_normal(
        frames.exact.shape)
    log = write_pose_log(out, setup, frames.t, frames.flange if args.flange_poses
                         else frames.q, pixels)
    write_atomic(out / "truth.toml", dumps_toml(truth))
    print(f"wrote {out}/: a pose log of {int(log.posed.sum())} frames of the {args.board} "
          f"board {where} (PnP of its corners with {sigma:g} px noise, no images; {given}), "
          f"setup.toml, samples.npz, truth.toml; seed {seed}")
    return 0


def _run(args) -> int:
    out = Path(args.out)
    check_config(args.config)
    if out.exists() and not out.is_dir():
        raise oc.LogError(f"{out}: exists and is not a directory")
    if args.board:
        return _run_board(args, out)
    if args.images or args.flange_poses:
        raise oc.ConfigError(f"--{'images' if args.images else 'flange-poses'}: goes with "
                             "--board (a printed board's frames)")
    if args.measurement != "image_points":
        return _run_device(args, out)
    if args.urdf is not None:
        raise oc.SetupError("--urdf: camera scenarios of a URDF arm are not simulated yet; "
                            "use --measurement pose or position")
    cfg = oc.load_config(args.config)
    scenario = cfg.scenario
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    if args.bag:
        if scenario.poses == "active":
            raise oc.ConfigError(f"{args.config} [scenario] poses: \"active\" picks single "
                                 "frames; --bag records a continuous trajectory: drop poses "
                                 "or --bag")
        return _run_bag(args, scenario, out)
    world, t = write_simulated_log(scenario, out, args.samples, filter_cfg=cfg.filter)
    r = world.setup.robot
    print(f"wrote {out}/: {len(t)} samples over {t[-1] if len(t) else 0:g} s, "
          f"{r.n}-joint arm ({scenario.robot.model}), {world.setup.object_points.shape[0]} "
          f"points, image sigma {world.setup.rig.image_sigma:.4g} "
          f"({scenario.noise_px:g} px of {scenario.pixels}), motion {world.setup.motion_model} "
          f"(exact = {str(world.setup.exact).lower()}), seed {scenario.seed}")
    print("  files: setup.toml samples.npz truth.toml")
    errs = world.truth()["link_errors"]
    big = max(errs, key=lambda k: abs(errs[k]))
    print(f"  true link errors (truth.toml, base four in the motion): "
          f"{sum(v != 0 for v in errs.values())} nonzero, largest {big} = {errs[big]:.4g}")
    return 0


def register_simulate(sub) -> None:
    p = scenario_parser(sub, "simulate", "write a simulated recorded log (with truth.toml)",
                        "Stream the [scenario] of a config through the simulator and write a "
                        "recorded log directory.")
    p.add_argument("--out", required=True, help="log directory to write")
    p.add_argument("--measurement", choices=("image_points", "pose", "position"),
                   default="image_points",
                   help="what is measured: the config's stereo scenario (default), or a "
                        "device log of a pose or a position sensor on the panda arm (changed by "
                        "the config's [scenario.drift] and [[scenario.knock]], named as "
                        "for [scenario.robot] model = \"panda\")")
    p.add_argument("--sensor", choices=("flange", "world"), default="flange",
                   help="device logs: the sensor on the flange (default) or in the world")
    p.add_argument("--urdf", metavar="FILE",
                   help="device logs: the arm from a URDF (or .xacro), copied into the log, "
                        "with --base-link and --tip-link (default: the built-in panda)")
    p.add_argument("--base-link", metavar="LINK", help="with --urdf: the chain's first link")
    p.add_argument("--tip-link", metavar="LINK", help="with --urdf: the flange link")
    p.add_argument("--auto-noise", action="store_true",
                   help="device logs: the setup says \"auto\" instead of the noise")
    p.add_argument("--bag", action="store_true",
                   help="write a ROS bag of a continuous recording of the scenario (two pixel "
                        "cameras, a cube of markers, joint states at 5x the frame rate) with "
                        "its setup.toml, for onlinecal track")
    p.add_argument("--time-offset", type=float, default=0.0, metavar="S",
                   help="with --bag: the images' stamps lag the joints' clock by S seconds "
                        "(the joints of an image stamped t are q(t + S))")
    p.add_argument("--board", choices=("charuco", "checkerboard", "aprilgrid"),
                   help="a printed board seen by a 640x480 radtan camera on the paper arm's "
                        "flange (onlinecal_sim.boards); with --images its rendered frames")
    p.add_argument("--mount", choices=("eye_in_hand", "eye_to_hand"), default="eye_in_hand",
                   help="with --board: the camera on the flange and the board fixed "
                        "(default), or the camera fixed and the board on the flange (the arm "
                        "without link errors)")
    p.add_argument("--flange-poses", action="store_true",
                   help="with --board: the frames give the true flange poses, not the joints "
                        "(hand-eye calibration: the arm exact)")
    p.add_argument("--images", action="store_true",
                   help="with --board: render the frames (blur 0.8 px, noise 3 grey levels) "
                        "into OUT/frames with OUT/setup.toml, for onlinecal track")
    p.set_defaults(func=_run)


def scenario_parser(sub, name: str, summary: str, description: str):
    """A subcommand that simulates: ``--config``, ``--samples``, ``--seed``."""
    p = sub.add_parser(name, help=summary, description=description)
    p.add_argument("--config", help="TOML config (default: the paper scenario, demos/paper.toml)")
    p.add_argument("--samples", type=positive_int, help="number of frames (overrides config)")
    p.add_argument("--seed", type=int, help="random seed (overrides config)")
    return p


def _deferred(module: str, function: str):
    """A command's ``func``: ``function`` of ``module`` (of this package),
    imported when the command runs, after its ``--config`` (if it takes one)
    is found to be a config."""
    def run(args) -> int:
        check_config(getattr(args, "config", None))
        return getattr(import_module(f".{module}", __package__), function)(args)
    return run


def register_demo(sub) -> None:
    p = scenario_parser(sub, "demo", "simulate, calibrate and record for Rerun",
                        "Stream the simulator through the calibrator, record the convergence "
                        "for Rerun and print a summary table.")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--spawn", action="store_true",
                     help="stream to a live Rerun viewer on 127.0.0.1 instead of a file")
    out.add_argument("--connect", nargs="?", const="", metavar="ADDRESS",
                     help="stream to a Rerun viewer already open at ADDRESS (PORT, HOST:PORT "
                          "or a rerun+http:// url; default 127.0.0.1:9876)")
    out.add_argument("--rrd", metavar="FILE", help=f"recording to write (default {DEFAULT_RRD})")
    p.add_argument("--rate", type=rate_argument, metavar="FPS",
                   help="frames per second sent (0: as fast as possible; default: real time "
                        "to a viewer, as fast as possible to a file)")
    p.add_argument("--log-every", type=positive_int, default=1, metavar="K",
                   help="record every K-th frame (default 1)")
    p.set_defaults(func=_deferred("demo", "_run"))


def register_bench(sub) -> None:
    p = sub.add_parser("bench", help="per-step latency (median, p99) for the built-in robots",
                       description="onlinecal bench: what one Calibrator.step costs "
                                   "(onlinecal_sim.latency).")
    bench_arguments(p)


def bench_arguments(p) -> None:
    """The arguments of ``onlinecal bench`` and ``python -m benchmarks.latency``."""
    p.add_argument("--frames", type=int, default=500, help="timed frames per run (default 500)")
    p.add_argument("--runs", type=int, default=3, help="runs per robot (default 3)")
    p.add_argument("--robots", default="paper_arm,puma560,panda",
                   help="comma-separated built-ins (default paper_arm,puma560,panda)")
    p.add_argument("--batch-sizes", default="100,1000",
                   help="frame counts for the batch re-solve comparison ('' to skip)")
    p.add_argument("--vis-frames", type=int, default=200,
                   help="frames recorded for the visualisation overhead (0 to skip; default 200)")
    p.add_argument("--vis-every", type=int, default=1,
                   help="record every K-th frame there (the demo's --log-every)")
    p.add_argument("--idle-ms", type=float, default=1.0,
                   help="also the step latency after this much sleep before each step, as in "
                        "a control loop's thread (0 to skip; default 1)")
    p.add_argument("--long", action="store_true",
                   help="also the 100,000-step flatness and memory run (~1 min)")
    p.add_argument("--urdf", action="store_true",
                   help="also the full estimator with each arm written as a URDF (the same "
                        "frames, runs interleaved)")
    p.set_defaults(func=_deferred("latency", "_run"))
