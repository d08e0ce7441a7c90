"""Fingerprints of whole calibrations: one SHA-256 per (log, estimator) over
every step's published estimate (link errors, covariance, NIS, accepted,
reason, deferred, health, identifiable flags, motion) and the final
result. A change that should leave the arithmetic as it is leaves every
line of the output as it is.

    python -m benchmarks.behaviour_hash [--samples 300] [--logs DIR]

writes the simulated logs once under ``--logs`` (default a temporary
folder), then prints ``name  sha256`` per run: stereo logs of the paper arm
and the PUMA 560 through both estimators (clean, and with the standard
faults injected), pixel-camera logs (two radtan cameras and one, with
``pixel_sigma = "auto"``), and pose and position device logs (sensor on the
flange and in the world, stated and estimated noise).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import tempfile
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.io.logs import read_log, write_device_log
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.devices import DeviceScenario, build_device_world
from onlinecal_sim.faults import inject, standard_faults
from onlinecal_sim.scenario import build_world, demo_config

__all__ = ["fingerprint", "main"]


def _update(h, value) -> None:
    """Feed ``value`` (arrays, numbers, strings, dicts, None) into ``h``."""
    if isinstance(value, dict):
        for k in sorted(value):
            h.update(str(k).encode())
            _update(h, value[k])
    elif isinstance(value, list | tuple):
        h.update(b"[")
        for v in value:
            _update(h, v)
        h.update(b"]")
    elif isinstance(value, np.ndarray):
        h.update(str(value.shape).encode())
        h.update(np.ascontiguousarray(value, dtype=float).tobytes())
    else:
        h.update(repr(value).encode())


def fingerprint(cal: oc.Calibrator, frames) -> str:
    """The SHA-256 of every estimate ``cal`` publishes over ``frames``."""
    h = hashlib.sha256()
    for s in frames:
        est = cal.step(s)
        _update(h, [est.t, est.stage, est.accepted, est.reason, est.nis, est.nis_dof,
                    est.frames_used, est.points_rejected, est.health, est.deferred,
                    est.errors, est.covariance, list(est.state_names), est.link_std,
                    est.identifiable, list(est.not_estimated), est.time_offset])
        if est.motion:
            _update(h, est.motion)
    _update(h, [dict(cal.rejected), cal.used, cal.points_rejected, cal.nis_sum])
    return h.hexdigest()


def _config(estimator: str, extra: dict | None = None) -> oc.Config:
    cfg = oc.Config()
    return dataclasses.replace(cfg, filter=dataclasses.replace(
        cfg.filter, estimator=estimator, **(extra or {})))


def _camera_log(root: Path, name: str, samples: int, cameras: int) -> Path:
    """A pixel-camera log of the paper scenario, its setup saying "auto"."""
    cfg = demo_config("paper")
    scenario = dataclasses.replace(cfg.scenario, pixel_cameras=cameras, distortion="radtan",
                                   distortion_coefficients=(-0.1, 0.01, 0.001, -0.001, 0.0))
    out = root / name
    write_simulated_log(scenario, out, samples)
    text = (out / "setup.toml").read_text()
    (out / "setup.toml").write_text(text.replace("pixel_sigma = ", "pixel_sigma = \"auto\"\n#", 1))
    return out


def _device_log(root: Path, name: str, samples: int, **kw) -> Path:
    world = build_device_world(DeviceScenario(samples=samples, **kw))
    frames = world.frames()
    out = root / name
    write_device_log(out, world.setup, [f.t for f in frames], world.q, [f.z for f in frames])
    return out


def _runs(root: Path, samples: int):
    """``(name, setup, config, frames)`` of every fingerprinted run."""
    for arm in ("paper", "puma560"):
        scenario = dataclasses.replace(demo_config(arm).scenario, samples=samples)
        out = root / f"stereo_{arm}"
        if not out.exists():
            write_simulated_log(scenario, out, samples)
        log = read_log(out)
        faulty = inject(log.samples(), standard_faults(build_world(scenario)), seed=3)[0]
        for estimator in ("full", "two_stage"):
            yield f"stereo_{arm}_{estimator}", log.setup, _config(estimator), list(log.samples())
            yield f"stereo_{arm}_{estimator}_faults", log.setup, _config(estimator), faulty
    for name, cameras in (("pixels_stereo_auto", 2), ("pixels_mono_auto", 1)):
        out = root / name
        log = read_log(out if out.exists() else _camera_log(root, name, samples, cameras))
        yield name, log.setup, _config("full"), list(log.samples())
    devices = {"pose_flange": dict(kind="pose", sensor="flange"),
               "pose_world_auto": dict(kind="pose", sensor="world", estimate_noise=True),
               "position_world": dict(kind="position", sensor="world"),
               "position_flange_auto": dict(kind="position", sensor="flange",
                                            estimate_noise=True)}
    for name, kw in devices.items():
        out = root / name
        log = read_log(out if out.exists() else _device_log(root, name, samples, **kw))
        yield name, log.setup, _config("full"), list(log.samples())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--logs", help="folder for the simulated logs (kept; reused when present)")
    p.add_argument("--only", help="comma-separated run names")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.logs or tmp)
        root.mkdir(parents=True, exist_ok=True)
        only = set(args.only.split(",")) if args.only else None
        for name, setup, cfg, frames in _runs(root, args.samples):
            if only is None or name in only:
                print(f"{name:28s} {fingerprint(oc.Calibrator(setup, cfg), frames)}",
                      flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
