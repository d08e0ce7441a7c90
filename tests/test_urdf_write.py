"""The user's own URDF, calibrated: only the chain joints' origin attributes
change (a line-by-line diff on the real descriptions, comments and a mimic
finger included), pinocchio reads the written file to the calibrated FK,
offsets fold into the origins, rpy stays on its branch, a missing origin is
added, and a xacro gets the expanded URDF plus a kinematics yaml that a
xacro can read back."""

import difflib
import re

import numpy as np
import pytest
import yaml
from urdf_fixtures import FIXTURES, pinocchio_fk, random_q

import onlinecal as oc
from onlinecal.io.urdf_edit import (
    calibrated_origins,
    calibrated_urdf,
    kinematics_yaml,
    write_calibrated_urdf,
)
from onlinecal.model.chain import JointChain
from onlinecal.model.urdf import chain_from_text, read_urdf, urdf_text
from onlinecal.numerics.rotations import transform

#: the four real arms, the finger chain (prismatic, beside the mimic finger)
ARMS = ["panda", "ur5", "iiwa14", "puma560", "panda_finger"]


def _arm(name, mount=None):
    path, base, tip, packages, _ = FIXTURES[name]
    text = urdf_text(path, packages)
    return text, chain_from_text(text, base, tip, str(path), mount)


def _errors(chain, rng, size=1e-2):
    """Errors of ``size`` (m, rad) on every parameter, 1 mm on a prismatic offset."""
    e = rng.normal(0, size, (chain.n, 7))
    e[chain.prismatic, 6] *= 0.1
    return e.ravel()


def _origin_lines(text, chain):
    """Line numbers of the ``<origin`` of each chain joint (URDFs with one
    element per line, as the fixtures are)."""
    lines, found, joint = text.splitlines(), {}, None
    for k, line in enumerate(lines):
        stripped = line.strip()
        if stripped.startswith("<joint ") and "type=" in stripped:
            joint = stripped.split('name="')[1].split('"')[0]
        elif stripped.startswith("</joint>"):
            joint = None
        elif stripped.startswith("<origin") and joint in chain.names:
            found.setdefault(joint, k)
    assert sorted(found) == sorted(chain.names)
    return set(found.values())


@pytest.mark.parametrize("name", ARMS)
def test_only_the_chain_origin_lines_change(rng, name):
    text, chain = _arm(name)
    out = calibrated_urdf(text, chain, _errors(chain, rng))
    before, after = text.splitlines(), out.splitlines()
    assert len(before) == len(after)
    changed = {k for k, (a, b) in enumerate(zip(before, after)) if a != b}
    assert changed == _origin_lines(text, chain)
    ops = difflib.SequenceMatcher(None, before, after, autojunk=False).get_opcodes()
    assert all(tag in ("equal", "replace") for tag, *_ in ops)
    for k in changed:      # the same tag, its attributes in the same order
        assert before[k].split('"')[0::2] == after[k].split('"')[0::2]
    if name.startswith("panda"):
        assert "<!-- Define the hand_tcp frame -->" in out and '<mimic joint="panda_finger' in out


@pytest.mark.parametrize("name", ARMS)
def test_pinocchio_reads_the_calibrated_fk_from_the_written_urdf(rng, name):
    """1,000 configurations inside the limits: pinocchio's tip pose of the
    written file, times the rig mount, equals the calibrated chain's rig pose
    to 1e-9 m and rad; our reader of the written file agrees to 1e-12."""
    mount = transform([0.01, -0.02, 0.05], np.array([0.1, 0.2, 0.3, 0.9]) / np.sqrt(0.95))
    text, chain = _arm(name, mount)
    e = _errors(chain, rng)
    out = calibrated_urdf(text, chain, e)
    Q = random_q(chain, rng, 1000)
    expected = chain.with_errors(e).fk(Q)
    assert np.abs(pinocchio_fk(out, chain, Q) @ mount - expected).max() <= 1e-9
    reread = chain_from_text(out, chain.base_link, chain.tip_link, mount=mount)
    assert np.abs(reread.fk(Q) - expected).max() <= 1e-12
    assert np.abs(pinocchio_fk(text, chain, Q) @ mount - expected).max() > 1e-3


