"""``onlinecal simulate --config FILE --out LOGDIR [--samples N] [--seed S]``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

import onlinecal as oc
from onlinecal.cli import positive_int
from onlinecal.io.logs import write_log, write_pixel_log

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


def _run(args) -> int:
    cfg = oc.load_config(args.config)
    scenario = cfg.scenario
    if args.seed is not None:
        scenario = dataclasses.replace(scenario, seed=args.seed)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise oc.LogError(f"{out}: exists and is not a directory")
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
    p.set_defaults(func=_run)


def scenario_parser(sub, name: str, summary: str, description: str):
    """A subcommand that simulates: ``--config``, ``--samples``, ``--seed``."""
    p = sub.add_parser(name, help=summary, description=description)
    p.add_argument("--config", help="TOML config (default: the paper scenario, demos/paper.toml)")
    p.add_argument("--samples", type=positive_int, help="number of frames (overrides config)")
    p.add_argument("--seed", type=int, help="random seed (overrides config)")
    return p
