"""A parameter the early window determines only weakly stays in the state
at its prior (``Identifiability.estimated``).

A continuous recording (:func:`onlinecal_sim.recording.record`, seed 5:
the paper arm on a spline, 10 Hz frames, a 30 ms time offset estimated),
its exact corners plus 0.5 px of white noise at the stated 0.5 px, the
joints read at their stamps plus the offset (as ``onlinecal calibrate``
reads them after its first pass: the offset's second-order model is then
expanded about the truth, docs/model.md section 13). At the
first fit (10 frames) the columns of alpha1, a1, d2 and d3 keep 5e-4 to
8e-4 of their length orthogonal to the others (measured): a rank test at
a threshold of 1e-3 finds them weak, as a tracked bag's first window of a
smoothly moving arm finds some of its parameters at the default one.
Pinned at nominal, their 0.5 deg / 5 mm errors were absorbed by the
others: NEES 21.3 on the 5 links left (measured), above this test's
quantile; kept at their priors, 6.8 on 8.
"""

import dataclasses

import numpy as np
import pytest
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.estimators.identifiability import Identifiability
from onlinecal.model.config import Config
from onlinecal.model.parameters import TIME_OFFSET
from onlinecal_sim.recording import record

#: the gauge of the paper arm seen by cameras on its flange (docs/formats.md)
GAUGE = {"theta1", "alpha0", "a0", "d1"}
#: one fixed seed: a consistent filter's NEES exceeds this quantile of
#: chi-square on its dof with probability 1e-3
QUANTILE = 0.999


def test_estimated_are_the_identifiable_and_the_weak():
    ident = Identifiability({"a": True, "b": False, "c": False},
                            {"a": 0.5, "b": 1e-6, "c": 1e-15}, (), 1e-4)
    assert ident.weak == ("b",)
    assert ident.estimated == ("a", "b")


def _nees(est, truth, names):
    z = np.array([(est.link_errors[n] - truth[n]) / est.link_std[n] for n in names])
    return float(z @ z), z.size


@pytest.fixture(scope="module")
def weak_run():
    rec = record(dataclasses.replace(Config().scenario, seed=5), 60)
    log = rec.log(0.5, seed=5)
    cfg = dataclasses.replace(Config(), filter=dataclasses.replace(
        Config().filter, estimate_time_offset=True, identifiability_threshold=1e-3))
    cal = oc.Calibrator(log.setup, cfg)
    truth, first = rec.world.truth()["link_errors"], None
    for s in log.samples(joints_at=rec.time_offset):
        est = cal.step(s)
        if first is None and est.stage == "full":
            in_state = [n for n in truth if est.link_std.get(n)]
            first = (cal._filter.identifiability, _nees(est, truth, in_state))
    names = [n for n in est.link_errors if est.identifiable[n]]
    return first, _nees(est, truth, names), cal


def test_weak_parameters_keep_their_prior_at_the_first_fit(weak_run):
    (ident, (nees, dof)), *_ = weak_run
    assert set(ident.pinned) > GAUGE and ident.weak, ident.ratio
    assert nees <= chi2.ppf(QUANTILE, dof), (nees, dof)
    assert dof == len(set(ident.identifiable) - GAUGE - {TIME_OFFSET})


def test_the_filter_ends_consistent(weak_run):
    _, (nees, dof), cal = weak_run
    assert dof == 8
    assert nees <= chi2.ppf(QUANTILE, dof), (nees, dof)
    assert cal.used >= 55
