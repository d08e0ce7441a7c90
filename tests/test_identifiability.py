"""The rank test finds the gauge from data, for every built-in arm."""

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.estimators.identifiability import rank_test
from onlinecal_sim import build_world, stream

DEMOS = ["paper", "puma560", "panda"]


def test_rank_test_on_a_known_matrix(rng):
    A = rng.normal(size=(50, 3))
    J = np.column_stack([A, A[:, 0] + 2 * A[:, 2], rng.normal(size=50), 3 * A[:, 1]])
    out = rank_test(J, ["m0", "m1", "m2"], ["p", "q", "r"])
    assert out.identifiable == {"p": False, "q": True, "r": False}
    assert out.ratio["p"] < 1e-12 and out.ratio["q"] > 0.5 and out.motion_null == ()
    with pytest.raises(ValueError, match="columns"):
        rank_test(J, ["m0"], ["p"])


@pytest.mark.parametrize("demo", DEMOS)
def test_calibrator_finds_the_gauge(demo):
    from pathlib import Path
    cfg = oc.load_config(Path(__file__).resolve().parents[1] / "demos" / f"{demo}.toml")
    world = build_world(cfg.scenario)
    cal = oc.Calibrator(world.setup, cfg)
    # the gauge is the state's once the first fit of the window has ended
    for s in stream(world, samples=3 * cal._filter.identify_after):
        est = cal.step(s)
        if est.stage != "initialising":
            break
    assert est.stage == "full"
    pinned = {n for n, ok in est.identifiable.items() if not ok}
    expected = {"theta1", "alpha0", "a0", "d1"} | ({"d3"} if demo == "puma560" else set())
    assert pinned == expected
    ratio = cal._filter.identifiability.ratio
    # pinned columns are dependent to rounding; the kept ones are far above the threshold
    assert max(ratio[n] for n in pinned) < 1e-9
    assert min(ratio[n] for n in ratio if n not in pinned) > 1e-3
    for n in pinned:
        assert est.link_errors[n] == 0.0 and est.link_std[n] is None


def test_folding_rows_gives_the_stacked_jacobians_triangular_factor(rng):
    """``fold_rows``, a block of rows at a time from zero, gives the
    triangular factor of the stacked rows: upper triangular, ``R^T R`` the
    stack's Gram matrix to rounding, and the rank test's outcome and ratios
    of the stack itself (columns scaled over seven decades, one repeated)."""
    from onlinecal.estimators.identifiability import fold_rows
    blocks = [rng.normal(size=(16, 8)) * np.logspace(-3, 4, 8) for _ in range(10)]
    for B in blocks:
        B[:, 5] = 2.0 * B[:, 1]
    R = np.zeros((8, 8))
    for B in blocks:
        R = fold_rows(R, B.copy())
    J = np.vstack(blocks)
    assert np.array_equal(R, np.triu(R))
    assert np.abs(R.T @ R - J.T @ J).max() < 1e-13 * np.abs(J.T @ J).max()
    names = ["m0", "m1"], [f"p{i}" for i in range(6)]
    folded, stacked = rank_test(R, *names), rank_test(J, *names)
    assert folded.identifiable == stacked.identifiable and not folded.identifiable["p3"]
    assert all(abs(folded.ratio[n] - stacked.ratio[n]) < 1e-9 for n in names[1])
