"""The ``onlinecal`` command line (docs/formats.md).

Subcommands come from the ``onlinecal.commands`` entry-point group: each
entry point is a function ``register(subparsers)`` that adds its parser and
sets ``func``. The simulator registers its commands this way, so onlinecal
never imports sim/. A registration declares arguments only and its module
imports nothing heavy: numba, the kernels, OpenCV, Rerun and rosbags are
imported by the command that runs, after its arguments are parsed and its
input files found, so ``--help`` and a bad argument answer at once.
Exit status: 0 success, 1 some of many logs failed (``calibrate --out-dir``),
2 bad input (one line naming the file and key, never a traceback).
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from pathlib import Path

from . import __version__
from .errors import ConfigError, LogError, OnlinecalError, SetupError

__all__ = ["TOML_KINDS", "build_parser", "calibrate_log", "check_config", "check_output",
           "load_setup_of_kind", "main", "positive_int", "register_calibrate", "register_track",
           "toml_kind"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="onlinecal",
        description="Online kinematic self-calibration from a stereo rig watching a moving object.")
    parser.add_argument("--version", action="version", version=f"onlinecal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for ep in sorted(entry_points(group="onlinecal.commands"), key=lambda e: e.name):
        ep.load()(sub)
    return parser


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def check_output(option: str, path) -> None:
    """Fail early, naming the option, when an output file cannot be written."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise OnlinecalError(f"{option} {path}: is a directory, expected a file name")
    if not path.parent.is_dir():
        raise OnlinecalError(f"{option} {path}: directory {path.parent} does not exist")


def _calibrate(args) -> int:
    """One log (``--out``), or many into ``--out-dir`` (:mod:`onlinecal.io.fleet`)."""
    check_config(args.config)
    if args.out_dir is not None:
        from .io.fleet import calibrate_fleet
        return calibrate_fleet(args)
    if len(args.logs) > 1:
        raise OnlinecalError(f"{len(args.logs)} logs: several logs need --out-dir DIR (each "
                             "log's result.json goes to DIR/<log name>/)")
    for option in ("workers", "ray", "compare"):
        if getattr(args, option) is not None:
            raise OnlinecalError(f"--{option}: calibrates many logs, needs --out-dir DIR")
    args.out = args.out or "result.json"
    for option in ("out", "history", "export", "urdf", "urdf_out", "kinematics_yaml", "rrd"):
        check_output(f"--{option.replace('_', '-')}", getattr(args, option))
    if args.kinematics_yaml and not args.urdf_out:
        raise OnlinecalError("--kinematics-yaml: goes with --urdf-out FILE (the calibrated URDF "
                             "whose joint origins it lists)")
    logdir = Path(args.logs[0])
    if not logdir.is_dir():            # before the heavy imports: say it at once
        raise LogError(f"{logdir}: not a log directory (expected setup.toml and samples.npz)")
    result = calibrate_log(logdir, args)
    ident = [n for n, p in result["parameters"].items() if p["identifiable"]]
    print(f"calibrated {logdir}: {result['samples']['used']} frames used, "
          f"{result['samples']['rejected']} rejected; {len(ident)} identifiable, pinned "
          f"{[n for n in result['parameters'] if n not in ident]}; estimator "
          f"{result['estimator']}; wrote {args.out}")
    if "joint_limits" in result:
        print(_limits_line(result["joint_limits"]))
    if "noise" in result:
        print("estimated noise: " + ", ".join(f"{k} {v:.4g}" for k, v in result["noise"].items()))
    if "validation" in result:
        v = result["validation"]
        for key in ("position", "rotation", "pixels"):
            if f"rms_{key}_before" in v:
                print(f"held-out {v['frames']} frames: rms {key} {v[f'rms_{key}_before']:.6g} "
                      f"before, {v[f'rms_{key}_after']:.6g} after")
    return 0