def test_zero_errors_leave_the_file_byte_identical():
    text, chain = _arm("panda")
    assert calibrated_urdf(text, chain, np.zeros(7 * chain.n)) == text
    e = chain.error_vector({"panda_joint3.z": 1e-3})
    out = calibrated_urdf(text, chain, e)
    diff = [line for line in difflib.ndiff(text.splitlines(), out.splitlines())
            if line[:1] in "+-"]
    assert len(diff) == 2
    assert diff[0] == '-         <origin rpy="1.5707963267948966 0 0" xyz="0 -0.316 0"/>'
    assert diff[1].startswith('+         <origin rpy="1.5707963267948966 0 0" xyz="0 -0.317 ')
    z = float(diff[1].split('xyz="')[1].split()[2].rstrip('"/>'))
    assert abs(z) <= 1e-19          # Rx(pi/2) of the double pi/2 moves z by cos(pi/2) 1e-3


def test_offsets_fold_into_the_origin_about_and_along_the_axis():
    """A revolute offset turns the origin about the joint axis (z: yaw
    grows), a prismatic one shifts it along the axis (the finger's y)."""
    text, chain = _arm("panda_finger")
    e = chain.error_vector({"panda_joint1.offset": 0.25, "panda_finger_joint1.offset": 0.002})
    new = calibrated_origins(text, chain, e)
    xyz, rpy = new["panda_joint1"]
    np.testing.assert_allclose(rpy, [0, 0, 0.25], atol=1e-16)
    np.testing.assert_array_equal(xyz, [0, 0, 0.333])
    xyz, rpy = new["panda_finger_joint1"]
    np.testing.assert_allclose(xyz, [0, 0.002, 0.0584], atol=1e-16)
    np.testing.assert_array_equal(rpy, [0, 0, 0])


ODD = """<?xml version="1.0"?>
<robot name='odd'>
  <!-- <joint name="j1"><origin xyz="9 9 9"/></joint> is a comment -->
  <ros2_control name="hw" type="system">
    <joint name="j1"><origin xyz="5 5 5"/><command_interface name="position"/></joint>
  </ros2_control>
  <link name="a"/><link name="b"/><link name="c"/>
  <joint name="j1" type="continuous">
      <parent link="a"/>
      <child link="b"/>
      <axis xyz="0 0 1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="b"/> <child link="c"/>
    <origin xyz='0.1 0 0'   />
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <gazebo reference="j2"><origin xyz="7 7 7"/></gazebo>
</robot>
"""


def test_missing_origin_and_rpy_are_added_and_nothing_else_moves(rng):
    """j1 has no <origin> (one is added, indented like its first child); j2's
    origin has no rpy (added); comments, ros2_control and gazebo <origin>s,
    quotes and spacing stay."""
    chain = chain_from_text(ODD, "a", "c")
    e = _errors(chain, rng)
    out = calibrated_urdf(ODD, chain, e)
    diff = [line for line in difflib.ndiff(ODD.splitlines(), out.splitlines())
            if line[:1] in "+-?"]
    assert [line[:1] for line in diff if line[:1] != "?"] == ["+", "-", "+"]
    assert diff[0].startswith('+       <origin xyz="') and diff[0].endswith('"/>')
    assert diff[1] == "-     <origin xyz='0.1 0 0'   />"
    assert diff[2].startswith("+     <origin xyz='") and diff[2].endswith("'   />")
    assert " rpy='" in diff[2]
    Q = random_q(chain, rng, 100)
    np.testing.assert_allclose(chain_from_text(out, "a", "c").fk(Q),
                               chain.with_errors(e).fk(Q), atol=1e-15)


def test_rpy_stays_on_the_branch_of_the_original_numbers():
    """yaw 3.1 corrected by +0.1 is written 3.2, not 3.2 - 2 pi."""
    text = ODD.replace("<origin xyz='0.1 0 0'   />", '<origin xyz="0 0 0" rpy="0 0 3.1"/>')
    chain = chain_from_text(text, "a", "c")
    _, rpy = calibrated_origins(text, chain, chain.error_vector({"j2.yaw": 0.1}))["j2"]
    np.testing.assert_allclose(rpy, [0, 0, 3.2], atol=1e-15)
    out = calibrated_urdf(text, chain, chain.error_vector({"j2.yaw": 0.1}))
    assert f'rpy="0 0 {float(rpy[2])!r}"' in out and float(repr(float(rpy[2]))) == rpy[2]


