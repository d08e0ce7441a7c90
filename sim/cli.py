"""``onlinecal simulate --config FILE --out LOGDIR [--samples N] [--seed S]``, and
``onlinecal simulate --measurement pose|position [--sensor flange|world] [--auto-noise]
--out LOGDIR``: a device log (:mod:`.devices`); ``onlinecal simulate --bag [--time-offset S]
--out DIR``: a ROS bag of a continuous recording (:mod:`.recording`); ``onlinecal simulate
--board charuco|checkerboard|aprilgrid [--images] --out DIR``: a printed board seen by a
camera on the flange (:mod:`.boards`)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.cli import positive_int
from onlinecal.io.logs import write_device_log, write_log, write_pixel_log

from .devices import DeviceScenario, build_device_world
from .stream import simulate

__all__ = ["register_simulate", "scenario_parser", "write_simulated_log"]


def write_simulated_log(scenario, out, samples=None, seed=None):
    """Simulate a scenario and write it as a recorded log with its truth."""
    world, t, q, images = simulate(scenario, samples, seed)
    if scenario.pixel_cameras:
        # qdot: the joint velocity at the frame, as a tracked log has it (the
        # simulated schedule jumps between frames; no estimator reads it)
        qdot = np.gradient(q, t, axis=0) if len(t) > 1 else np.zeros_like(q)
        write_pixel_log(out, world.setup, t, q, qdot, images, truth=world.truth())
    else:
        write_log(out, world.setup, t, q, images[:, 0], images[:, 1], truth=world.truth())
    return world, t


def _run_device(args, out: Path) -> int:
    s = DeviceScenario(kind=args.measurement, sensor=args.sensor,
                       estimate_noise=args.auto_noise)
    s = dataclasses.replace(s, **{k: v for k, v in (("samples", args.samples),
                                                    ("seed", args.seed)) if v is not None})
    world = build_device_world(s)
    frames = world.frames()
    write_device_log(out, world.setup, [f.t for f in frames], world.q, [f.z for f in frames],
                     truth=world.truth_dict())
    print(f"wrote {out}/: {len(frames)} {s.kind} measurements, sensor on the {s.sensor}, "
          f"{s.robot} arm, sigma_position {s.sigma_position:g}"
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
    from onlinecal.io.logs import dumps_toml, write_atomic
    from onlinecal.model.tables import pose_table

    from .boards import (
        BOARDS,
        board_world,
        eye_to_hand_poses,
        write_board_frames,
        write_eye_to_hand_frames,
    )
    samples, seed = args.samples or 100, 0 if args.seed is None else args.seed
    world = board_world(BOARDS[args.board], seed=seed)
    if args.mount == "eye_to_hand":
        if not args.images:
            raise oc.ConfigError("--mount eye_to_hand: only its images are simulated; add "
                                 "--images")
        write_eye_to_hand_frames(world, out / "frames", samples, seed=seed)
        camera, board = eye_to_hand_poses(world)
        write_atomic(out / "setup.toml", dumps_toml(world.setup.to_dict()))
        write_atomic(out / "truth.toml", dumps_toml({"camera_in_base": pose_table(camera),
                                                     "board_on_flange": pose_table(board)}))
        print(f"wrote {out}/: frames/ ({samples} frames of the {args.board} board on the "
              f"flange, seen by a camera fixed in the world), setup.toml (for onlinecal track: "
              f"its corners), truth.toml (the two poses); onlinecal calibrate does not yet take "
              f"eye-to-hand logs; seed {seed}")
        return 0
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
    write_pixel_log(out, world.setup, frames.t, frames.q, np.zeros_like(frames.q), pixels,
                    truth=world.truth())
    print(f"wrote {out}/: {samples} frames of the {args.board} board's corners (projections "
          f"with {sigma:g} px noise, no images), setup.toml, samples.npz, truth.toml; seed {seed}")
    return 0


def _run(args) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise oc.LogError(f"{out}: exists and is not a directory")
    if args.board:
        return _run_board(args, out)
    if args.images:
        raise oc.ConfigError("--images: goes with --board (a rendered board's frames)")
    if args.measurement != "image_points":
        return _run_device(args, out)
    cfg = oc.load_config(args.config)
    scenario = cfg.scenario
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    if args.bag:
        return _run_bag(args, scenario, out)
    world, t = write_simulated_log(scenario, out, args.samples)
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
                        "device log of a pose or a position sensor on the panda arm")
    p.add_argument("--sensor", choices=("flange", "world"), default="flange",
                   help="device logs: the sensor on the flange (default) or in the world")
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
                        "(default), or the camera fixed and the board on the flange (its "
                        "images only: onlinecal calibrate does not yet take them)")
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
