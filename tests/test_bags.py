"""``onlinecal track BAG``: ROS 1 and ROS 2 (MCAP, sqlite3) bags written with
rosbags, marker corners detected in their image topics, the JointState
stream matched by name and interpolated at the frame times, and the errors
a user meets (docs/formats.md "onlinecal track")."""

import numpy as np
import pytest
from test_track import object_pose, undistorted_setup

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.io.logs import dumps_toml, read_log
from onlinecal_sim.bags import write_bag
from onlinecal_sim.render import render_markers

pytest.importorskip("rosbags")

TIMES = 0.1 * np.arange(5) + 0.03            # frames at 10 Hz
RATES = np.array([0.5, -1.0, 2.0])
Q0 = np.array([0.1, 0.0, -0.2])
TOPICS = "/left/image_raw,/right/image_raw"


def _images(setup):
    """Each frame's images: the left camera as in test_track, the right one
    from its own pose (25 units to the right of the left one)."""
    left, right = setup.rig.cameras
    left_to_right = np.linalg.inv(right.pose) @ left.pose
    return [(t, [render_markers(left, setup.markers, object_pose(k)),
                 render_markers(right, setup.markers, left_to_right @ object_pose(k))])
            for k, t in enumerate(TIMES)]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    root = tmp_path_factory.mktemp("bags")
    data = undistorted_setup()
    data["robot"]["joint_names"] = ["shoulder", "elbow", "wrist"]
    setup_path = root / "setup.toml"
    setup_path.write_text(dumps_toml(data))
    setup = oc.load_setup(setup_path)
    # joint states at 5x the frame rate, their names in another order, one more joint
    tj = np.arange(0.0, 0.6, 0.02)
    q = Q0 + np.outer(tj, RATES)
    names = ["wrist", "gripper", "shoulder", "elbow"]
    q_msg = np.column_stack([q[:, 2], np.zeros(tj.size), q[:, 0], q[:, 1]])
    return root, setup_path, setup, tj, names, q_msg, _images(setup)


@pytest.mark.parametrize("fmt,encoding", [("mcap", "mono8"), ("sqlite3", "compressed"),
                                          ("ros1", "rgb8")])
def test_track_reads_a_bag(recording, fmt, encoding, capsys):
    root, setup_path, setup, tj, names, q_msg, frames = recording
    bag = write_bag(root / f"rec-{fmt}{'.bag' if fmt == 'ros1' else ''}", fmt, "/joint_states",
                    names, tj, q_msg, TOPICS.split(","), frames, encoding)
    out = root / f"log-{fmt}"
    assert main(["track", str(bag), "--setup", str(setup_path), "--out", str(out),
                 "--joints", "/joint_states", "--images", TOPICS]) == 0
    assert "corners found per camera" in capsys.readouterr().out
    log = read_log(out)
    np.testing.assert_allclose(log.t, TIMES, atol=1e-9)
    # linear joints: interpolation and finite differences exact, matched by name
    np.testing.assert_allclose(log.q, Q0 + np.outer(TIMES, RATES), atol=1e-9)
    np.testing.assert_allclose(log.qdot, np.broadcast_to(RATES, log.qdot.shape), atol=1e-6)
    # every visible corner of both cameras on its projection (test_track's bound)
    errors = []
    for c, cam in enumerate(setup.rig.cameras):
        to_cam = np.linalg.inv(cam.pose) @ setup.rig.cameras[0].pose
        for k in range(5):
            T = to_cam @ object_pose(k)
            uv, _ = cam.project(setup.object_points @ T[:3, :3].T + T[:3, 3])
            seen = np.all(np.isfinite(log.pixels[k, c]), axis=-1)
            if k == 3:
                assert not seen.any()
                continue
            assert seen[:4].all()
            errors.append(log.pixels[k, c, :4] - uv[:4])
    e = np.concatenate(errors)
    assert np.sqrt(np.mean(e ** 2)) < 0.3 and np.abs(e).max() < 0.6


def test_bag_errors_name_the_bag_and_the_topic(recording, capsys):
    root, setup_path, _, tj, names, q_msg, frames = recording
    bag = write_bag(root / "errors", "mcap", "/joint_states", names, tj, q_msg,
                    TOPICS.split(","), frames[:1])

    def fails(*args) -> str:
        assert main(["track", str(bag), "--setup", str(setup_path), "--out",
                     str(root / "x"), *args]) == 2
        return capsys.readouterr().err

    err = fails("--joints", "/joints", "--images", TOPICS)
    assert "errors: no topic '/joints'" in err and "/joint_states" in err
    err = fails("--joints", "/joint_states", "--images", "/joint_states,/right/image_raw")
    assert "/joint_states: messages of type sensor_msgs/msg/JointState" in err
    err = fails("--joints", "/joint_states", "--images", "/left/image_raw")
    assert "--images: 1 topics for 2 cameras" in err
    err = fails("--images", TOPICS)
    assert "needs --joints TOPIC" in err
    wrong = root / "wrong.toml"
    data = undistorted_setup()
    data["robot"]["joint_names"] = ["shoulder", "elbow", "hand"]
    wrong.write_text(dumps_toml(data))
    assert main(["track", str(bag), "--setup", str(wrong), "--out", str(root / "x"),
                 "--joints", "/joint_states", "--images", TOPICS]) == 2
    assert "joint 'hand' of [robot] joint_names not in the message" in capsys.readouterr().err