def test_a_chain_joint_missing_from_the_text_is_an_error():
    chain = JointChain.build(["elbow"], ["continuous"], [np.eye(4)], [[0, 0, 1]])
    with pytest.raises(oc.SetupError, match=r"odd.urdf: the chain's joint 'elbow' is not a "
                                            r"<joint> of this file"):
        calibrated_urdf(ODD, chain, np.zeros(7), "odd.urdf")


XACRO_READING_YAML = """<?xml version="1.0"?>
<robot name="kuka" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:property name="kin" value="${{xacro.load_yaml('{yaml}')}}"/>
{body}
</robot>
"""


def test_a_xacro_gets_the_expanded_urdf_and_a_kinematics_yaml_it_can_read(tmp_path, rng):
    """docs/formats.md's wiring: a xacro whose joint origins read the yaml
    (``${kin['joint']['x']}``...) expands to the calibrated arm."""
    path, base, tip, packages, _ = FIXTURES["iiwa14_xacro"]
    text = urdf_text(path, packages)
    chain = read_urdf(path, base, tip, packages=packages)
    e = _errors(chain, rng)
    write_calibrated_urdf(tmp_path / "cal.urdf", text, chain, e, str(path),
                          kinematics=tmp_path / "kinematics.yaml")
    table = yaml.safe_load((tmp_path / "kinematics.yaml").read_text())
    assert list(table) == list(chain.names)
    assert all(list(v) == ["x", "y", "z", "roll", "pitch", "yaw"] for v in table.values())
    body = (tmp_path / "cal.urdf").read_text().split("?>", 1)[1]
    body = body.split("<robot", 1)[1].split(">", 1)[1].rsplit("</robot>", 1)[0]
    for name in chain.names:
        k = f"kin['{name}']"
        wired_origin = (f'<origin xyz="${{{k}.x}} ${{{k}.y}} ${{{k}.z}}" '
                        f'rpy="${{{k}.roll}} ${{{k}.pitch}} ${{{k}.yaw}}"/>')
        body = re.sub(f'(<joint name="{name}".*?)<origin [^>]*/>',
                      lambda m, o=wired_origin: m.group(1) + o, body, count=1, flags=re.S)
    wired = tmp_path / "wired.urdf.xacro"
    wired.write_text(XACRO_READING_YAML.format(yaml=tmp_path / "kinematics.yaml", body=body))
    assert "${kin['joint_a1'].x}" in wired.read_text()
    Q = random_q(chain, rng, 50)
    np.testing.assert_allclose(read_urdf(wired, base, tip).fk(Q), chain.with_errors(e).fk(Q),
                               atol=1e-12)


def test_kinematics_yaml_round_trips_the_doubles(rng):
    origins = {"j": (rng.normal(size=3), rng.normal(size=3))}
    table = yaml.safe_load(kinematics_yaml(origins))
    assert [table["j"][k] for k in ("x", "y", "z")] == list(origins["j"][0])
    assert [table["j"][k] for k in ("roll", "pitch", "yaw")] == list(origins["j"][1])


def test_a_one_line_urdf_gets_its_origins_inline(rng):
    text = ('<robot name="r"><link name="a"/><link name="b"/><joint name="j" type="continuous">'
            '<parent link="a"/><child link="b"/></joint></robot>')
    chain = chain_from_text(text, "a", "b")
    e = _errors(chain, rng)
    out = calibrated_urdf(text, chain, e)
    assert out.startswith('<robot name="r"><link name="a"/><link name="b"/><joint name="j" '
                          'type="continuous"><origin xyz="')
    assert out.endswith('"/><parent link="a"/><child link="b"/></joint></robot>')
    Q = random_q(chain, rng, 20)
    np.testing.assert_allclose(chain_from_text(out, "a", "b").fk(Q), chain.with_errors(e).fk(Q),
                               atol=1e-15)
