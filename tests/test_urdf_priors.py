"""Default priors that follow the arm: a length error's prior 1-sigma that
``[filter.initial_std]`` leaves unset is the arm's reach / 60 in 1-2-5
steps (:func:`onlinecal.model.parameters.length_prior`), so a metre-scale
URDF with no ``[filter]`` table calibrates as with priors set by hand,
and the millimetre arms keep the 20 they always had."""

import numpy as np
import pytest
from scipy.stats import chi2
from urdf_fixtures import FIXTURES

import onlinecal as oc
from onlinecal.estimators.device.fit import whiten
from onlinecal.factors.device import DeviceFactor
from onlinecal.model.config import FilterConfig, config_from_dict
from onlinecal.model.parameters import ParameterSet, length_prior
from onlinecal_sim.devices import DeviceScenario, build_device_world, run_device

PANDA = (str(FIXTURES["panda"][0]), "panda_link0", "panda_link8")
IIWA = (str(FIXTURES["iiwa14"][0]), "base_link", "tool0")
RUNS = 8


def test_length_priors_follow_the_reach_in_the_arms_unit():
    assert length_prior(oc.robots.paper_arm().reach()) == 20.0        # 1,200 mm
    assert length_prior(oc.robots.puma560().reach()) == 20.0          # 1,134 mm
    assert length_prior(oc.robots.panda().reach()) == 0.02            # 1.44 m
    assert (length_prior(0.3), length_prior(3000.0)) == (0.005, 50.0)
    world = build_device_world(DeviceScenario(urdf=PANDA, samples=2))
    chain = world.setup.robot
    prior = dict(zip(world.setup.parameters().names,
                     world.setup.parameters().prior_std(FilterConfig(),
                                                        pose_length=chain.reach())))
    assert prior["panda_joint1.x"] == prior["panda_joint7.z"] == 0.02
    assert prior["panda_joint1.roll"] == FilterConfig().std_alpha


def test_a_length_prior_set_in_the_config_is_kept():
    cfg = config_from_dict({"filter": {"initial_std": {"a": 0.5}}}).filter
    assert (cfg.std_a, cfg.std_d, cfg.std_mount_length) == (0.5, None, None)
    params = ParameterSet(oc.robots.panda())
    std = dict(zip(params.names, params.prior_std(cfg)))
    assert (std["a3"], std["d3"]) == (0.5, 0.02)


def _fisher(world, run) -> np.ndarray:
    """The Fisher information of the run's frames at the truth (the
    estimator's gauge) over its estimated parameters, under the true noise."""
    s = world.scenario
    w = whiten(DeviceFactor(world.setup), run.used, world.gauge_errors,
               {"sigma_position": s.sigma_position, "sigma_rotation": s.sigma_rotation})
    J = w.J.reshape(-1, w.J.shape[-1])[:, run.active]
    return J.T @ J


@pytest.mark.parametrize("urdf,kind,samples", [(PANDA, "pose", 60), (IIWA, "position", 160)])
def test_a_metre_urdf_with_no_filter_config_is_as_accurate_as_hand_set_priors(urdf, kind,
                                                                              samples):
    """Over RUNS noise draws of one log, the mean of ``d^T F d`` (chi-square
    with k degrees of freedom for an efficient estimate) lies in the 99%
    band of chi2(RUNS k) / RUNS with the default config and with priors of
    5 mm set by hand. The two estimates differ by what the priors'
    information pulls, to first order ``-F^-1 (Lambda_default - Lambda_hand)
    e`` (to 5% of itself: the online estimate is its MAP only as far as its
    relinearisations have gone), which is below 1% of the statistical error's
    norm ``sqrt(k)``: both are the ML estimate to that."""
    world = build_device_world(DeviceScenario(kind=kind, samples=samples, urdf=urdf, seed=3))
    hand = FilterConfig(std_a=0.005, std_d=0.005)
    default, by_hand = ([run_device(world, k, cfg) for k in range(RUNS)]
                        for cfg in (None, hand))
    k = default[0].active.size
    lo, hi = chi2.ppf([0.005, 0.995], RUNS * k) / RUNS
    truth = world.gauge_errors[default[0].active]
    for runs in (default, by_hand):
        nees = [(r.online - truth) @ _fisher(world, r) @ (r.online - truth) for r in runs]
        assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)
    params, reach = world.setup.parameters(), world.setup.robot.reach()
    pull = [1 / params.prior_std(cfg or FilterConfig(), pose_length=reach)[default[0].active] ** 2
            for cfg in (None, hand)]
    for a, b in zip(default, by_hand):
        assert np.array_equal(a.active, b.active)
        F = _fisher(world, a)
        gap = a.online - b.online
        predicted = -np.linalg.solve(F, (pull[0] - pull[1]) * a.online)
        miss = gap - predicted
        assert miss @ F @ miss <= 0.05 ** 2 * (predicted @ F @ predicted)
        assert gap @ F @ gap <= 0.01 ** 2 * k