def test_simulated_recording_goes_bag_track_calibrate(tmp_path):
    """``simulate --bag`` (a continuous recording, joints at 5x the frame
    rate, no time offset) -> ``track`` -> ``calibrate``: every frame seen,
    and the identified link errors within 5 of their reported sigmas of the
    truth (the detector's corners carry a small bias, so the bound is
    loose on purpose)."""
    import json

    from onlinecal.io.logs import read_truth
    assert main(["simulate", "--bag", "--samples", "60", "--out", str(tmp_path / "sim")]) == 0
    assert main(["track", str(tmp_path / "sim" / "bag"), "--setup",
                 str(tmp_path / "sim" / "setup.toml"), "--out", str(tmp_path / "log"),
                 "--joints", "/joint_states", "--images", TOPICS]) == 0
    assert main(["calibrate", str(tmp_path / "log"), "--out", str(tmp_path / "r.json")]) == 0
    r = json.loads((tmp_path / "r.json").read_text())
    assert r["samples"]["used"] >= 55
    truth = read_truth(tmp_path / "sim")["link_errors"]
    z = [(p["error"] - truth[n]) / p["std"] for n, p in r["parameters"].items()
         if p["identifiable"]]
    assert len(z) >= 6 and max(map(abs, z)) < 5, z


def test_a_bag_with_a_time_offset_goes_track_calibrate_with_the_offset_state(tmp_path):
    """``simulate --bag --time-offset 0.03`` -> ``track`` -> ``calibrate``
    with ``estimate_time_offset``: result.json's offset within 3 of its
    1-sigma of the truth (fixed seed; beyond 3 sigma has probability
    0.0027), that 1-sigma within 5% of the offset's Cramér-Rao bound and
    below 5 ms; without the key, no ``time_offset`` is reported."""
    import json
    assert main(["simulate", "--bag", "--samples", "60", "--time-offset", "0.03",
                 "--out", str(tmp_path / "sim")]) == 0
    assert main(["track", str(tmp_path / "sim" / "bag"), "--setup",
                 str(tmp_path / "sim" / "setup.toml"), "--out", str(tmp_path / "log"),
                 "--joints", "/joint_states", "--images", TOPICS]) == 0
    config = tmp_path / "offset.toml"
    config.write_text("[filter]\nestimate_time_offset = true\n")
    assert main(["calibrate", str(tmp_path / "log"), "--config", str(config),
                 "--out", str(tmp_path / "r.json")]) == 0
    off = json.loads((tmp_path / "r.json").read_text())["time_offset"]
    assert off["identifiable"] and abs(off["value"] - 0.03) < 3 * off["std"], off
    assert abs(off["std"] / off["crlb"] - 1) < 0.05 and off["std"] < 0.005
    assert main(["calibrate", str(tmp_path / "log"), "--out", str(tmp_path / "r0.json")]) == 0
    assert "time_offset" not in json.loads((tmp_path / "r0.json").read_text())


def test_a_message_without_a_header_stamp_takes_the_bags_log_time():
    from types import SimpleNamespace

    from onlinecal.io.bags import _stamp

    def msg(sec, nanosec):
        return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec,
                                                                             nanosec=nanosec)))
    assert _stamp(msg(12, 500_000_000), 99_000_000_000) == 12.5
    assert _stamp(msg(0, 0), 3_250_000_000) == 3.25


def test_a_bag_tracks_and_calibrates_through_a_urdf_setup(tmp_path):
    """The same simulated bag tracked and calibrated with its arm as the
    modified-DH table and as a URDF (``[robot] urdf``; the bag's
    JointState read by the URDF's joint names): the same frames used, as
    many parameters identified (the two error models span the same
    first-order motions of the rig), and ``--urdf-out`` writes the user's
    file calibrated. (Their NIS differ by the two models' priors over the
    short window; tests/test_urdf_cameras.py compares it on 150 frames.)"""
    import json

    from onlinecal.io.logs import dumps_toml
    from onlinecal.model.setup import load_setup
    from onlinecal_sim.urdf_arm import as_urdf
    sim = tmp_path / "sim"
    assert main(["simulate", "--bag", "--samples", "60", "--out", str(sim)]) == 0
    urdf_setup = as_urdf(load_setup(sim / "setup.toml"), sim)
    (sim / "urdf_setup.toml").write_text(dumps_toml(urdf_setup.to_dict(sim)))
    results = []
    for setup in ("setup.toml", "urdf_setup.toml"):
        log, out = tmp_path / f"log-{setup}", tmp_path / f"r-{setup}.json"
        assert main(["track", str(sim / "bag"), "--setup", str(sim / setup), "--out", str(log),
                     "--joints", "/joint_states", "--images", TOPICS]) == 0
        extra = ["--urdf-out", str(tmp_path / "calibrated.urdf")] if "urdf" in setup else []
        assert main(["calibrate", str(log), "--out", str(out), *extra]) == 0
        results.append(json.loads(out.read_text()))
    mdh, urdf = results
    assert mdh["samples"]["used"] == urdf["samples"]["used"] >= 55
    identified = [sum(p["identifiable"] for p in r["parameters"].values()) for r in results]
    assert identified[0] == identified[1] > 0
    assert "joint1.offset" in urdf["parameters"] and (tmp_path / "calibrated.urdf").exists()
