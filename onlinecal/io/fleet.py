"""Many logs at once: ``onlinecal calibrate LOG [LOG ...] --out-dir DIR
[--workers N] [--ray [ADDRESS]] [--compare OLD_DIR]``.

Each log is calibrated exactly as ``onlinecal calibrate LOG`` calibrates it
alone (:func:`onlinecal.cli.calibrate_log`, on a worker of
:func:`onlinecal.io.parallel.run_tasks`): ``DIR/<log folder name>/result.json``
is byte for byte the file the single command writes, and the other outputs
asked for (``--history``, ``--export``, ``--urdf``, ``--rrd``: file names) go
beside it. ``DIR/fleet.json`` (docs/performance.md, "Many logs")::

    {"logs": {name: {"ok": bool, "error": str | null, "result": "name/result.json" | null}},
     "moved": {name: [parameters that moved > 3 sigma since OLD_DIR]}}

A log that fails (a bad file, too few usable frames) has ``ok`` false and
its one-line error; the others complete. A parameter has moved when its two
estimates differ by more than ``MOVED_SIGMAS`` times their combined 1-sigma,
``sqrt(std_old^2 + std_new^2)`` (the two shifts' estimates are independent),
among the parameters identifiable in both; ``moved`` lists, for each log
that succeeded in both reports, those parameters in the result's order
(``{}`` without ``--compare``).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import traceback
from dataclasses import dataclass
from pathlib import Path

from ..errors import OnlinecalError

__all__ = ["FLEET_FILE", "MOVED_SIGMAS", "LogOutcome", "calibrate_fleet", "calibrate_task",
           "moved_parameters"]

FLEET_FILE = "fleet.json"
RESULT_FILE = "result.json"
#: a parameter has moved when its change exceeds this many combined 1-sigmas
MOVED_SIGMAS = 3.0
#: the per-log outputs that take a file name in each log's folder
PER_LOG_OUTPUTS = ("history", "export", "urdf", "urdf_out", "kinematics_yaml", "rrd")
#: what a worker needs of the command's arguments
_OPTIONS = ("config", "batch", "holdout", "log_every", *PER_LOG_OUTPUTS)


@dataclass(frozen=True)
class LogOutcome:
    """One log's calibration: its result (``result.json``'s content), or the
    one-line error it failed with."""
    name: str
    result: dict | None
    error: str | None = None


def calibrate_task(task: tuple[str, str, str, str, argparse.Namespace]) -> LogOutcome:
    """Calibrate the log ``task[1]`` (as the user named it; ``task[2]``
    absolute) into the folder ``task[3]/task[0]`` with the options
    ``task[4]``: the function a worker runs. An error names the log's files
    as the user named them, as when the log is calibrated alone."""
    from ..cli import calibrate_log

    name, given, logdir, out_dir, options = task
    folder = Path(out_dir) / name
    args = argparse.Namespace(**vars(options), out=str(folder / RESULT_FILE))
    for option in PER_LOG_OUTPUTS:
        if getattr(args, option):
            setattr(args, option, str(folder / getattr(args, option)))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return LogOutcome(name, calibrate_log(Path(logdir), args))
    except OnlinecalError as e:
        error = str(e).replace(logdir, given)
    except OSError as e:
        error = f"{e.filename}: {e.strerror}"
    except Exception as e:             # a fault of onlinecal's: the other logs go on
        traceback.print_exc()
        error = f"{type(e).__name__}: {e} (a fault of onlinecal's; the traceback is on stderr)"
    if folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()
    return LogOutcome(name, None, error)


def _tasks(args) -> list:
    """The workers' tasks, after every check of the arguments (exit 2)."""
    if args.out is not None:
        raise OnlinecalError(f"--out {args.out}: with --out-dir each log's result is "
                             f"DIR/<log name>/{RESULT_FILE}")
    for option in PER_LOG_OUTPUTS:
        value = getattr(args, option)
        if value is not None and (Path(value).name != value or value == RESULT_FILE):
            raise OnlinecalError(f"--{option.replace('_', '-')} {value}: with --out-dir, a "
                                 f"file name (no folder, not {RESULT_FILE}) written in each "
                                 "log's folder")
    names = [Path(log).resolve().name for log in args.logs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise OnlinecalError(f"logs named {twice} more than once: DIR/<log folder name> must "
                             "be one folder per log")
    out_dir = Path(args.out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise OnlinecalError(f"--out-dir {out_dir}: exists and is not a directory")
    options = argparse.Namespace(**{k: getattr(args, k) for k in _OPTIONS})
    return [(name, str(Path(log)), str(Path(log).resolve()), str(out_dir.resolve()), options)
            for name, log in zip(names, args.logs)]


def _old_report(old_dir) -> dict | None:
    """``OLD_DIR/fleet.json`` (None without ``--compare``)."""
    if old_dir is None:
        return None
    path = Path(old_dir) / FLEET_FILE
    try:
        report = json.loads(path.read_text())
        report["logs"].items()
    except FileNotFoundError:
        raise OnlinecalError(f"--compare {old_dir}: no {FLEET_FILE} (the --out-dir of an "
                             "earlier run)") from None
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
        raise OnlinecalError(f"--compare {path}: not a fleet report ({e})") from None
    return report


def moved_parameters(old: dict, new: dict) -> dict:
    """The parameters of two ``result.json`` contents whose change exceeds
    ``MOVED_SIGMAS`` combined 1-sigmas: name -> the change in those sigmas,
    in ``new``'s order; only parameters identifiable with a 1-sigma in both."""
    moved = {}
    for name, p in new["parameters"].items():
        q = old["parameters"].get(name)
        if q is None or not (p["identifiable"] and q["identifiable"]) \
                or p["std"] is None or q["std"] is None:
            continue
        z = (p["error"] - q["error"]) / math.hypot(p["std"], q["std"])
        if abs(z) > MOVED_SIGMAS:
            moved[name] = z
    return moved


def _compare(old_dir, report: dict, outcomes) -> dict:
    """name -> :func:`moved_parameters` of each log that succeeded here and in ``report``."""
    moved = {}
    for o in outcomes:
        entry = report["logs"].get(o.name)
        if o.result is None or not entry or not entry.get("ok"):
            continue
        path = Path(old_dir) / entry["result"]
        try:
            moved[o.name] = moved_parameters(json.loads(path.read_text()), o.result)
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise OnlinecalError(f"--compare {path}: not a result.json ({e})") from None
    return moved


def calibrate_fleet(args) -> int:
    """``onlinecal calibrate`` with ``--out-dir``: 0 when every log succeeded,
    1 when some failed."""
    from ..model.config import load_config
    from .logs import write_atomic
    from .parallel import run_tasks

    tasks = _tasks(args)
    old = _old_report(args.compare)
    load_config(args.config)                 # a bad config fails every log: say it once
    outcomes = run_tasks(calibrate_task, tasks, args.workers, args.ray)
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)     # when every log failed
    moved = {} if old is None else _compare(args.compare, old, outcomes)
    report = {"logs": {o.name: {"ok": o.result is not None, "error": o.error,
                                "result": f"{o.name}/{RESULT_FILE}" if o.result else None}
                       for o in outcomes},
              "moved": {name: list(m) for name, m in moved.items()}}
    write_atomic(Path(args.out_dir) / FLEET_FILE, json.dumps(report, indent=2) + "\n")
    print(fleet_table(outcomes, moved))
    failed = [o for o in outcomes if o.result is None]
    print(f"calibrated {len(outcomes) - len(failed)} of {len(outcomes)} logs into "
          f"{args.out_dir}/ ({FLEET_FILE})" + (f"; {len(failed)} failed" if failed else ""))
    for o in failed:
        print(f"onlinecal calibrate: {o.name}: error: {o.error}", file=sys.stderr)
    return 1 if failed else 0


def _largest(result: dict, count: int = 2) -> str:
    """The ``count`` link errors largest in their 1-sigmas: ``name=error (k sd)``."""
    ranked = sorted(((abs(p["error"] / p["std"]), n, p["error"])
                     for n, p in result["parameters"].items() if p["identifiable"] and p["std"]),
                    reverse=True)
    return ", ".join(f"{n}={e:.4g} ({z:.0f} sd)" for z, n, e in ranked[:count]) or "-"


def _held_out(result: dict) -> str:
    """The held-out RMS before -> after of the first score ``--holdout`` gave."""
    v = result.get("validation")
    key = next((k for k in ("position", "pixels", "rotation")
                if v and f"rms_{k}_before" in v), None)
    if key is None:
        return "-"
    return f"{key} {v[f'rms_{key}_before']:.4g} -> {v[f'rms_{key}_after']:.4g}"


def fleet_table(outcomes, moved: dict) -> str:
    """The fleet report as a table: per log, frames used and rejected, health,
    held-out before -> after, the largest link errors, what moved."""
    head = (f"{'log':<16} {'used':>5} {'rej':>4} {'health':<12} {'held-out rms':<26} "
            "largest link errors" + ("; moved (sd)" if moved else ""))
    lines = [head, "-" * len(head)]
    for o in outcomes:
        if o.result is None:
            lines.append(f"{o.name:<16} failed: {o.error}")
            continue
        r = o.result
        row = (f"{o.name:<16} {r['samples']['used']:>5} {r['samples']['rejected']:>4} "
               f"{r['consistency']['health']:<12} {_held_out(r):<26} {_largest(r)}")
        if o.name in moved:
            row += "; moved: " + (", ".join(f"{n} {z:+.1f}" for n, z in moved[o.name].items())
                                  or "none")
        lines.append(row)
    return "\n".join(lines)
