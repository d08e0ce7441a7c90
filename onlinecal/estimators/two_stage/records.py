"""The two-stage filter's state as plain values and arrays, and back.

:meth:`.filter.TwoStageFilter.state` / ``load_state``: what a checkpoint
(:mod:`onlinecal.checkpoint`) and the calibrator's restart copies hold.
The record carries everything a step depends on and no objects; the
filter's constant parts (setup, config, workspace) and what follows from
the record (the stacked ``x``, the slot indices, stage 1's previous
attitude) are rebuilt on load, so a restored filter continues
bit-identically.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..identifiability import Identifiability
from .equations import frame_from, frame_record
from .identifiability import combine, untested
from .switch import SwitchReplay
from .translation_stage import TranslationStage

if TYPE_CHECKING:
    from .filter import TwoStageFilter

__all__ = ["filter_state", "load_filter_state"]


def filter_state(f: TwoStageFilter) -> dict:
    """Everything filter ``f``'s ``step`` depends on: arrays and plain values."""
    r, s = f.rotation, f.translation
    n, frames = f.setup.robot.n, f._frames
    return {
        "stage": f.stage, "count": f.count,
        "frames": {k: np.array([getattr(fr, k) for fr in frames], float).reshape(-1, *shape)
                   for k, shape in (("t", ()), ("q", (n,)), ("H", (4, 4)), ("C", (6, 6)))},
        "last": None if f._last is None else frame_record(f._last),
        "k0": f.k0, "ident1": _record(f._ident1), "ident2": _record(f._ident2),
        "carried": "\n".join(f._carried),
        "rotation": None if r is None else r.state(),
        "translation": None if s is None else s.state(), "joint": f.joint,
        "queue": [frame_record(fr) for fr in f._queue], "behind": f._behind,
        "switch": None if f._switch is None else f._switch.state(),
    }


def load_filter_state(f: TwoStageFilter, st: dict) -> None:
    """Inverse of :func:`filter_state` on a filter ``f`` built from the same
    setup and config."""
    f.stage, f.count, f.k0 = st["stage"], st["count"], st["k0"]
    fr = st["frames"]
    f._frames = [frame_from(dict(zip(fr, v))) for v in zip(*fr.values())]
    f._last = None if st["last"] is None else frame_from(st["last"])
    f._queue = [frame_from(frame) for frame in st["queue"]]
    f._behind = st["behind"]
    f._switch = None if st["switch"] is None else SwitchReplay.from_state(st["switch"])
    f._ident1, f._ident2 = _identifiability(st["ident1"]), _identifiability(st["ident2"])
    f._carried = tuple(nm for nm in st["carried"].split("\n") if nm)
    f.identifiability = untested(f.names, f.cfg.identifiability_threshold) \
        if f._ident1 is None else combine(f.names, f._ident1, f._ident2, f._carried)
    f.rotation = f.translation = f.joint = f.x = f._prev_attitude = None
    f._attitudes = []
    if st["rotation"] is None:
        f._attitudes = [f.ws.attitude(frame, f._nominal) for frame in f._frames]
        return
    f._begin_rotation()
    f.rotation.load_state(st["rotation"])
    if st["translation"] is not None:
        f.translation = TranslationStage.from_state(f.setup, f.cfg, f.ws, st["translation"])
        f.joint = np.ascontiguousarray(st["joint"])
        f._index_slots()
        f._prev_attitude = f.rotation.attitude_of_prev()
    f._stack()


def _record(ident: Identifiability | None) -> dict | None:
    """A rank test's outcome as arrays and strings (a checkpoint holds
    plain values and arrays only)."""
    if ident is None:
        return None
    names = list(ident.identifiable)
    return {"names": "\n".join(names),
            "identifiable": np.array([ident.identifiable[k] for k in names]),
            "ratio": np.array([ident.ratio[k] for k in names]),
            "motion_null": "\n".join(ident.motion_null), "threshold": ident.threshold}


def _identifiability(rec: dict | None) -> Identifiability | None:
    """Inverse of :func:`_record`."""
    if rec is None:
        return None
    names = rec["names"].split("\n")
    return Identifiability(dict(zip(names, rec["identifiable"].tolist())),
                           dict(zip(names, rec["ratio"].tolist())),
                           tuple(v for v in rec["motion_null"].split("\n") if v),
                           rec["threshold"])
