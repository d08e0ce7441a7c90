"""A URDF arm's joints in the data: ``calibrate`` reports the frames whose
``q`` leaves the URDF's limits (counted per joint, the worst named) in its
summary and in result.json ``joint_limits``; a bag's JointState is read
by the chain's joint names, and a message that lacks one is a one-line
error naming the bag, the topic, the joint and what the message must hold."""

import json
import re
import shutil

import numpy as np
import pytest
from clirun import run_cli
from urdf_fixtures import FIXTURES, simulated_panda_log

import onlinecal as oc
from onlinecal.io.bags import read_bag_frames
from onlinecal.io.logs import read_log
from onlinecal.model.urdf import read_urdf
from onlinecal_sim.bags import write_bag

PANDA = str(FIXTURES["panda"][0])
#: panda_joint4 and panda_joint6 narrowed: (joint, attribute, URDF value, narrowed value)
NARROWED = (("panda_joint4", "upper", "-0.0698", "-0.6"), ("panda_joint6", "lower", "-0.0175",
                                                             "0.5"))


@pytest.fixture(scope="module")
def panda_log(tmp_path_factory):
    return simulated_panda_log(tmp_path_factory.mktemp("panda_log"), 40)


def _narrow(urdf: str) -> str:
    for joint, key, value, narrowed in NARROWED:
        head, tail = urdf.split(f'<joint name="{joint}"', 1)
        limit = re.search(r"<limit [^>]*>", tail).group(0)
        assert f'{key}="{value}"' in limit
        urdf = head + f'<joint name="{joint}"' + tail.replace(
            limit, limit.replace(f'{key}="{value}"', f'{key}="{narrowed}"'), 1)
    return urdf


def test_calibrate_reports_the_frames_outside_the_urdfs_limits(panda_log, tmp_path):
    r = run_cli("calibrate", str(panda_log), "--out", "inside.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "joint limits: all 40 frames inside the URDF's limits" in r.stdout
    assert json.loads((tmp_path / "inside.json").read_text())["joint_limits"]["outside"] == 0
    log = tmp_path / "log"
    shutil.copytree(panda_log, log)
    (log / "panda.urdf").write_text(_narrow((log / "panda.urdf").read_text()))
    r = run_cli("calibrate", str(log), "--out", "result.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    q = np.array([s.q for s in read_log(log).samples()])
    excess = np.column_stack([q[:, 3] + 0.6, 0.5 - q[:, 5]])          # > 0: outside
    counts = (excess > 0).sum(axis=0)
    assert counts.min() > 0 and (excess > 0).any(axis=1).sum() < 40
    row, col = np.unravel_index(np.argmax(excess), excess.shape)
    worst = ("panda_joint4", "panda_joint6")[col]
    report = json.loads((tmp_path / "result.json").read_text())["joint_limits"]
    assert report == {"frames": 40, "outside": int((excess > 0).any(axis=1).sum()),
                      "by_joint": {"panda_joint4": int(counts[0]),
                                   "panda_joint6": int(counts[1])},
                      "worst_joint": worst, "worst_excess": pytest.approx(excess[row, col]),
                      "worst_frame": int(row)}
    assert (f"joint limits: {report['outside']} of 40 frames outside the URDF's limits "
            f"(panda_joint4 {counts[0]}, panda_joint6 {counts[1]}); worst {worst} by ") in \
        r.stdout


def test_a_modified_dh_log_has_no_joint_limit_report(tmp_path):
    r = run_cli("simulate", "--measurement", "pose", "--samples", "30", "--out", "log",
                cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli("calibrate", "log", "--out", "result.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "joint_limits" not in json.loads((tmp_path / "result.json").read_text())
    assert "joint limits" not in r.stdout


def _bag(path, names, q_msg):
    """A bag of JointStates named ``names`` at 50 Hz and two blank images."""
    t = 0.02 * np.arange(q_msg.shape[0])
    image = np.zeros((8, 8), np.uint8)
    return write_bag(path, "mcap", "/joint_states", names, t, q_msg, ["/camera"],
                     [(0.1, [image]), (0.2, [image])])


def test_a_bags_joint_state_is_read_by_the_urdfs_joint_names(tmp_path):
    """Message order shuffled, the two finger joints beside the arm's seven."""
    pytest.importorskip("rosbags")
    chain = read_urdf(PANDA, "panda_link0", "panda_link8")
    rng = np.random.default_rng(4)
    q = rng.uniform(-1, 1, (20, chain.n))
    names = ["panda_finger_joint1", *chain.names[::-1], "panda_finger_joint2"]
    q_msg = np.column_stack([np.full(20, 0.01), q[:, ::-1], np.full(20, 0.01)])
    source = "the URDF panda.urdf's chain"

    def detect(camera, image):
        return np.zeros((1, 2))

    stream, t, _ = read_bag_frames(_bag(tmp_path / "ok", names, q_msg), "/joint_states",
                                   ["/camera"], detect, chain.n, chain.names,
                                   names_from=source)
    np.testing.assert_array_equal(stream.q, q)
    np.testing.assert_array_equal(t, [0.1, 0.2])
    lacking = [n for n in names if n != "panda_joint4"]
    q_lacking = np.delete(q_msg, names.index("panda_joint4"), axis=1)
    with pytest.raises(oc.LogError, match=r"lacking /joint_states: joint 'panda_joint4' of the "
                                          r"URDF panda.urdf's chain not in the message \(it "
                                          r"names \['panda_finger_joint1', 'panda_joint7', .*\]\)"
                                          r"; the JointState must name every joint of the URDF "
                                          r"panda.urdf's chain$") as e:
        read_bag_frames(_bag(tmp_path / "lacking", lacking, q_lacking), "/joint_states",
                        ["/camera"], detect, chain.n, chain.names, names_from=source)
    assert "\n" not in str(e.value)
