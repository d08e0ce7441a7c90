"""Kay's two-stage calibrator on the paper scenario, Monte Carlo.

    python -m benchmarks.two_stage [--runs 50] [--samples 200] [--compare-full]
                                   [--scenario NAME | CONFIG.toml]

Low noise (0.005 px, image sigma ~1e-5; 0.5 deg / 5 unit initial errors):
RMS of the identifiable theta/alpha and a/d errors at samples 10, 30, 50,
100, 150, 200 against the paper's claims (Figs. 3 and 5: theta/alpha below
0.05 deg by 30, a/d below 0.5 by 150), and the convergence of omega and of
the translation b1 (Figs. 4 and 6). Default noise (0.5 px): mean NEES at 100
and N against the two-sided 95% chi-square band (also per block: theta/alpha,
a/d, and a/d given theta/alpha; and the runs in the chi-square tail), RMS next to the
full-information Cramér-Rao bound, the online estimate against the batch
least squares of the same equations. ``--compare-full`` adds the
full-information filter's RMS on the same noise draws (ratio full/two_stage).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from scipy.stats import chi2

from onlinecal import load_config
from onlinecal.model.config import FilterConfig
from onlinecal_sim.scenario import build_world, demo_config
from onlinecal_sim.study import bound, mean_nees, monte_carlo, nees_band, two_stage_batch

TWO_STAGE = FilterConfig(estimator="two_stage")


def is_angle(name: str) -> bool:
    return name.startswith(("theta", "alpha"))


def errors_at(runs, N, truth):
    """(names, errors (runs, names)) at checkpoint N."""
    names = runs[0].names_at[N]
    return names, np.array([r.estimates[N] - truth.vector(names) for r in runs])


def group_rms(names, err, angle: bool) -> float:
    cols = [j for j, n in enumerate(names) if is_angle(n) == angle]
    if not cols:
        return float("nan")
    v = np.sqrt(np.mean(err[:, cols] ** 2))
    return float(np.degrees(v) if angle else v)


def motion_rms(world, runs, N):
    """RMS of |omega - truth| (deg/s) and |b1 - truth| (units/s) at N."""
    tm = world.truth()["motion"]
    w = [np.linalg.norm(np.subtract(r.motion[N]["omega"], tm["omega"])) for r in runs]
    b = [np.linalg.norm(np.subtract(r.motion[N]["translation"][0], tm["translation"][0]))
         for r in runs if r.motion[N]["translation"]]
    return (float(np.degrees(np.sqrt(np.mean(np.square(w))))),
            float(np.sqrt(np.mean(np.square(b)))) if b else float("nan"))


def low_noise(runs: int, samples: int):
    checkpoints = (10, 30, 50, 100, 150, samples)
    t0 = time.time()
    world, out, _, truth = monte_carlo(runs, samples, checkpoints, TWO_STAGE, noise_px=0.005)
    print(f"\n== low noise (0.005 px, sigma {world.setup.rig.image_sigma:.3g}): {runs} runs x "
          f"{samples} samples ({time.time() - t0:.0f} s)")
    print(f"{'sample':>6} {'theta/alpha RMS deg':>20} {'a/d RMS':>10} {'|omega err| deg/s':>18} "
          f"{'|b1 err|':>10}")
    for N in checkpoints:
        names, err = errors_at(out, N, truth)
        w, b = motion_rms(world, out, N)
        print(f"{N:6d} {group_rms(names, err, True):20.5f} {group_rms(names, err, False):10.4f} "
              f"{w:18.3g} {b:10.3g}")
    n30, e30 = errors_at(out, 30, truth)
    n150, e150 = errors_at(out, 150, truth)
    print(f"paper's claims: theta/alpha RMS at 30 = {group_rms(n30, e30, True):.4f} deg "
          f"(< 0.05), a/d RMS at 150 = {group_rms(n150, e150, False):.3f} (< 0.5)")


def block_nees(runs, N, truth):
    """Per run at N: NEES of all identifiable errors, of the theta/alpha
    block, of the a/d block, and of a/d given theta/alpha (the Schur
    complement: what stage 2 adds beyond the stage-1 errors it carries)."""
    out = []
    for r in runs:
        e, C = r.estimates[N] - truth.vector(r.names), r.cov[N]
        a = np.array([is_angle(n) for n in r.names])
        Caa, Cad = C[np.ix_(a, a)], C[np.ix_(a, ~a)]
        G = np.linalg.solve(Caa, Cad).T
        res = e[~a] - G @ e[a]
        out.append([e @ np.linalg.solve(C, e), e[a] @ np.linalg.solve(Caa, e[a]),
                    e[~a] @ np.linalg.solve(C[np.ix_(~a, ~a)], e[~a]),
                    res @ np.linalg.solve(C[np.ix_(~a, ~a)] - G @ Cad, res)])
    return np.array(out), int(np.sum(np.array([is_angle(n) for n in runs[0].names])))


def print_consistency(runs, checkpoints, truth, dof):
    """Mean NEES against its band, per block, and the tail of the per-run NEES."""
    lo, hi = nees_band(len(runs), dof)
    for N in checkpoints:
        v = mean_nees(runs, N, truth)
        print(f"mean NEES at N={N}: {v:.2f} (dof {dof}, 95% band [{lo:.2f}, {hi:.2f}]) "
              + ("inside" if lo <= v <= hi else "OUTSIDE"))
        per, na = block_nees(runs, N, truth)
        bands = {d: nees_band(len(runs), d) for d in {na, dof - na}}
        q = chi2.ppf(0.999, dof)
        print(f"  theta/alpha {per[:, 1].mean():.2f} (dof {na}, band [{bands[na][0]:.2f}, "
              f"{bands[na][1]:.2f}]), a/d {per[:, 2].mean():.2f}, a/d given theta/alpha "
              f"{per[:, 3].mean():.2f} (dof {dof - na}, band [{bands[dof - na][0]:.2f}, "
              f"{bands[dof - na][1]:.2f}]); runs above the chi2 0.999 quantile {q:.1f}: "
              f"{int(np.sum(per[:, 0] > q))} (expected {0.001 * len(runs):.2f}), largest "
              f"{per[:, 0].max():.1f}")


def batch_agreement(runs, N):
    """Median over runs of |online - batch| / online 1-sigma per parameter."""
    return np.median([np.abs(r.estimates[N] - two_stage_batch(r, N)) / r.std[N] for r in runs],
                     axis=0)


def default_noise(runs: int, samples: int, compare_full: bool, batch_runs: int,
                  scenario: str | None = None):
    checkpoints = (100, samples)      # stage 2 runs from the switch (50) spread to ~70
    t0 = time.time()
    world, filter_cfg = None, TWO_STAGE
    if scenario:
        cfg = load_config(scenario) if scenario.endswith(".toml") else demo_config(scenario)
        world = build_world(cfg.scenario)
        filter_cfg = dataclasses.replace(cfg.filter, estimator="two_stage")
    world, out, names, truth = monte_carlo(runs, samples, checkpoints, filter_cfg, keep=True,
                                           world=world)
    print(f"\n== default noise (0.5 px): {runs} runs x {samples} samples "
          f"({time.time() - t0:.0f} s), pinned {list(truth.pinned)}")
    bounds = {N: bound(world, out[0].frames[:N], truth) for N in checkpoints}
    rms = {N: np.sqrt(np.mean(errors_at(out, N, truth)[1] ** 2, axis=0)) for N in checkpoints}
    full = None
    if compare_full:
        t0 = time.time()
        _, fout, fnames, _ = monte_carlo(runs, samples, checkpoints, world=world)
        assert fnames == names
        full = {N: np.sqrt(np.mean(errors_at(fout, N, truth)[1] ** 2, axis=0))
                for N in checkpoints}
        print(f"(full-information filter on the same noise draws: {time.time() - t0:.0f} s)")
    agree = batch_agreement(out[:batch_runs], samples) if batch_runs > 0 else None
    head = f"{'param':>7} {'unit':>4} " + " ".join(
        f"{'RMS@' + str(N):>9} {'CRLB@' + str(N):>9} {'ratio':>7}"
        + (f" {'full/2st':>8}" if full else "") for N in checkpoints)
    print(head + (f" {'|on-batch|/sd':>14}" if agree is not None else ""))
    for j, n in enumerate(names):
        scale, unit = (180 / np.pi, "deg") if is_angle(n) else (1.0, "len")
        line = f"{n:>7} {unit:>4} "
        for N in checkpoints:
            line += (f"{rms[N][j] * scale:9.4g} {bounds[N][n] * scale:9.3g} "
                     f"{rms[N][j] / bounds[N][n]:7.1f}")
            if full:
                line += f" {full[N][j] / rms[N][j]:8.3f}"
            line += " "
        print(line + (f"{agree[j]:14.3f}" if agree is not None else ""))
    print_consistency(out, checkpoints, truth, len(names))
    for N in checkpoints:
        z = errors_at(out, N, truth)[1] / np.array([r.std[N] for r in out])
        print(f"RMS(error / 1-sigma) at N={N}: {np.sqrt(np.mean(z ** 2)):.2f} over all; "
              + ", ".join(f"{n} {v:.2f}" for n, v in zip(names, np.sqrt(np.mean(z ** 2, axis=0)))))
    nis, dof = sum(r.nis for r in out), sum(r.nis_dof for r in out)
    print(f"NIS per dof over all updates: {nis / dof:.4f} (dof {dof})")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--samples", type=int, default=200)
    ap.add_argument("--batch-runs", type=int, default=10,
                    help="runs compared with the batch least squares (0: none)")
    ap.add_argument("--compare-full", action="store_true",
                    help="also run the full-information filter (RMS ratio full/two_stage)")
    ap.add_argument("--only", choices=("low", "default"), help="one of the two studies")
    ap.add_argument("--scenario", help="the default-noise study on demos/NAME.toml or a config "
                                       "file's scenario (default: the paper's)")
    args = ap.parse_args(argv)
    if args.only != "default":
        low_noise(args.runs, args.samples)
    if args.only != "low":
        default_noise(args.runs, args.samples, args.compare_full, args.batch_runs,
                      args.scenario)


if __name__ == "__main__":
    main()
