"""The ``onlinecal`` command line (docs/formats.md).

Subcommands come from the ``onlinecal.commands`` entry-point group: each
entry point is a function ``register(subparsers)`` that adds its parser and
sets ``func``. The simulator registers ``simulate`` this way, so onlinecal
never imports sim/. Exit status: 0 success, 2 bad input (one line naming the
file and key, never a traceback).
"""

from __future__ import annotations

import argparse
import sys
from importlib.metadata import entry_points
from pathlib import Path

from . import __version__
from .errors import LogError, OnlinecalError

__all__ = ["build_parser", "check_output", "main", "positive_int", "register_calibrate",
           "register_track"]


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
    import numpy as np

    from .calibrator import Calibrator
    from .io.logs import DeviceLog, read_log
    from .io.result import export_robot, result_dict, write_history, write_result
    from .io.urdf import write_urdf
    from .model.config import load_config

    for option in ("out", "history", "export", "urdf", "rrd"):
        check_output(f"--{option}", getattr(args, option))
    log = read_log(args.logdir)
    if not len(log):
        raise LogError(f"{args.logdir}/samples.npz: holds no samples")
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
        if isinstance(log, DeviceLog):
            raise LogError(f"{args.logdir}: --rrd records camera logs only")
        from .viz.recorder import Recorder, open_recording
        recording = open_recording(args.rrd, with_truth=False)
        recorder = Recorder(setup, recording, every=args.log_every)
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
    est, estimator, bound, extra, ref = outcome(args, cal, cfg, used, est)
    names = cal.params.names
    result = result_dict(est, used=cal.used, rejected=cal.rejected,
                         points_rejected=cal.points_rejected, nis_sum=cal.nis_sum,
                         nis_dof_sum=cal.nis_dof_sum, frame_dof=cal.meas_dim,
                         estimator=estimator, crlb=bound, health=history[-1].health,
                         recoveries=cal.recoveries)
    result.update(extra)
    if held.any():
        result["validation"] = _validation(setup, cfg, used, samples, held, cal, est, ref)
    write_result(args.out, result)
    if args.history:
        write_history(args.history, names, history)
    corrected = cal.params.model(est.link_errors)
    if args.export:
        export_robot(args.export, corrected)
    if args.urdf:
        write_urdf(args.urdf, corrected)
    ident = [n for n in names if est.identifiable[n]]
    print(f"calibrated {args.logdir}: {cal.used} frames used, "
          f"{sum(cal.rejected.values())} rejected; {len(ident)} identifiable, pinned "
          f"{[n for n in names if n not in ident]}; estimator {estimator}; wrote {args.out}")
    if "noise" in result:
        print("estimated noise: " + ", ".join(f"{k} {v:.4g}" for k, v in result["noise"].items()))
    if "validation" in result:
        v = result["validation"]
        for key in ("position", "rotation", "pixels"):
            if f"rms_{key}_before" in v:
                print(f"held-out {v['frames']} frames: rms {key} {v[f'rms_{key}_before']:.6g} "
                      f"before, {v[f'rms_{key}_after']:.6g} after")
    return 0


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


def _image_outcome(args, cal, cfg, used, est):
    """The estimate, estimator name, bound and extra result keys of a camera log."""
    from .calibrator import motion_dict
    from .estimate import Estimate
    from .estimators.batch import calibrate_batch, crlb
    from .estimators.frame_check import check_frame
    from .model.dynamics import MotionLayout
    from .model.parameters import TIME_OFFSET

    setup, fc = cal.setup, cfg.filter
    ref = cal.motion_point()
    estimator = cal.estimator
    offset_std = fc.time_offset_std if fc.estimate_time_offset else None
    if args.batch:
        if ref is None:
            raise LogError(f"{args.logdir}: too few usable frames ({len(used)}) to start "
                           "the batch fit")
        # the batch fit has no gate: the per-frame pose test drops the outlier points
        gated = [c for c, _, _ in (check_frame(setup, s, fc.gate_probability, cal.noise)
                                   for s in used) if c is not None]
        b = calibrate_batch(setup, gated, ref, _estimated(est),
                            threshold=fc.identifiability_threshold,
                            estimate_mount=fc.estimate_mount, noise=cal.noise,
                            time_offset_std=offset_std)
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
        bound = crlb(setup, used, ref, _estimated(est), fc.identifiability_threshold,
                     fc.estimate_mount, noise=cal.noise, time_offset_std=offset_std)
    extra = {"noise": {"pixel_sigma": cal.noise.sigma}} if cal.noise.estimated else {}
    return est, estimator, bound, extra, ref


