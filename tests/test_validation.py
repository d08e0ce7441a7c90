"""Held-out validation's "before" (docs/formats.md ``validation``): the
nominal arm's best fit of what is not the arm, the same as an independent
plain least-squares fit of the same frames, and never a gated one."""

import json

import numpy as np
import pytest
from scipy.optimize import least_squares

from onlinecal.cli import main
from onlinecal.estimators import validation
from onlinecal.estimators.device.fit import fit_device
from onlinecal.factors.device import DeviceFactor
from onlinecal.io.logs import write_device_log
from onlinecal.model.config import FilterConfig
from onlinecal_sim.devices import DeviceScenario, build_device_world

SIGMA = 1e-4        # the tracker's noise per coordinate, m


@pytest.fixture(scope="module")
def tracker():
    """A laser tracker in the world seeing a reflector on a Panda's flange,
    the links off by 1 cm / 10 mrad: the nominal arm misses by ~100 sigma."""
    world = build_device_world(DeviceScenario(kind="position", sensor="world", samples=100,
                                              sigma_position=SIGMA, error_angle=1e-2,
                                              error_length=1e-2))
    return world, world.frames()


def plain_fit(setup, frames) -> np.ndarray:
    """The device poses fitted alone by scipy's Levenberg-Marquardt on the
    raw position residuals (link errors held at 0), to convergence."""
    factor, n4 = DeviceFactor(setup), 4 * setup.robot.n
    q = np.array([f.q for f in frames])
    z = np.array([f.z for f in frames])

    def residual(poses):
        e = np.concatenate([np.zeros(n4), poses])
        return factor.residual(z, factor.predict(e, q)).ravel()

    poses = least_squares(residual, np.zeros(setup.parameters().size - n4), method="lm",
                          xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    return np.concatenate([np.zeros(n4), poses])


def test_before_is_the_plain_least_squares_fit(tracker):
    """The held-out RMS of the nominal arm equals that of the independent
    plain fit (the pinned pose directions aside, which no prediction
    sees); a fit gated at the calibrator's gate probability drops frames
    the nominal arm cannot explain and scores worse on the held-out ones."""
    world, frames = tracker
    setup = world.setup
    held = validation.held_out(len(frames), 0.2)
    train = [f for f, h in zip(frames, held) if not h]
    test = [f for f, h in zip(frames, held) if h]
    cfg = FilterConfig()
    before = validation.device_scores(setup, test, validation.nominal_fit(setup, train, cfg))
    plain = validation.device_scores(setup, test, plain_fit(setup, train))
    assert before["rms_position"] == pytest.approx(plain["rms_position"], rel=1e-6)
    assert before["rms_position"] > 30 * SIGMA           # the nominal arm is far off
    free = np.arange(4 * setup.robot.n, setup.parameters().size)
    gated = fit_device(setup, train, free=free, gate_probability=cfg.gate_probability)
    assert not gated.inliers.all()
    scored = validation.device_scores(setup, test, gated.errors)
    assert scored["rms_position"] > 1.01 * before["rms_position"]


def test_result_json_says_what_before_is(tracker, tmp_path):
    """``calibrate --holdout`` scores the nominal arm by the plain fit of the
    frames it used (here all training frames) and says so."""
    world, frames = tracker
    log = tmp_path / "log"
    write_device_log(log, world.setup, [f.t for f in frames], world.q,
                     np.array([f.z for f in frames]))
    out = tmp_path / "r.json"
    assert main(["calibrate", str(log), "--holdout", "0.2", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    held = validation.held_out(len(frames), 0.2)
    train = [f for f, h in zip(frames, held) if not h]
    assert result["samples"]["used"] == len(train)      # the calibrator rejected none
    v = result["validation"]
    assert v["before"] == validation.NOMINAL["device"] and "no gate" in v["before"]
    test = [f for f, h in zip(frames, held) if h]
    plain = validation.device_scores(world.setup, test, plain_fit(world.setup, train))
    assert v["rms_position_before"] == pytest.approx(plain["rms_position"], rel=1e-6)
    assert v["rms_position_after"] < 3 * SIGMA < v["rms_position_before"]
