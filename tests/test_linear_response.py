"""The full-information filter's covariance is right to first order
(onlinecal_sim.linear_response: the estimate differentiated with respect to every
image coordinate, no Monte Carlo)."""

from onlinecal.model.config import Config, FilterConfig, Scenario
from onlinecal_sim import build_world
from onlinecal_sim.linear_response import STEP, linear_response


def test_full_information_covariance_bounds_its_first_order_error():
    """Over 8 frames (filter from frame 7: the first fit starts at frame 6,
    and a budget larger than its work ends it in the next step) the
    first-order covariance of the
    estimate, P_lin, never exceeds the reported P: P = (prior information +
    data information)^-1, so every eigenvalue of P^-1 P_lin is 1 minus the
    prior's share of that direction, at most 1, and 1 where the data
    dominate (so P is not merely inflated). The bounds allow the forward
    difference's truncation, of order STEP = 1e-3 (relative)."""
    world = build_world(Scenario())
    cfg = Config(scenario=world.scenario, filter=FilterConfig(identify_after=6,
                                                                   step_budget=10_000))
    lr = linear_response(world, cfg, 8, (8,))[8]
    ev = lr.eigenvalues()
    assert ev.size == 8
    assert 1 - 10 * STEP <= ev.max() <= 1 + 10 * STEP, ev
