"""``onlinecal plan``: a sequence of joint configurations to record for a
device setup, with the 1-sigma each pose is predicted to leave, written as
the list of named joint states a motion script replays (``poses.yaml``).

The poses are :meth:`onlinecal.Calibrator.suggest`'s greedy picks from
``--candidates`` configurations drawn uniformly inside ``+/- --joint-range``
on every joint (the setups carry no joint limits: give the range the arm
may reach), for a calibrator that has seen the ``--log`` frames (or none).
``--until-std X`` stops at the first pose after which every identifiable
parameter's predicted 1-sigma is at most X (radians and the length unit
alike); ``--until-tool-rms X`` at the first whose predicted tool RMS
(:attr:`onlinecal.estimators.planning.Suggestion.predicted_tool_rms`,
over the candidates) is at most X.
"""

from __future__ import annotations

import argparse
import math

from ..errors import LogError, SetupError

__all__ = ["plan_poses", "register_plan"]

# The command line loads every command's register function: the heavy
# imports wait inside the functions that run the command.


def plan_poses(cal, frames: int, candidates: int, seed: int, joint_range: float,
               until_std=None, until_tool_rms=None) -> dict:
    """The ``poses.yaml`` record (docs/formats.md): ``joint_names`` and
    ``poses``, each ``name``, ``positions``, ``gain`` (nats),
    ``predicted_tool_rms`` and ``predicted_std`` (name -> 1-sigma) after it;
    ``cal`` an :class:`onlinecal.Calibrator` of a device setup."""
    import numpy as np
    n = cal.setup.robot.n
    rng = np.random.default_rng(seed)
    q = rng.uniform(-joint_range, joint_range, (candidates, n))
    pick = cal.suggest(q, k=frames)
    names = list(pick.predicted_std)
    poses = []
    for j, i in enumerate(pick.indices):
        std = pick.std_path[j]
        tool = float(pick.predicted_tool_rms[j])
        poses.append({"name": f"pose_{j:03d}", "positions": q[i].tolist(),
                      "gain": float(pick.gain[j]), "predicted_tool_rms": tool,
                      "predicted_std": dict(zip(names, std.tolist()))})
        if (until_std is not None and std.max() <= until_std) or \
                (until_tool_rms is not None and tool <= until_tool_rms):
            break
    return {"joint_names": [f"joint{k + 1}" for k in range(n)], "poses": poses}


def _plan(args) -> int:
    import yaml

    from ..calibrator import Calibrator
    from ..cli import check_output
    from ..model.config import load_config
    from ..model.devices import DeviceSetup
    from ..model.setup import load_setup
    check_output("--out", args.out)
    setup = load_setup(args.setup)
    if not isinstance(setup, DeviceSetup):
        raise SetupError(f"{args.setup}: plan needs a device setup ([measurement] of a pose "
                         "or position device); camera setups: Calibrator.suggest after the "
                         "first fit")
    cal = Calibrator(setup, load_config(args.config))
    if args.log is not None:
        from .logs import DeviceLog, read_log
        log = read_log(args.log)
        if not isinstance(log, DeviceLog):
            raise LogError(f"{args.log}: not a device log (plan continues a device log)")
        for s in log.samples():
            cal.step(s)
    out = plan_poses(cal, args.frames, args.candidates, args.seed, args.joint_range,
                     args.until_std, args.until_tool_rms)
    with open(args.out, "w") as fh:
        yaml.safe_dump(out, fh, sort_keys=False)
    last = out["poses"][-1] if out["poses"] else None
    print(f"planned {len(out['poses'])} poses for {args.setup}"
          + ("" if last is None else
             f": largest predicted 1-sigma {max(last['predicted_std'].values()):.4g}, "
             f"tool RMS {last['predicted_tool_rms']:.4g}") + f"; wrote {args.out}")
    return 0


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number, got {text}")
    return v


_HELP = "the joint configurations to record next (device setups), write poses.yaml"
_DESCRIPTION = ("Greedy next-best configurations for a pose or position device, from random "
                "candidates inside --joint-range, after the frames of --log (or none); each "
                "pose with its gain and the 1-sigma and tool RMS it is predicted to leave "
                "(docs/formats.md).")


def register_plan(sub) -> None:
    from ..cli import positive_int
    p = sub.add_parser("plan", help=_HELP, description=_DESCRIPTION)
    p.add_argument("setup", metavar="SETUP", help="setup.toml of a pose or position device")
    p.add_argument("--frames", type=positive_int, required=True, help="poses to plan (at most)")
    p.add_argument("--log", help="device log directory to continue from")
    p.add_argument("--config", help="TOML config ([filter] is used; default: built-in)")
    p.add_argument("--candidates", type=positive_int, default=2000,
                   help="random configurations to choose from (default 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the candidates (default 0)")
    p.add_argument("--joint-range", type=_positive_float, default=math.pi, metavar="RAD",
                   help="candidates uniform in +/- RAD on every joint (default pi)")
    p.add_argument("--until-std", type=_positive_float, metavar="X",
                   help="stop once every predicted 1-sigma is <= X")
    p.add_argument("--until-tool-rms", type=_positive_float, metavar="X",
                   help="stop once the predicted tool RMS is <= X (length unit)")
    p.add_argument("--out", required=True, help="poses.yaml to write")
    p.set_defaults(func=_plan)
