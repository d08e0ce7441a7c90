"""Mono against stereo: the full-information calibrator on raw, distorted
pixels of one camera and of two.

    python -m benchmarks.cameras [--runs 8] [--samples 200]

The paper scenario with its cameras as pixel cameras (``[scenario.pixels]``:
512 px across, 0.5 px noise, OpenCV radtan distortion k1 = -0.25, k2 =
0.08, p1 = 1e-3, p2 = -5e-4), the left camera alone and both. Monte Carlo
over ``--runs`` noise draws on one schedule: per identifiable parameter the
Cramér-Rao bound of each rig and its mono/stereo ratio, the filter's
1-sigma against the bound, RMS error / bound, and the mean NEES and NIS
against their two-sided 95% chi-square bands.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
from scipy.stats import chi2

from onlinecal.model.config import Scenario
from onlinecal_sim import build_world
from onlinecal_sim.study import bound, mean_nees, monte_carlo, nees_band, nis_total

RADTAN = (-0.25, 0.08, 1e-3, -5e-4, 0.0)


def study(cameras: int, runs: int, samples: int):
    world = build_world(dataclasses.replace(Scenario(), pixel_cameras=cameras,
                                            distortion="radtan",
                                            distortion_coefficients=RADTAN))
    _, out, names, truth = monte_carlo(runs, samples, (samples,), world=world)
    b = bound(world, out[0].frames[:samples], truth)
    crlb = np.array([b[n] for n in names])
    err = np.array([r.estimates[samples] for r in out]) - truth.vector(names)
    total, dof = nis_total(out)
    return {"names": names, "crlb": crlb, "std": out[0].std[samples] / crlb,
            "rms": np.sqrt(np.mean(err ** 2, axis=0)) / crlb,
            "nees": mean_nees(out, samples, truth), "band": nees_band(runs, len(names)),
            "nis": total / dof, "nis_band": chi2.ppf([0.025, 0.975], dof) / dof}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--samples", type=int, default=200)
    args = ap.parse_args(argv)
    mono, stereo = study(1, args.runs, args.samples), study(2, args.runs, args.samples)
    print(f"{args.runs} runs x {args.samples} frames, radtan pixels, 0.5 px")
    print(f"{'parameter':10} {'CRLB mono':>11} {'CRLB stereo':>12} {'mono/stereo':>12} "
          f"{'std/CRLB m':>11} {'s':>6} {'RMS/CRLB m':>11} {'s':>6}")
    for k, n in enumerate(stereo["names"]):
        j = mono["names"].index(n)
        print(f"{n:10} {mono['crlb'][j]:11.3g} {stereo['crlb'][k]:12.3g} "
              f"{mono['crlb'][j] / stereo['crlb'][k]:12.2f} {mono['std'][j]:11.3f} "
              f"{stereo['std'][k]:6.3f} {mono['rms'][j]:11.2f} {stereo['rms'][k]:6.2f}")
    for label, r in (("mono", mono), ("stereo", stereo)):
        print(f"{label}: mean NEES {r['nees']:.2f} (95% band {r['band'][0]:.2f}-"
              f"{r['band'][1]:.2f}), NIS/dof {r['nis']:.3f} (band {r['nis_band'][0]:.3f}-"
              f"{r['nis_band'][1]:.3f})")


if __name__ == "__main__":
    main()