def _limits_line(report: dict) -> str:
    """The summary line of ``result.json`` ``joint_limits``."""
    if not report["outside"]:
        return f"joint limits: all {report['frames']} frames inside the URDF's limits"
    joints = ", ".join(f"{j} {c}" for j, c in report["by_joint"].items())
    return (f"joint limits: {report['outside']} of {report['frames']} frames outside the "
            f"URDF's limits ({joints}); worst {report['worst_joint']} by "
            f"{report['worst_excess']:.6g} at frame {report['worst_frame']}")


def check_config(path) -> None:
    """Fail at once, before the heavy imports, when ``--config`` is not a
    readable file (the message :func:`onlinecal.load_config` gives) or is a
    setup.toml."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, expected a TOML file")
    if not path.is_file():
        raise ConfigError(f"{path}: file not found")
    kind = toml_kind(path)
    if kind not in (None, "config"):
        raise ConfigError(f"{path}: {TOML_KINDS[kind]}, not a config; --config takes a TOML "
                          "file of [filter] and [scenario] tables")


def calibrate_log(logdir, args) -> dict:
    """Calibrate one log as ``onlinecal calibrate`` does: write ``args.out``
    (and the other outputs ``args`` asks for) and return the result."""
    import numpy as np

    from .calibrator import Calibrator
    from .io.logs import DeviceLog, read_log
    from .io.result import RunSummary, result_dict, write_result
    from .model.config import load_config

    log = read_log(logdir)
    if not len(log):
        raise LogError(f"{logdir}/samples.npz: holds no samples")
    cfg = load_config(args.config)
    setup = log.setup
    samples = list(log.samples())
    held = np.zeros(len(samples), bool)
    if args.holdout is not None:
        from .estimators.validation import held_out
        held = held_out(len(samples), args.holdout)
    if cfg.filter.estimate_time_offset and getattr(log, "joint_t", None) is not None:
        samples = list(log.samples(joints_at=_first_offset(setup, cfg, samples, held)))
    training = [s for s, h in zip(samples, held) if not h]
    cal = Calibrator(setup, cfg)
    recorder = None
    if args.rrd:
        from .viz.recorder import open_recording, recorder_for
        recording = open_recording(args.rrd, with_truth=False)
        recorder = recorder_for(setup, recording, every=args.log_every)
    history, used = [], []
    for k, s in enumerate(training):
        est = cal.step(s)
        history.append(est)
        if est.accepted:
            used.append(s)
        if recorder is not None:
            recorder.step(k, s, est, cal)
    if recorder is not None:
        recorder.finish()
        recording.disconnect()
    outcome = _device_outcome if isinstance(log, DeviceLog) else _image_outcome
    est, estimator, bound, extra, ref = outcome(logdir, args, cal, cfg, used, est)
    run = RunSummary(used=cal.used, rejected=cal.rejected, points_rejected=cal.points_rejected,
                     nis_sum=cal.nis_sum, nis_dof_sum=cal.nis_dof_sum, frame_dof=cal.meas_dim,
                     health=history[-1].health, recoveries=cal.recoveries, changes=cal.changes,
                     process_noise=cal.process_noise)
    result = result_dict(est, run, estimator=estimator, crlb=bound)
    result.update(extra)
    if hasattr(setup.robot, "limit_violations"):            # a URDF arm
        result["joint_limits"] = setup.robot.limit_violations(
            np.array([s.q for s in samples])).record()
    if held.any():
        result["validation"] = _validation(setup, cfg, used, samples, held, cal, est, ref)
    write_result(args.out, result)
    _write_outputs(logdir, args, cal, history, est)
    return result


def _write_outputs(logdir, args, cal, history, est) -> None:
    """``--history`` and the calibrated arm as asked: ``--export`` and
    ``--urdf`` (a modified-DH arm's table and a fresh URDF of it),
    ``--urdf-out`` and ``--kinematics-yaml`` (a URDF arm's own file with its
    joint origins calibrated, and those origins as a yaml)."""
    from .io.result import export_robot, write_history
    from .io.urdf import write_urdf

    if args.history:
        write_history(args.history, cal.params.names, history)
    source = getattr(cal.setup, "urdf", None)
    wanted = [o for o in ("export", "urdf") if getattr(args, o)]
    if source is not None and wanted:
        raise LogError(f"--{wanted[0]}: writes a modified-DH arm; {logdir}'s arm is a URDF: "
                       "use --urdf-out FILE (its own URDF, calibrated)")
    if source is None and args.urdf_out:
        raise LogError(f"--urdf-out: {logdir}'s arm is a modified-DH table, not a URDF; use "
                       "--urdf FILE (a URDF of the calibrated table)")
    corrected = cal.params.model(est.link_errors)
    if args.export:
        export_robot(args.export, corrected)
    if args.urdf:
        write_urdf(args.urdf, corrected)
    if args.urdf_out:
        from .io.urdf_edit import write_calibrated_urdf
        from .model.urdf import urdf_text
        errors = cal.params.vector(est.link_errors)[:cal.params.link_size]
        write_calibrated_urdf(args.urdf_out, urdf_text(source.path, source.packages,
                                                       source.xacro_args),
                              cal.setup.robot, errors, str(source.path), args.kinematics_yaml)


def _first_offset(setup, cfg, samples, held) -> float:
    """The time offset a first pass over the training frames estimates (0
    where it does not determine one). The run that counts reads each
    frame's joints from the log's joint stream at its stamp plus this
    offset, so the offset's second-order model (docs/model.md section 13)
    expands about a point near the truth: about the stamp, the third-order
    term biases a 50 ms offset by several of its 1-sigmas on a fast arm."""
    from .calibrator import Calibrator

    cal = Calibrator(setup, cfg)
    for s, h in zip(samples, held):
        if not h:
            est = cal.step(s)
    return est.time_offset["value"] or 0.0


def _image_outcome(logdir, args, cal, cfg, used, est):
    """The estimate, estimator name, bound and extra result keys of a camera log."""
    from .calibrator import motion_dict
    from .estimate import Estimate
    from .estimators.batch import BatchProblem, GaugeOptions, calibrate_batch, crlb
    from .estimators.frame_check import check_frame
    from .model.dynamics import MotionLayout
    from .model.parameters import TIME_OFFSET

    setup, fc = cal.setup, cfg.filter
    ref = cal.motion_point()
    estimator = cal.estimator
    offset_std = fc.time_offset_std if fc.estimate_time_offset else None
    options = GaugeOptions(fc.identifiability_threshold, fc.estimate_mount, offset_std)
    if args.batch:
        if ref is None:
            raise LogError(f"{logdir}: too few usable frames ({len(used)}) to start "
                           "the batch fit")
        # the batch fit has no gate: the per-frame pose test drops the outlier points
        gated = [c for c, _, _ in (check_frame(setup, s, fc.gate_probability, cal.noise)
                                   for s in used) if c is not None]
        b = calibrate_batch(BatchProblem(setup, gated, cal.noise), ref, _estimated(est), options)
        layout = MotionLayout(setup.motion_model, setup.translation_degree)
        errors, std = dict(b.errors), dict(b.std)
        offset = None
        if offset_std is not None:
            ident = b.identifiability.identifiable[TIME_OFFSET]
            value, sd = errors.pop(TIME_OFFSET), std.pop(TIME_OFFSET)
            offset = {"value": value if ident else None, "std": sd, "identifiable": ident}
        est = Estimate(t=est.t, stage="batch", link_errors=errors, link_std=std,
                       identifiable=b.identifiability.identifiable,
                       motion=motion_dict(setup, layout, b.ref.R, b.ref.x, b.ref.t),
                       frames_used=len(used), time_offset=offset)
        ref, estimator = b.ref, "batch"
    bound = None
    if ref is not None:
        # the bound of the calibrator's own noise model, as its 1-sigmas
        bound = crlb(BatchProblem(setup, used, cal.noise), ref, _estimated(est), options)
    extra = {"noise": {"pixel_sigma": cal.noise.sigma}} if cal.noise.estimated else {}
    return est, estimator, bound, extra, ref


def _estimated(est) -> dict:
    """Every estimated parameter of a camera estimate by name: the link
    errors, and the time offset when it is estimated (0 where undetermined)."""
    from .model.parameters import TIME_OFFSET
    if est.time_offset is None:
        return est.link_errors
    return {**est.link_errors, TIME_OFFSET: est.time_offset["value"] or 0.0}


def _device_outcome(logdir, args, cal, cfg, used, est):
    """:func:`_image_outcome` of a device log: the bound at the estimate, and
    the noise when it is estimated; ``--batch`` refits all used frames."""
    import numpy as np

    from .estimate import Estimate
    from .estimators.device.fit import device_crlb, fit_device
    from .io.result import device_poses

    f = cal.filter
    if f.x is None:
        raise LogError(f"{logdir}: too few usable frames ({len(used)}) for the first "
                       f"fit, which needs {f.identify_after}")
    names = cal.params.names
    errors, active, sigmas, estimator = f.e, f.active, f.sigmas, cal.estimator
    covariance = f.P
    if args.batch:
        b = fit_device(cal.setup, used, threshold_rank=cfg.filter.identifiability_threshold,
                       gate_probability=cfg.filter.gate_probability, sigmas=sigmas,
                       start=errors)
        errors, active, sigmas, estimator = b.errors, b.active, b.sigmas, "batch"
        covariance = b.covariance
        std = dict.fromkeys(names)
        std.update(zip((names[i] for i in active), np.sqrt(np.diag(b.covariance)).tolist()))
        est = Estimate(t=est.t, stage="batch", link_errors=dict(zip(names, errors.tolist())),
                       link_std=std, identifiable=b.identifiability.identifiable,
                       frames_used=int(b.inliers.sum()))
    bound = dict.fromkeys(names)
    bound.update(zip((names[i] for i in active),
                     device_crlb(cal.setup, used, errors, sigmas, active).tolist()))
    groups = set(cal.factor.groups)
    noise = {g: sigmas[g] for g in sorted(groups) if getattr(cal.setup, g) is None}
    if cal.setup.pixel_sigma is not None:       # a board pose log's, estimated by track
        noise["pixel_sigma"] = cal.setup.pixel_sigma
    extra = {"poses": device_poses(cal.setup, cal.factor, errors, active, covariance)}
    if noise:
        extra["noise"] = noise
    return est, estimator, bound, extra, None


def _validation(setup, cfg, used, samples, held, cal, est, ref) -> dict:
    """``result.json`` ``validation`` (docs/formats.md) of the held-out frames,
    scored with the nominal arm (what is not the arm fitted alone to the
    used frames) and with the calibrated one."""
    from .estimators import validation as v
    from .model.devices import DeviceSetup
    from .model.parameters import ParameterSet

    test = [s for s, h in zip(samples, held) if h]
    if isinstance(setup, DeviceSetup):
        before = v.device_scores(setup, test, v.nominal_fit(setup, used, cfg.filter))
        after = v.device_scores(setup, test, cal.params.vector(est.link_errors))
    else:
        if ref is None:
            raise LogError("--holdout: too few usable frames to estimate the object's motion")
        point, e = v.nominal_motion(setup, used, ref, cal.noise,
                                    cfg.filter.identifiability_threshold,
                                    cfg.filter.estimate_mount)
        before = v.image_scores(setup, test, point, cal.params, e)
        fc = cfg.filter
        params = ParameterSet(setup.robot, fc.estimate_mount,
                              time_offset=fc.estimate_time_offset)
        after = v.image_scores(setup, test, ref, params, params.vector(_estimated(est)))
    kind = "device" if isinstance(setup, DeviceSetup) else "camera"
    out = {"frames": len(test), "before": v.NOMINAL[kind]}
    for key in before:
        out[f"{key}_before"], out[f"{key}_after"] = before[key], after[key]
    return out


def register_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="calibrate from recorded logs, write result.json",
                       description="Run the calibrator over a recorded log directory; with "
                                   "--out-dir, over many (each as alone, on worker processes "
                                   "or a Ray cluster), with a fleet report DIR/fleet.json. "
                                   "Exit 1 when some of many logs failed.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="log directory (setup.toml, "
                                                          "samples.npz); several with --out-dir")
    p.add_argument("--config", help="TOML config ([filter] is used; default: built-in)")
    p.add_argument("--out", help="result file (default result.json)")
    p.add_argument("--history", metavar="CSV", help="write one row per frame")
    p.add_argument("--batch", action="store_true",
                   help="refine with the batch maximum-likelihood fit of all frames")
    p.add_argument("--holdout", type=float, metavar="F",
                   help="keep every round(1/F)-th frame out of the estimate and score the "
                        "nominal and the calibrated arm on them (result.json validation)")
    p.add_argument("--export", metavar="TOML", help="write the corrected modified-DH table")
    p.add_argument("--urdf", metavar="URDF", help="write the corrected arm as a URDF")
    p.add_argument("--urdf-out", metavar="URDF",
                   help="a URDF arm: write its own URDF with the chain's joint origins "
                        "calibrated (nothing else changed; a xacro is written expanded)")
    p.add_argument("--kinematics-yaml", metavar="YAML",
                   help="with --urdf-out: also write the calibrated joint origins, "
                        "joint: {x, y, z, roll, pitch, yaw}, for a xacro to read")
    p.add_argument("--rrd", metavar="FILE", help="record the run for the Rerun viewer")
    p.add_argument("--log-every", type=positive_int, default=1, metavar="K",
                   help="with --rrd: record every K-th frame (default 1)")
    many = p.add_argument_group(
        "many logs", "With --out-dir, DIR/<log name>/result.json per log (--history, --export, "
                     "--urdf and --rrd then name files written there) and DIR/fleet.json.")
    many.add_argument("--out-dir", metavar="DIR", help="folder of the per-log results and "
                                                       "fleet.json")
    many.add_argument("--workers", type=positive_int, metavar="N",
                      help="worker processes (default: one per core, at most one per log); "
                           "with --ray and no address, the local cluster's CPUs")
    many.add_argument("--ray", nargs="?", const="", metavar="ADDRESS",
                      help="run the logs on Ray: a local cluster, or the one at ADDRESS "
                           "(pip install 'onlinecal[ray]'); give it after the logs")
    many.add_argument("--compare", metavar="OLD_DIR",
                      help="name the parameters that moved by more than 3 sigma (the two "
                           "estimates' 1-sigmas combined) since the report in OLD_DIR")
    p.set_defaults(func=_calibrate)


def _track(args) -> int:
    frames = Path(args.frames)
    if not frames.exists():            # before the heavy imports: say it at once
        raise LogError(f"{frames}: not found (expected a folder with frames.csv, joints.csv "
                       "and a folder per camera, or a ROS bag)")
    setup = load_setup_of_kind(args.setup, ("camera",), "onlinecal track needs pixel cameras "
                               "([[camera]] tables) and markers ([object] dictionary)")
    from .io.bags import is_bag
    from .io.track import track, track_bag
    if is_bag(args.frames):
        if not (args.joints and args.images):
            raise OnlinecalError(f"{args.frames}: a bag needs --joints TOPIC and "
                                 "--images TOPIC[,TOPIC...]")
        result = track_bag(args.frames, setup, args.out, args.joints, args.images.split(","),
                           progress=sys.stderr)
    else:
        result = track(args.frames, setup, args.out, progress=sys.stderr)
    found = result.corners()
    each = setup.object_points.shape[0] * len(result.t)
    skipped = ", ".join(f"{n} {why}" for why, n in result.skipped.items())
    print(f"tracked {args.frames}: {len(result.t)} frames; corners found per camera: "
          + ", ".join(f"{c.name} {n} of {each}" for c, n in zip(setup.rig.cameras, found))
          + (f"; images skipped (board): {skipped}" if skipped else "")
          + (f"; board posed in {int(result.posed.sum())} frames (a pose log; corner noise "
             f"{result.sigma:.3g} px, {result.dropped} corners off their fit dropped)"
             if result.posed is not None else "")
          + "".join(f"; nominal pose {k} {v:.3g} rad off the closed-form hand-eye solution: "
                    "replaced by it" for k, v in getattr(result, "replaced", {}).items())
          + (f"; {result.outside} frames outside the joint stream's times or in a gap of it "
             "(q NaN: calibrate rejects them as non_finite)"
             if result.outside else "")
          + (f"; {result.unreadable.sum()} unreadable images skipped (images_skipped in the "
             "log)" if result.unreadable.any() else "") + f"; wrote {args.out}")
    return 0


#: the kinds of TOML file the commands take, by the tables that make each
TOML_KINDS = {"config": "a config ([filter], [scenario])",
              "stereo": "a stereo setup in normalised image coordinates ([stereo])",
              "camera": "a camera setup ([[camera]] tables: pixels)",
              "device": "a device setup ([measurement]: a pose or position sensor)"}


def toml_kind(path) -> str | None:
    """Which of :data:`TOML_KINDS` the file at ``path`` is, read from its
    top-level tables; None when it does not parse or is none of them (the
    file's own loader then says what is wrong)."""
    import tomllib
    try:
        tables = set(tomllib.loads(Path(path).read_text()))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return None
    if "robot" not in tables:
        return "config" if tables and tables <= {"filter", "scenario"} else None
    for kind, table in (("device", "measurement"), ("camera", "camera"), ("stereo", "stereo")):
        if table in tables:
            return kind
    return None


def load_setup_of_kind(path, kinds: tuple, needs: str):
    """:func:`onlinecal.load_setup` of ``path``, whose kind (:func:`toml_kind`)
    must be one of ``kinds``; otherwise a :class:`SetupError` in one line,
    before the heavy imports, naming the file, what it holds and what the
    command ``needs``."""
    if not Path(path).is_file():
        raise SetupError(f"{path}: file not found")
    kind = toml_kind(path)
    if kind is not None and kind not in kinds:
        raise SetupError(f"{path}: {TOML_KINDS[kind]}; {needs}")
    from .model.setup import load_setup
    return load_setup(path)


def register_track(sub) -> None:
    p = sub.add_parser("track", help="detect marker corners in a folder of images or a ROS bag, "
                                     "write a log",
                       description="Detect the setup's markers in every image of every camera "
                                   "(FRAMES/<camera>/<frame>.png, FRAMES/frames.csv, or a ROS 1 "
                                   "/ ROS 2 bag's image topics), interpolate the joint stream "
                                   "(FRAMES/joints.csv, or the bag's JointState topic) at the "
                                   "frame times and write a log that onlinecal calibrate takes.")
    p.add_argument("frames", metavar="FRAMES|BAG",
                   help="folder with frames.csv, joints.csv and a folder per camera; or a ROS "
                        "bag (a .bag file, or a ROS 2 bag folder with metadata.yaml)")
    p.add_argument("--joints", metavar="TOPIC", help="bag: the sensor_msgs/JointState topic")
    p.add_argument("--images", metavar="TOPIC[,TOPIC...]",
                   help="bag: one sensor_msgs/Image or CompressedImage topic per camera, in "
                        "[[camera]] order")
    p.add_argument("--setup", required=True, help="setup.toml with [[camera]] and markers")
    p.add_argument("--out", required=True, help="log directory to write")
    p.set_defaults(func=_track)


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except OnlinecalError as e:
        print(f"onlinecal {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"onlinecal {args.command}: interrupted", file=sys.stderr)
        return 130
    except OSError as e:                   # an output path that cannot be written
        print(f"onlinecal {args.command}: error: {e.filename}: {e.strerror}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
