"""Is Kay's stage 2 linear over his stage 1's errors?

    python -m benchmarks.two_stage_linearity [--scenario NAME | CONFIG.toml]
                                             [--samples 200] [--seed 0]

One two-stage run's frames (demos/NAME.toml, default puma560). Kay's
stage 2 solves eq. (38) at his stage 1's theta/alpha, the rotations' fit
alone. This takes that fit over the frames (``two_stage.batch.solve_rotation``)
and the batch least squares of eq. (38) (``two_stage.batch.solve_translation``)
at its theta/alpha and at the true ones (the truth in the run's gauge; the
fit's k held), and prints, per a/d error, how far that move is from its
tangent (the Jacobian of the same solve at the fit) in the a/d's 1-sigma
given theta/alpha; with the fit's theta/alpha errors and their 1-sigmas.
Where the move is many of those 1-sigmas off its tangent, no linear
propagation of the rotation fit's errors gives honest error bars for a/d:
the reason the filter's eq. (38) updates correct theta/alpha and k too
(``two_stage.joint``).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from onlinecal import load_config
from onlinecal.estimators.two_stage.batch import (
    TranslationProblem,
    solve_rotation,
    solve_translation,
)
from onlinecal.estimators.two_stage.equations import frame_of
from onlinecal_sim.scenario import build_world, demo_config
from onlinecal_sim.study import run_online, truth_for

#: step of the central differences of the stage-2 solve (rad)
STEP = 1e-6


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="puma560", help="demos/NAME.toml or a config file")
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0, help="noise seed")
    args = ap.parse_args(argv)
    path = Path(args.scenario)
    cfg = load_config(path) if path.suffix == ".toml" else demo_config(args.scenario)
    cfg = dataclasses.replace(cfg, filter=dataclasses.replace(cfg.filter, estimator="two_stage"))
    world = build_world(cfg.scenario)
    run = run_online(world, cfg, args.samples, (args.samples,), noise_seed=args.seed,
                     keep_frames=True)
    f = run.calibrator.filter
    r, s, setup = f.rotation, f.translation, f.setup
    n, names = setup.robot.n, setup.robot.parameter_names
    truth = truth_for(world, [nm for nm in names if nm not in run.names]).vector(names)
    frames = [frame_of(setup, x, f.noise) for x in run.frames]
    problem = TranslationProblem.of(s)
    rot = solve_rotation(setup, frames, r.cols, f.k0,
                         np.where(r.cols < n, f.cfg.std_theta, f.cfg.std_alpha))

    def stage2(angles):
        return solve_translation(setup, frames[1:], angles, rot.k, problem)

    estimated = rot.angles
    true = np.zeros(2 * n)
    true[r.cols] = truth[r.cols]
    G = np.empty((s.nv, r.cols.size))
    for j, c in enumerate(r.cols):
        up, down = estimated.copy(), estimated.copy()
        up[c] += STEP
        down[c] -= STEP
        G[:, j] = (stage2(up)[0][:s.nv] - stage2(down)[0][:s.nv]) / (2 * STEP)
    at_fit, cov = stage2(estimated)
    move = stage2(true)[0][:s.nv] - at_fit[:s.nv]
    tangent = G @ (true - estimated)[r.cols]
    given = np.sqrt(np.diag(cov)[:s.nv])
    std1 = np.sqrt(np.diag(rot.cov)[3:])
    print(f"{args.scenario}: {args.samples} frames, seed {args.seed}")
    print("rotation fit's theta/alpha error / its 1-sigma (deg): " + ", ".join(
        f"{names[c]} {np.degrees(estimated[c] - true[c]):+.3f} / {np.degrees(v):.3f}"
        for c, v in zip(r.cols, std1)))
    print(f"{'a/d':>5} {'1-sigma given theta/alpha':>26} {'move - tangent':>15} "
          f"{'in those 1-sigmas':>18}")
    for j, c in enumerate(s.cols):
        print(f"{names[2 * n + c]:>5} {given[j]:26.4g} {move[j] - tangent[j]:15.4g} "
              f"{(move[j] - tangent[j]) / given[j]:18.2f}")


if __name__ == "__main__":
    main()
