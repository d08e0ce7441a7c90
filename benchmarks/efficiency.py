"""Efficiency and consistency of the full-information calibrator.

    python -m benchmarks.efficiency [--runs 50] [--samples 200] [--scenarios paper,puma560,panda]
                                    [--workers N] [--ray [ADDRESS]]

Scenarios: the demo configs paper, puma560, panda, and handeye (mount
unknown), precession, static on the paper arm.

Monte Carlo over ``--runs`` noise draws on the fixed schedule of each demo
config: RMS error / Cramér-Rao bound per identifiable parameter at N = 50
and N, mean NEES and NIS against their two-sided 95% chi-square bands, the
online estimate against the batch maximum-likelihood fit of the same data
(in bounds), and the convergence figures on the paper scenario. The runs
go to ``--workers`` local processes or Ray with the same numbers
(``onlinecal_sim.study.Executor``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from onlinecal_sim import build_world, demo_config
from onlinecal_sim.study import (
    SERIAL,
    Executor,
    add_executor_arguments,
    batch_reference,
    bound,
    efficient_ratios,
    nees_band,
    online_runs,
    truth_for,
)

CONFIGS = ("paper", "puma560", "panda", "handeye", "precession", "static")   # demos/*.toml


def is_angle(name: str) -> bool:
    return name.startswith(("theta", "alpha", "mount_r"))


def study(name: str, runs: int, samples: int, batch: bool = True, first_seed: int = 0,
          executor: Executor = SERIAL):
    cfg = demo_config(name)
    world = build_world(cfg.scenario)
    checkpoints = sorted({15, 30, 50, samples})
    t0 = time.time()
    out = online_runs(world, cfg, samples, checkpoints, range(first_seed, first_seed + runs),
                      batch, executor)
    first = out[0]
    names = first.names
    params = first.calibrator.params
    truth = truth_for(world, [n for n in params.names if n not in names], params.mount)
    tv = truth.vector(names)
    bounds = {N: bound(world, first.frames[:N], truth) for N in (50, samples)}
    print(f"\n== {name}: {runs} runs (noise seeds {first_seed}..{first_seed + runs - 1}) x "
          f"{samples} samples, {len(names)} identifiable, pinned "
          f"{list(truth.pinned)} ({time.time() - t0:.0f} s online)")
    print(f"{'param':>8} {'unit':>5} " + " ".join(f"{'CRLB@' + str(N):>10} {'RMS/CRLB':>8}"
                                                 for N in (50, samples))
          + (f" {'batch RMS/CRLB':>14} {'|on-batch|/CRLB':>16}" if batch else ""))
    diffs, batch_err = [], []
    if batch:
        for r in out:
            b = batch_reference(world, r.frames[:samples], truth)
            be = np.array([b.errors[n] for n in names])
            diffs.append(np.abs(r.estimates[samples] - be))
            batch_err.append(be - tv)
        batch_ratio = np.sqrt(np.mean(np.square(batch_err), axis=0)) / np.array(
            [bounds[samples][n] for n in names])
    ratios = {}
    for N in (50, samples):
        err = np.array([r.estimates[N] - tv for r in out])
        rms = np.sqrt(np.mean(err ** 2, axis=0))
        ratios[N] = rms / np.array([bounds[N][n] for n in names])
    for j, n in enumerate(names):
        scale, unit = (180 / np.pi, "deg") if is_angle(n) else (1.0, "len")
        line = f"{n:>8} {unit:>5} " + " ".join(
            f"{bounds[N][n] * scale:10.3g} {ratios[N][j]:8.3f}" for N in (50, samples))
        if batch:
            line += (f" {batch_ratio[j]:14.3f}"
                     f" {np.median([d[j] for d in diffs]) / bounds[samples][n]:16.3f}")
        print(line)
    for N in (50, samples):
        print(f"RMS/CRLB at N={N}: max {ratios[N].max():.3f}, median {np.median(ratios[N]):.3f}")
        # the same statistics of an exactly efficient estimator with the
        # filter's error correlation: how far sampling noise alone moves them
        spread = efficient_ratios(np.mean([r.cov[N] for r in out], axis=0), runs)
        worst, middle = spread.max(axis=1), np.median(spread, axis=1)
        print(f"  sampling noise alone ({runs} runs, efficient estimator): max "
              f"{np.quantile(worst, 0.5):.3f} median of studies, 95% below "
              f"{np.quantile(worst, 0.95):.3f}, P(max > 1.15) = {np.mean(worst > 1.15):.2f}; "
              f"median 95% in [{np.quantile(middle, 0.025):.3f}, "
              f"{np.quantile(middle, 0.975):.3f}]; this study's max is at quantile "
              f"{np.mean(worst < ratios[N].max()):.2f}")
    if batch:
        print(f"batch RMS/CRLB at N={samples}: max {batch_ratio.max():.3f}, median "
              f"{np.median(batch_ratio):.3f}; sampling spread of one ratio over {runs} runs "
              f"~ {1 / np.sqrt(2 * runs):.3f}")
    for N in (50, samples):
        nees = [(r.estimates[N] - tv) @ np.linalg.solve(r.cov[N], r.estimates[N] - tv)
                for r in out]
        lo, hi = nees_band(runs, len(names))
        print(f"mean NEES at N={N}: {np.mean(nees):.2f} (dof {len(names)}, 95% band "
              f"[{lo:.2f}, {hi:.2f}])")
    nis = sum(r.nis for r in out) / runs
    dof = out[0].nis_dof
    lo, hi = nees_band(runs, dof)
    print(f"mean NIS over the run: {nis:.1f} (dof {dof}, 95% band [{lo:.1f}, {hi:.1f}]), "
          f"per dof {nis / dof:.4f}")
    ang = [j for j, n in enumerate(names) if is_angle(n)]
    lin = [j for j, n in enumerate(names) if not is_angle(n)]
    for N in (15, 30, 50):
        if N not in first.estimates:
            print(f"RMS at sample {N}: the filter starts later (identify_after)")
            continue
        err = np.array([r.estimates[N] - tv for r in out])
        print(f"RMS at sample {N}: theta/alpha {np.degrees(np.sqrt(np.mean(err[:, ang] ** 2))):.4f}"
              f" deg, a/d {np.sqrt(np.mean(err[:, lin] ** 2)):.4f}")
    return ratios


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--scenarios", "--robots", default="paper,puma560,panda",
                    help=f"comma-separated, from {','.join(CONFIGS)} (demos/*.toml)")
    ap.add_argument("--no-batch", action="store_true", help="skip the batch comparison")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="noise seeds first_seed .. first_seed + runs - 1 (default 0): "
                         "a replication with fresh draws")
    add_executor_arguments(ap)
    args = ap.parse_args(argv)
    for name in args.scenarios.split(","):
        study(name, args.runs, args.samples, batch=not args.no_batch, first_seed=args.first_seed,
              executor=Executor.from_args(args))


if __name__ == "__main__":
    main()
