"""``Snapshot.predicted_tool_rms``, the stopping rule's figure: the linear
prediction of the tool (rig origin) error over the documented test set
agrees with a Monte Carlo of the estimate's own covariance, and it falls as
frames arrive."""

import numpy as np

import onlinecal as oc
from onlinecal.estimate import TOOL_TEST_SIZE, tool_test_set
from onlinecal_sim import stream
from onlinecal_sim.devices import DeviceScenario, build_device_world
from onlinecal_sim.scenario import Scenario, build_world


def _monte_carlo(est, draws: int, rng) -> float:
    """RMS over the test set and ``draws`` draws of the parameters from the
    estimate's covariance (over the estimated ones) of the tool position's
    deviation from the estimate's."""
    params = est.parameters
    names = params.names[:params.kinematic_size]
    slot = {n: i for i, n in enumerate(est.state_names)}
    cols = [k for k, n in enumerate(names) if n in slot]
    at = [slot[names[k]] for k in cols]
    L = np.linalg.cholesky(est.covariance[np.ix_(at, at)])
    Q = tool_test_set(params.robot)
    e = np.zeros(params.size)
    e[:len(est.errors)] = est.errors
    t0 = params.model(e).fk(Q)[:, :3, 3]
    sq = 0.0
    for _ in range(draws):
        d = e.copy()
        d[cols] += L @ rng.standard_normal(len(cols))
        sq += np.sum((params.model(d).fk(Q)[:, :3, 3] - t0) ** 2)
    return float(np.sqrt(sq / (draws * TOOL_TEST_SIZE)))


def test_prediction_matches_monte_carlo_and_falls_with_frames():
    """A pose-device run: the prediction at frames 40 and 120 against 400
    draws of its covariance (the draws' RMS has a relative spread of about
    1 / sqrt(2 * 400 * 100 * 3) = 0.2%; the 3% bound leaves the first-order
    model's own error, the errors being ~1e-4 of the reach), and the
    prediction falls between the two."""
    world = build_device_world(DeviceScenario(samples=120))
    cal = oc.Calibrator(world.setup)
    ests = [cal.step(f) for f in world.frames(0)]
    rng = np.random.default_rng(1)
    early, late = ests[39], ests[-1]
    for est in (early, late):
        mc = _monte_carlo(est, 400, rng)
        assert abs(est.predicted_tool_rms / mc - 1) < 0.03, (est.predicted_tool_rms, mc)
    assert late.predicted_tool_rms < early.predicted_tool_rms
    assert ests[0].predicted_tool_rms is None                  # buffering: no covariance


def test_camera_prediction_falls_with_frames():
    world = build_world(Scenario())
    cal = oc.Calibrator(world.setup)
    ests = [cal.step(f) for f in stream(world, samples=200)]
    assert ests[0].predicted_tool_rms is None
    rms = [e.predicted_tool_rms for e in (ests[60], ests[120], ests[-1])]
    assert rms[0] > rms[1] > rms[2] > 0
