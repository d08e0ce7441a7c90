"""The result file (``result.json``), the per-frame history (CSV) and the
corrected-model export (docs/formats.md)."""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from .. import __version__
from ..estimate import Estimate
from ..model.kinematics import RobotModel
from ..model.parameters import TIME_OFFSET
from ..model.tables import robot_table
from .logs import dumps_toml, write_atomic

__all__ = ["RunSummary", "device_poses", "export_robot", "history_csv", "result_dict",
           "write_history", "write_result"]


@dataclass(frozen=True, eq=False)
class RunSummary:
    """What a run did with its frames, as ``result.json`` reports it: frames
    ``used``, the ``rejected`` count by reason, the ``points_rejected``, the
    NIS sum ``nis_sum`` over ``nis_dof_sum`` degrees of freedom, how often
    ``[filter] recover`` restored the last healthy state (``recoveries``)
    and every change the estimator detected (``changes``,
    ``Estimate.change`` in order), all counters of :class:`onlinecal.Calibrator`
    of the same names; ``frame_dof`` the degrees of freedom of one full
    frame (``Calibrator.meas_dim``) and ``health`` the divergence watch at
    the last frame (``Estimate.health``); ``process_noise`` the fitted
    ``"auto"`` rates by group (``Calibrator.process_noise``), None without."""

    used: int
    rejected: Mapping
    points_rejected: int
    nis_sum: float
    nis_dof_sum: int
    frame_dof: int
    health: str = "ok"
    recoveries: int = 0
    changes: Iterable = ()
    process_noise: Mapping | None = None


def result_dict(est: Estimate, run: RunSummary, *, estimator: str,
                crlb: dict | None = None) -> dict:
    """``result.json`` content of the estimate ``est`` of the ``estimator``
    after the ``run``, with the bound ``crlb`` (by name) when given.
    ``consistency.nis_mean`` is the NIS per degree of freedom over the run
    (1 for a consistent filter); ``nis_dof`` the degrees of freedom of one
    full frame; ``time_offset`` (when estimated) the camera-to-joint time
    offset with its bound."""
    params = {}
    for name, value in est.link_errors.items():
        entry = {"error": value, "std": est.link_std[name],
                 "identifiable": est.identifiable[name],
                 "estimated": name not in est.not_estimated}
        if crlb is not None:
            entry["crlb"] = crlb.get(name)
        params[name] = entry
    out = {
        "parameters": params,
        "motion": est.motion,
        "samples": {"used": run.used, "rejected": int(sum(run.rejected.values())),
                    "reasons": dict(sorted(run.rejected.items())),
                    "points_rejected": run.points_rejected},
        "consistency": {"nis_mean": (run.nis_sum / run.nis_dof_sum) if run.nis_dof_sum else None,
                        "nis_dof": run.frame_dof, "health": run.health,
                        "recoveries": run.recoveries},
        "changes": [dict(c) for c in run.changes],
        "estimator": estimator,
        "version": __version__,
    }
    if run.process_noise is not None:
        out["process_noise"] = dict(run.process_noise)
    if est.time_offset is not None:
        out["time_offset"] = dict(est.time_offset)
        if crlb is not None:
            out["time_offset"]["crlb"] = crlb.get(TIME_OFFSET)
    return out


def _pose_entry(T, cov, pinned) -> dict:
    """One ``"poses"`` entry: the pose ``T`` (4, 4) and the 1-sigmas of its
    error's covariance ``cov`` (6, 6; a left rotation perturbation in the
    frame of attachment, then the translation: the estimator's), the
    rotation's turned into the right-hand perturbation's (``R^T C R``)."""
    import numpy as np

    from ..model.tables import pose_table
    R = T[:3, :3]
    rot = R.T @ cov[:3, :3] @ R
    std = np.sqrt(np.concatenate([np.diag(rot), np.diag(cov[3:, 3:])]))
    out = {**pose_table(T), "std": std.tolist()}
    if pinned:
        out["pinned"] = pinned
    return out


def device_poses(setup, factor, errors, active, covariance) -> dict:
    """``result.json`` ``"poses"`` of a device log (docs/formats.md): the
    pose on the flange (frame {n}) and the one in the world at ``errors``
    (the estimate, by parameter index), their 1-sigmas from ``covariance``
    of the ``active`` parameters (a pinned one held at 0, and named under
    ``"pinned"``). Named as the mounting is: a sensor on the flange is the
    ``"mount"`` and its target in the world the ``"target"``; a sensor in
    the world is ``"camera_<name>"`` (``"sensor"`` for another device) and
    its target on the flange the ``"target"``."""
    import numpy as np

    params = factor.params
    names, size = params.names, params.size
    full = np.zeros((size, size))
    idx = np.asarray(active, int)
    full[np.ix_(idx, idx)] = covariance
    e = params.vector(errors)
    poses = {}
    for block, T in ((slice(size - 12, size - 6), params.model(e).mount),
                     (slice(size - 6, size), factor.world_pose(e))):
        pinned = [n for i, n in enumerate(names[block], block.start) if i not in set(idx)]
        poses[block.start] = _pose_entry(T, full[block, block], pinned)
    on_flange, in_world = poses[size - 12], poses[size - 6]
    if setup.sensor == "flange":
        return {"mount": on_flange, "target": in_world}
    world = "sensor" if setup.camera is None else f"camera_{setup.camera}"
    return {"target": on_flange, world: in_world}


def write_result(path, result: dict) -> None:
    write_atomic(path, json.dumps(result, indent=2) + "\n")


def history_csv(names: Iterable[str], estimates: Iterable[Estimate]) -> str:
    """One row per frame: sample, t, accepted, reason, stage, nis, nis_dof,
    then ``<name>`` (error) and ``<name>_std`` for every link parameter."""
    names = list(names)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["sample", "t", "accepted", "reason", "stage", "nis", "nis_dof"]
               + [c for n in names for c in (n, f"{n}_std")])
    for k, e in enumerate(estimates):
        w.writerow([k, repr(e.t), int(e.accepted), e.reason or "", e.stage,
                    "" if e.nis is None else repr(e.nis), "" if e.nis_dof is None else e.nis_dof]
                   + [c for n in names for c in (repr(e.link_errors[n]),
                                                 "" if e.link_std[n] is None
                                                 else repr(e.link_std[n]))])
    return buf.getvalue()


def write_history(path, names, estimates) -> None:
    write_atomic(path, history_csv(names, estimates))


def export_robot(path, robot: RobotModel) -> None:
    """Write the corrected modified-DH table (``[robot]`` of setup.toml)."""
    table = robot_table(robot)
    write_atomic(path, "# corrected modified-DH table (onlinecal " + __version__ + ")\n"
                 + dumps_toml({"robot": table}))
