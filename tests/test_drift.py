"""A changing arm in the simulator: ``[scenario.drift]`` and
``[[scenario.knock]]`` parsed with errors naming the key, the truth per
frame following the configured rise and jumps, the frames made by the arm
of their time, and a steady scenario's frames unchanged."""

import dataclasses

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.io.logs import read_log, read_truth_errors
from onlinecal.model.config import Scenario, config_from_dict
from onlinecal_sim import build_world, stream
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.devices import DeviceScenario, build_device_world
from onlinecal_sim.stream import noise_free_images

CHANGING = {"drift": {"rate": {"theta2": 1e-4}, "warmup": {"a1": 0.5, "mount_x": -0.2},
                      "warmup_time": 30.0},
            "knock": [{"at": 12.0, "parameter": "theta3", "size": 0.0035}],
            "samples": 25}


@pytest.mark.parametrize("scenario, message", [
    ({"drift": {"rate": {"theta9": 1.0}}}, "[scenario.drift.rate] theta9: unknown parameter; "
                                           "valid names: theta1"),
    ({"drift": {"warmup": {"a1": "x"}}}, "[scenario.drift.warmup] a1: expected a number"),
    ({"drift": {"warmup_time": 0.0}}, "[scenario.drift] warmup_time: must be positive"),
    ({"drift": {"speed": 1.0}}, "speed"),
    ({"knock": [{"at": 1.0, "parameter": "mount_q", "size": 0.1}]},
     "parameter: unknown parameter 'mount_q'; valid names: theta1"),
    ({"knock": [{"at": 1.0, "parameter": "theta1"}]}, "size: is required but missing"),
    ({"knock": [{"at": -1.0, "parameter": "theta1", "size": 0.1}]},
     "config [[scenario.knock]] #1 at: must not be negative"),
])
def test_bad_changes_name_the_key(scenario, message):
    with pytest.raises(oc.ConfigError) as err:
        config_from_dict({"scenario": scenario})
    assert message in str(err.value)


def changing_world():
    return build_world(config_from_dict({"scenario": CHANGING}).scenario)


def test_truth_follows_the_rise_the_rate_and_the_knock():
    world = changing_world()
    t = np.array([0.0, 11.0, 12.0, 24.0])
    E = world.truth_errors(t)
    names = world.truth_names
    base = np.concatenate([world.true_errors, world.scenario.mount_error])
    rise = 1 - np.exp(-t / 30.0)
    expected = np.tile(base, (4, 1))
    expected[:, names.index("theta2")] += 1e-4 * t
    expected[:, names.index("a1")] += 0.5 * rise
    expected[:, names.index("mount_x")] -= 0.2 * rise
    expected[:, names.index("theta3")] += [0.0, 0.0, 0.0035, 0.0035]
    np.testing.assert_allclose(E, expected, rtol=0, atol=1e-15)
    untouched = [k for k, n in enumerate(names) if n not in ("theta2", "a1", "mount_x", "theta3")]
    assert np.array_equal(E[:, untouched], np.tile(base[untouched], (4, 1)))


def test_frames_are_made_by_the_arm_of_their_time():
    world = changing_world()
    frames = list(stream(world, samples=15, noise=False))
    for s in (frames[0], frames[11], frames[12], frames[14]):
        assert np.array_equal(np.stack([s.uv_left, s.uv_right]),
                              noise_free_images(world, s.t, s.q))
    before, after = world.robot_at(11.0), world.robot_at(12.0)
    q = frames[12].q
    assert not np.allclose(before.fk(q), after.fk(q))


def test_a_zero_change_gives_the_steady_frames_bit_for_bit():
    steady = build_world(Scenario())
    zero = build_world(config_from_dict({"scenario": {
        "drift": {"rate": {"theta2": 0.0}},
        "knock": [{"at": 3.0, "parameter": "d1", "size": 0.0}]}}).scenario)
    assert zero.scenario.changes and not steady.scenario.changes
    for a, b in zip(stream(steady, samples=8), stream(zero, samples=8)):
        assert a.t == b.t and np.array_equal(a.q, b.q)
        assert np.array_equal(a.uv_left, b.uv_left) and np.array_equal(a.uv_right, b.uv_right)


def test_the_log_holds_the_truth_per_frame(tmp_path):
    cfg = config_from_dict({"scenario": CHANGING})
    world, t = write_simulated_log(cfg.scenario, tmp_path / "log")
    names, E = read_truth_errors(tmp_path / "log")
    assert names == world.truth_names and E.shape == (25, len(names))
    assert np.array_equal(E, world.truth_errors(t))
    assert len(read_log(tmp_path / "log")) == 25
    write_simulated_log(Scenario(samples=3), tmp_path / "steady")
    assert read_truth_errors(tmp_path / "steady") is None


def test_a_knocked_device_measures_the_knocked_arm():
    s = DeviceScenario(samples=12, knocks=((6.0, "theta3", 0.0035),))
    world = build_device_world(s)
    steady = build_device_world(dataclasses.replace(s, knocks=()))
    E = world.truth_errors()
    k = world.setup.parameters().names.index("theta3")
    assert np.array_equal(E[:6], np.tile(world.true_errors, (6, 1)))
    assert np.all(E[6:, k] == world.true_errors[k] + 0.0035)
    a, b = world.frames(), steady.frames()
    assert all(np.array_equal(x.z, y.z) for x, y in zip(a[:6], b[:6]))
    assert not any(np.allclose(x.z, y.z, atol=1e-5) for x, y in zip(a[6:], b[6:]))
    assert steady.changing_truth() is None and world.changing_truth()[1].shape == E.shape


def test_a_pixel_log_of_a_knocked_arm(tmp_path):
    knock = {"knock": [{"at": 3.0, "parameter": "theta2", "size": 0.0035}]}
    pixels = {"samples": 6, "pixels": {"cameras": 1}}
    steady = config_from_dict({"scenario": pixels}).scenario
    knocked = config_from_dict({"scenario": {**pixels, **knock}}).scenario
    write_simulated_log(steady, tmp_path / "steady")
    write_simulated_log(knocked, tmp_path / "knocked")
    a, b = read_log(tmp_path / "steady"), read_log(tmp_path / "knocked")
    assert np.array_equal(a.pixels[:3], b.pixels[:3])
    assert not np.allclose(a.pixels[3:], b.pixels[3:], atol=1.0)
    names, E = read_truth_errors(tmp_path / "knocked")
    np.testing.assert_allclose(E[:, names.index("theta2")] - E[0, names.index("theta2")],
                               [0, 0, 0, 0.0035, 0.0035, 0.0035], rtol=0, atol=1e-15)


def test_a_warming_device_follows_its_rise():
    s = DeviceScenario(samples=5, drift_warmup=(("a2", 1e-3),), warmup_time=2.0,
                       drift_rate=(("world_x", 1e-4),))
    world = build_device_world(s)
    names = world.setup.parameters().names
    E = world.truth_errors() - world.true_errors
    t = np.arange(5.0)
    np.testing.assert_allclose(E[:, names.index("a2")], 1e-3 * (1 - np.exp(-t / 2.0)),
                               rtol=0, atol=1e-18)
    np.testing.assert_allclose(E[:, names.index("world_x")], 1e-4 * t, rtol=0, atol=1e-18)
    assert np.count_nonzero(E) == 8          # frame 0 unchanged, two parameters after
