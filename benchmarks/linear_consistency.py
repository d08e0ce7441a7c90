"""Is the reported covariance right to first order? (onlinecal_sim.linear_response)

    python -m benchmarks.linear_consistency [--estimator full|two_stage]
        [--checkpoints 50,200] [--stage-switch 50] [--seed 0]

For one noise draw on the paper scenario, the eigenvalues of P^-1 P_lin over
the identifiable link errors (all 1 for a covariance right to first order;
above 1 overconfident), their sum (the NEES this draw's linearisation
predicts, against the dof), and the same for the theta/alpha block and the
a/d block given theta/alpha (Schur complements). One run per image
coordinate: 16 per frame, so N = 200 takes minutes.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from onlinecal.model.config import Config, FilterConfig, Scenario
from onlinecal_sim.linear_response import linear_response, ratio_eigenvalues
from onlinecal_sim.scenario import build_world


def _given(P, P_lin, a):
    """Reported and first-order covariance of ``e_b - G e_a`` (b the rest, G
    P's regression of b on a): what benchmarks.two_stage's "a/d given
    theta/alpha" NEES measures."""
    b = ~a
    G = np.linalg.solve(P[np.ix_(a, a)], P[np.ix_(a, b)]).T
    A = np.zeros((b.sum(), a.size))
    A[:, b], A[:, a] = np.eye(b.sum()), -G
    return A @ P @ A.T, A @ P_lin @ A.T


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--estimator", default="full", choices=("full", "two_stage"))
    ap.add_argument("--checkpoints", default="50,200")
    ap.add_argument("--stage-switch", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0, help="noise seed")
    args = ap.parse_args(argv)
    cps = tuple(sorted(int(c) for c in args.checkpoints.split(",")))
    world = build_world(Scenario())
    fc = dataclasses.replace(FilterConfig(), estimator=args.estimator,
                             stage_switch=args.stage_switch)
    t0 = time.time()
    out = linear_response(world, Config(scenario=world.scenario, filter=fc), cps[-1], cps,
                          args.seed)
    print(f"{args.estimator}, paper scenario, noise seed {args.seed}, stage switch "
          f"{args.stage_switch} ({time.time() - t0:.0f} s)")
    for c, lr in out.items():
        a = np.array([n.startswith(("theta", "alpha")) for n in lr.names])
        ev = lr.eigenvalues()
        sd = np.sqrt(np.diag(lr.P_lin) / np.diag(lr.P))
        print(f"N={c}: eig(P^-1 P_lin) {np.round(ev, 3).tolist()}, sum {ev.sum():.2f} "
              f"(dof {ev.size})")
        print("  first-order sd / reported sd: "
              + ", ".join(f"{n} {r:.3f}" for n, r in zip(lr.names, sd)))
        if a.any() and (~a).any():
            ta = ratio_eigenvalues(lr.P[np.ix_(a, a)], lr.P_lin[np.ix_(a, a)])
            ad = ratio_eigenvalues(*_given(lr.P, lr.P_lin, a))
            print(f"  theta/alpha: max {ta.max():.3f}, sum {ta.sum():.2f} (dof {ta.size}); "
                  f"a/d given theta/alpha: max {ad.max():.3f}, sum {ad.sum():.2f} "
                  f"(dof {ad.size})")


if __name__ == "__main__":
    main()
