"""Initialisation of the angular velocity: no run ends in the -omega local minimum.

    python -m benchmarks.initialisation [--seeds 50] [--samples 100]

The calibrator takes no guess of omega from the user (its prior mean is 0);
the first frames give it sign-free (``onlinecal.estimators.full.initialisation``). Each seed
draws a new joint schedule, a new rotation axis and a rate in [2, 10] deg/s
on the paper scenario; a run passes when its NIS over the run is inside the
two-sided 99% chi-square band of its degrees of freedom and the final omega
is within 10% of the truth (the -omega minimum is off by ``2 |omega|``). The
omega error in filter sigmas (Mahalanobis, 3 dof) is shown beside it.
"""

from __future__ import annotations

import argparse

from onlinecal_sim.study import initialisation_trial


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--samples", type=int, default=100)
    args = ap.parse_args(argv)
    failures = 0
    print(f"{'seed':>4} {'rate deg/s':>10} {'NIS/dof':>8} {'99% band':>17} "
          f"{'|omega err|/|omega|':>19} {'omega err/sigma':>15}")
    for seed in range(args.seeds):
        t = initialisation_trial(seed, args.samples)
        failures += not t.passed
        print(f"{seed:4d} {t.rate_deg:10.2f} {t.nis_per_dof:8.4f} [{t.band[0]:.4f}, "
              f"{t.band[1]:.4f}] {t.omega_relative_error:19.2e} {t.omega_error_sigmas:15.2f}"
              f"{'' if t.passed else '  FAIL'}")
    print(f"{args.seeds - failures} of {args.seeds} runs consistent, none in the -omega minimum"
          if not failures else f"{failures} of {args.seeds} runs FAILED")


if __name__ == "__main__":
    main()
