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