def _estimated(est) -> dict:
    """Every estimated parameter of a camera estimate by name: the link
    errors, and the time offset when it is estimated (0 where undetermined)."""
    from .model.parameters import TIME_OFFSET
    if est.time_offset is None:
        return est.link_errors
    return {**est.link_errors, TIME_OFFSET: est.time_offset["value"] or 0.0}


def _device_outcome(args, cal, cfg, used, est):
    """:func:`_image_outcome` of a device log: the bound at the estimate, and
    the noise when it is estimated; ``--batch`` refits all used frames."""
    import numpy as np

    from .estimate import Estimate
    from .estimators.device.fit import device_crlb, fit_device

    f = cal.filter
    if f.x is None:
        raise LogError(f"{args.logdir}: too few usable frames ({len(used)}) for the first "
                       f"fit, which needs {f.identify_after}")
    names = cal.params.names
    errors, active, sigmas, estimator = f.e, f.active, f.sigmas, cal.estimator
    if args.batch:
        b = fit_device(cal.setup, used, threshold_rank=cfg.filter.identifiability_threshold,
                       gate_probability=cfg.filter.gate_probability, sigmas=sigmas,
                       start=errors)
        errors, active, sigmas, estimator = b.errors, b.active, b.sigmas, "batch"
        std = dict.fromkeys(names)
        std.update(zip((names[i] for i in active), np.sqrt(np.diag(b.covariance)).tolist()))
        est = Estimate(t=est.t, stage="batch", link_errors=dict(zip(names, errors.tolist())),
                       link_std=std, identifiable=b.identifiability.identifiable,
                       frames_used=int(b.inliers.sum()))
    bound = dict.fromkeys(names)
    bound.update(zip((names[i] for i in active),
                     device_crlb(cal.setup, used, errors, sigmas, active).tolist()))
    groups = set(cal.setup.factor().groups)
    noise = {g: sigmas[g] for g in sorted(groups) if getattr(cal.setup, g) is None}
    return est, estimator, bound, ({"noise": noise} if noise else {}), None


def _validation(setup, cfg, used, samples, held, cal, est, ref) -> dict:
    """``result.json`` ``validation`` (docs/formats.md) of the held-out frames,
    scored with the nominal arm (what is not the arm fitted alone to the
    used frames) and with the calibrated one."""
    from .estimators import validation as v
    from .model.parameters import ParameterSet

    test = [s for s, h in zip(samples, held) if h]
    if cal.device:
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
    out = {"frames": len(test)}
    for key in before:
        out[f"{key}_before"], out[f"{key}_after"] = before[key], after[key]
    return out


def register_calibrate(sub) -> None:
    p = sub.add_parser("calibrate", help="calibrate from a recorded log, write result.json",
                       description="Run the calibrator over a recorded log directory.")
    p.add_argument("logdir", help="log directory (setup.toml, samples.npz)")
    p.add_argument("--config", help="TOML config ([filter] is used; default: built-in)")
    p.add_argument("--out", default="result.json", help="result file (default result.json)")
    p.add_argument("--history", metavar="CSV", help="write one row per frame")
    p.add_argument("--batch", action="store_true",
                   help="refine with the batch maximum-likelihood fit of all frames")
    p.add_argument("--holdout", type=float, metavar="F",
                   help="keep every round(1/F)-th frame out of the estimate and score the "
                        "nominal and the calibrated arm on them (result.json validation)")
    p.add_argument("--export", metavar="TOML", help="write the corrected modified-DH table")
    p.add_argument("--urdf", metavar="URDF", help="write the corrected arm as a URDF")
    p.add_argument("--rrd", metavar="FILE", help="record the run for the Rerun viewer")
    p.add_argument("--log-every", type=positive_int, default=1, metavar="K",
                   help="with --rrd: record every K-th frame (default 1)")
    p.set_defaults(func=_calibrate)


def _track(args) -> int:
    from .io.bags import is_bag
    from .io.track import track, track_bag
    from .model.setup import load_setup
    setup = load_setup(args.setup)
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
          + (f"; {result.outside} frames outside the joint stream's times or in a gap of it "
             "(q NaN: calibrate rejects them as non_finite)"
             if result.outside else "") + f"; wrote {args.out}")
    return 0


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
