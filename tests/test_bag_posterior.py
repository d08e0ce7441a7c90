"""The batch posterior the bag benchmark holds the filter's 1-sigmas to
(:func:`onlinecal_sim.study.filter_posterior`, ``benchmarks.bag_honesty``)
is the filter's own: where a fit of the early window has just become the
filter's state, the two agree.

A continuous recording (:func:`onlinecal_sim.recording.record`, seed 0:
the paper arm on a spline, 10 Hz frames, joints at 50 Hz, a 30 ms time
offset estimated), its exact corners plus 0.5 px of white noise at the
stated 0.5 px, the joints read at the stamps.
"""

import dataclasses

import numpy as np

import onlinecal as oc
from onlinecal.model.config import Config
from onlinecal_sim.recording import record
from onlinecal_sim.study import filter_posterior

#: a fit ends when its step is below half its 1-sigma in every column
#: (``window_fit.STEP_SIGMAS``); its covariance is that of its last pass,
#: linearised up to that step away from the solution the posterior is
#: taken at. At the two fits of this recording (13 and 28 frames) the
#: link 1-sigmas of the two differ by 1.4% at most (measured); 3% is under
#: a third of the gap the benchmark looks for (its [0.9, 1.1] band).
TOLERANCE = 0.03


def test_a_fit_of_the_window_is_the_batch_posterior_of_its_frames():
    rec = record(dataclasses.replace(Config().scenario, seed=0), 30, time_offset=0.03)
    log = rec.log(0.5, seed=0)
    cfg = dataclasses.replace(Config(), filter=dataclasses.replace(
        Config().filter, estimate_time_offset=True))
    cal, used, ended, deferred = oc.Calibrator(log.setup, cfg), [], [], False
    for s in log.samples():
        est = cal.step(s)
        if est.accepted:
            used.append(s)
        if est.stage == "full" and deferred and not est.deferred:
            names, _, cov, dropped = filter_posterior(cal, used)
            ended.append((len(used), np.sqrt(np.diag(cal.link_covariance(names))
                                             / np.diag(cov)), dropped))
        deferred = est.deferred
    assert len(ended) >= 1, "no refit of the window ended within the recording"
    for frames, ratio, dropped in ended:
        assert dropped == (0, 0), (frames, dropped)
        assert np.all(np.abs(ratio - 1) <= TOLERANCE), (frames, ratio)
