"""Checkpoint and restore of a :class:`onlinecal.Calibrator`.

The blob is UTF-8 JSON, self-describing and versioned, never a pickle
(restoring cannot run code)::

    {"format": "onlinecal.checkpoint", "version": 1, "onlinecal": "0.1.0",
     "fingerprint": sha256 of setup + config,
     "setup": {...}, "config": {...}, "calibrator": {...}, "filter": {...}}

Arrays are ``{"__ndarray__": {"dtype", "shape", "data": base64 of the raw
little-endian bytes}}`` and floats are written with ``repr`` (exact), so a
restored calibrator continues bit-identically. The setup is stored as its
raw arrays (not setup.toml's quaternions, whose round trip is inexact), so
``Calibrator.restore(blob)`` needs nothing else; a setup or config passed to
``restore`` must equal the stored one, else :class:`CheckpointError` lists
the fields that differ.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import json

import numpy as np

from . import __version__
from .errors import CheckpointError, OnlinecalError
from .model.cameras import CAMERA_FIELDS, Camera, CameraRig
from .model.chain import JointChain
from .model.config import FilterConfig
from .model.devices import DeviceSetup
from .model.flange_poses import FlangePoseArm
from .model.kinematics import RobotModel
from .model.setup import Setup
from .model.stereo import StereoRig

__all__ = ["FORMAT", "VERSION", "dumps", "loads"]

FORMAT = "onlinecal.checkpoint"
VERSION = 1


def _encode(v):
    if isinstance(v, np.ndarray):
        a = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("<"))
        return {"__ndarray__": {"dtype": a.dtype.str, "shape": list(a.shape),
                                "data": base64.b64encode(a.tobytes()).decode("ascii")}}
    if isinstance(v, dict):
        return {str(k): _encode(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_encode(x) for x in v]
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating | np.bool_):
        return v.item()
    return v


def _decode(v):
    if isinstance(v, dict):
        if set(v) == {"__ndarray__"}:
            a = v["__ndarray__"]
            dtype = np.dtype(a["dtype"])
            if dtype.kind not in "biuf":          # numbers only: nothing that can hold code
                raise CheckpointError(f"checkpoint: array dtype {a['dtype']!r} not allowed")
            raw = base64.b64decode(a["data"], validate=True)
            a = np.frombuffer(raw, dtype=dtype).reshape(a["shape"])
            return a.astype(dtype.newbyteorder("="))           # a writable native copy
        return {k: _decode(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_decode(x) for x in v]
    return v


def setup_record(setup: Setup | DeviceSetup) -> dict:
    """The setup's exact contents (arrays as given, not via quaternions)."""
    return setup.record()


def _setup_from(rec: dict) -> Setup | DeviceSetup:
    r = rec["robot"]
    if "flange_poses" in r:
        robot = FlangePoseArm(r["mount"], r["length"])
    elif "origins" in r:
        robot = JointChain.from_record(r)
    else:
        robot = RobotModel.from_mdh(alpha=r["alpha"], a=r["a"], theta_offset=r["theta_offset"],
                                    d=r["d"], mount=r["mount"])
    if "measurement" in rec:
        m = rec["measurement"]
        return DeviceSetup(robot, m["kind"], m["sensor"], m["in_world"], m["sigma_position"],
                           m["sigma_rotation"], m["sample_interval"])
    m = rec["motion"]
    if "cameras" in rec:
        c = rec["cameras"]
        rig = CameraRig(tuple(Camera(**{k: cam[k] for k in CAMERA_FIELDS})
                              for cam in c["camera"]), c["pixel_sigma"])
    else:
        s = rec["stereo"]
        rig = StereoRig(s["focal_length"], s["left"], s["right"], s["image_sigma"])
    return Setup(robot, rig, rec["object"]["points"], m["model"], m["translation_degree"],
                 m["sample_interval"], m["exact"])


def _differences(a, b, where: str = "") -> list[str]:
    """Dotted names of the leaves where two records differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            key = f"{where}.{k}" if where else k
            out += [key] if (k not in a or k not in b) else _differences(a[k], b[k], key)
        return out
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return [] if np.array_equal(np.asarray(a), np.asarray(b)) else [where]
    return [] if a == b else [where]


def _fingerprint(setup_rec: dict, config: dict) -> str:
    text = json.dumps(_encode({"setup": setup_rec, "config": config}), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def dumps(cal) -> bytes:
    """The calibrator's checkpoint blob (see the module doc)."""
    setup_rec, config = setup_record(cal.setup), dataclasses.asdict(cal.cfg)
    doc = {
        "format": FORMAT, "version": VERSION, "onlinecal": __version__,
        "fingerprint": _fingerprint(setup_rec, config), "setup": setup_rec, "config": config,
        **cal.state(),
    }
    return json.dumps(_encode(doc), sort_keys=True).encode()


def loads(cls, blob: bytes, setup: Setup | None = None, cfg=None):
    """A ``cls`` (Calibrator) in the state of ``blob``."""
    try:
        doc = json.loads(blob)
    except (UnicodeDecodeError, ValueError, TypeError) as e:
        raise CheckpointError(f"checkpoint: not an onlinecal checkpoint (not JSON: {e})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint: not an onlinecal checkpoint (format is not {FORMAT!r})")
    if doc.get("version") != VERSION:
        raise CheckpointError(f"checkpoint: version {doc.get('version')!r} is not supported; "
                              f"onlinecal {__version__} reads version {VERSION}")
    try:
        doc = _decode(doc)
        stored = _setup_from(doc["setup"])
        stored_cfg = FilterConfig(**doc["config"])
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, OnlinecalError):
            raise CheckpointError(f"checkpoint: stored setup invalid: {e}") from None
        raise CheckpointError(f"checkpoint: malformed ({type(e).__name__}: {e})") from None
    if setup is not None:
        diffs = _differences(setup_record(setup), doc["setup"])
        if diffs:
            raise CheckpointError(f"checkpoint: made with another setup; differs in "
                                  f"{', '.join(diffs)}. Restore with the setup it was made "
                                  "with, or pass none (the blob carries it)")
    if cfg is not None:
        fc = getattr(cfg, "filter", cfg)
        diffs = _differences(dataclasses.asdict(fc), doc["config"], "filter")
        if diffs:
            raise CheckpointError(f"checkpoint: made with another config; differs in "
                                  f"{', '.join(diffs)}. Restore with the config it was made "
                                  "with, or pass none (the blob carries it)")
    try:
        cal = cls(setup if setup is not None else stored, stored_cfg)
        cal.load_state(doc)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"checkpoint: malformed ({type(e).__name__}: {e})") from None
    return cal
