"""Reading a chain from a URDF or xacro: the real descriptions of the test
extra (Franka Panda, UR5, KUKA LBR iiwa 14, PUMA 560) against pinocchio's
parser, xacro expansion without ROS (packages, arguments), the [robot] keys,
and the bad inputs, each a one-line error naming the file, the element and
the fix."""

import numpy as np
import pytest
from urdf_fixtures import FIXTURES, IIWA, pinocchio_fk, random_q

import onlinecal as oc
from onlinecal.model.tables import chain_from_setup
from onlinecal.model.urdf import chain_from_text, read_urdf, urdf_text
from onlinecal.numerics.rotations import transform


def _read(name):
    path, base, tip, packages, _ = FIXTURES[name]
    return urdf_text(path, packages), read_urdf(path, base, tip, packages=packages)


@pytest.mark.parametrize("name", FIXTURES)
def test_real_descriptions_parse_and_match_pinocchio(rng, name):
    """The chain's FK equals pinocchio's frame placement of the tip link in
    the base link, 1e-12 m and rad, over 200 configurations in the limits."""
    text, chain = _read(name)
    assert chain.n == FIXTURES[name][4]
    assert np.all(chain.lower < chain.upper)
    Q = random_q(chain, rng, 200)
    assert np.abs(chain.fk(Q) - pinocchio_fk(text, chain, Q)).max() <= 1e-12


def test_the_panda_urdf_is_the_built_in_panda_table(rng):
    """Franka's URDF (panda_link0 -> panda_link8, the flange) with the
    built-in rig mount is robots.panda()'s modified-DH arm, to 1e-12."""
    path = FIXTURES["panda"][0]
    chain = read_urdf(path, "panda_link0", "panda_link8", mount=transform([0, 0, 0.05]))
    Q = random_q(chain, rng, 200)
    assert np.abs(chain.fk(Q) - oc.robots.panda().fk(Q)).max() <= 1e-12


def test_fixed_joints_fold_into_the_next_origin_and_the_tip():
    """UR5: base_link -> tool0 ends in the fixed wrist_3_link-tool0 joint
    (the tip); panda_hand_tcp sits behind three fixed joints."""
    _, ur5 = _read("ur5")
    np.testing.assert_allclose(ur5.tip[:3, 3], [0, 0.0823, 0])
    _, panda = _read("panda")
    np.testing.assert_allclose(panda.tip[:3, 3], [0, 0, 0.107 + 0.1034], atol=1e-15)
    assert panda.names[-1] == "panda_joint7" and panda.tip_link == "panda_hand_tcp"


def test_prismatic_finger_and_limits_are_kept():
    _, chain = _read("panda_finger")
    assert chain.kinds[-1] == "prismatic" and chain.names[-1] == "panda_finger_joint1"
    assert (chain.lower[-1], chain.upper[-1]) == (0.0, 0.04)
    assert (chain.lower[3], chain.upper[3]) == (-3.0718, -0.0698)


def test_a_xacro_expands_to_the_chain_of_its_shipped_urdf(rng):
    """rtb-data's iiwa ships its xacro and that xacro's expansion (its PUMA's
    shipped URDF holds other lengths than its xacro: not compared)."""
    _, a = _read("iiwa14")
    _, b = _read("iiwa14_xacro")
    Q = random_q(a, rng, 50)
    assert a.names == b.names
    assert np.abs(a.fk(Q) - b.fk(Q)).max() <= 1e-12


XACRO = """<?xml version="1.0"?>
<robot name="arm" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="reach" default="0.5"/>
  <xacro:include filename="$(find arm_parts)/link.xacro"/>
  <xacro:part name="base"/>
  <xacro:part name="l1"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="l1"/>
    <origin xyz="0 0 $(arg reach)" rpy="0 0 0"/>
    <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>
"""
PART = """<robot xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:macro name="part" params="name"><link name="${name}"/></xacro:macro>
</robot>
"""


def _xacro_tree(tmp_path, parts_folder):
    (tmp_path / "desc" / "urdf").mkdir(parents=True)
    (tmp_path / parts_folder).mkdir(parents=True, exist_ok=True)
    (tmp_path / parts_folder / "link.xacro").write_text(PART)
    path = tmp_path / "desc" / "urdf" / "arm.urdf.xacro"
    path.write_text(XACRO)
    return path


def test_xacro_find_resolves_packages_args_and_folders_next_to_the_file(tmp_path):
    path = _xacro_tree(tmp_path, "desc/arm_parts")         # found walking up from the file
    chain = read_urdf(path, "base", "l1")
    assert chain.origins[0][2, 3] == 0.5
    chain = read_urdf(path, "base", "l1", xacro_args={"reach": "0.75"})
    assert chain.origins[0][2, 3] == 0.75
    elsewhere = _xacro_tree(tmp_path / "b", "vendor/parts")
    with pytest.raises(oc.SetupError, match=r"package 'arm_parts' \(\$\(find arm_parts\).*"
                                            r"add packages = \{ arm_parts = "):
        read_urdf(elsewhere, "base", "l1")
    chain = read_urdf(elsewhere, "base", "l1",
                      packages={"arm_parts": tmp_path / "b" / "vendor" / "parts"})
    assert chain.names == ("j1",)


def test_setup_robot_table_reads_the_chain_relative_to_the_setup(tmp_path):
    path = _xacro_tree(tmp_path, "vendor/parts")
    data = {"robot": {"urdf": "desc/urdf/arm.urdf.xacro", "base_link": "base",
                      "tip_link": "l1", "packages": {"arm_parts": "vendor/parts"},
                      "xacro_args": {"reach": 0.25},
                      "mount": {"translation": [0, 0, 0.1], "quaternion": [0, 0, 0, 1]}}}
    chain = chain_from_setup(data, "setup.toml", tmp_path)
    assert path.is_file() and chain.origins[0][2, 3] == 0.25
    np.testing.assert_allclose(chain.fk(np.zeros(1))[:3, 3], [0, 0, 0.35])


@pytest.mark.parametrize("robot, match", [
    ({"urdf": "x.urdf", "base_link": "a", "tip_link": "b", "alpha": [0.0]},
     r"setup.toml \[robot\] alpha: give either urdf \(with base_link and tip_link\) or the "
     "modified-DH columns"),
    ({"urdf": "x.urdf", "base_link": "a"}, r"\[robot\] tip_link: is required but missing"),
    ({"urdf": "x.urdf", "base_link": "a", "tip_link": "b", "packages": ["p"]},
     r"\[robot\] packages: expected a table of names to strings"),
    ({"urdf": "missing.urdf", "base_link": "a", "tip_link": "b"},
     r"\[robot\] urdf: .*missing.urdf: file not found; \[robot\] urdf is relative to "
     "setup.toml's folder"),
])
def test_setup_robot_table_errors_name_the_key(tmp_path, robot, match):
    with pytest.raises(oc.SetupError, match=match):
        chain_from_setup({"robot": robot}, "setup.toml", tmp_path)


def _joint(name, kind, parent, child, extra=""):
    limit = '<limit lower="-1" upper="1" effort="1" velocity="1"/>' \
        if kind in ("revolute", "prismatic") else ""
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="{child}"/><axis xyz="0 0 1"/>{limit}{extra}</joint>')


def _urdf(*joints, links=("a", "b", "c", "d")):
    return ('<robot name="r">' + "".join(f'<link name="{k}"/>' for k in links)
            + "".join(joints) + "</robot>")


SERIAL = [_joint("j1", "revolute", "a", "b"), _joint("j2", "revolute", "b", "c")]

BAD = {
    "missing link": (_urdf(*SERIAL), "a", "cc",
                     r"f.urdf: \[robot\] tip_link 'cc' is not a <link> of this URDF; did you "
                     r"mean 'c'\?"),
    "branching chain": (_urdf(*SERIAL, _joint("j3", "revolute", "a", "d")), "d", "c",
                        r"f.urdf: tip_link 'c' is not below base_link 'd' \(going up from 'c' "
                        r"ends at the root 'a': they are on different branches\); choose a "
                        "base_link on the way"),
    "two parents": (_urdf(*SERIAL, _joint("j3", "revolute", "a", "c")), "a", "c",
                    r"f.urdf: <joint name='j3'>: link 'c' is also the child of joint 'j2'; "
                    "a URDF is a tree"),
    "mimic in chain": (_urdf(SERIAL[0], _joint("j2", "revolute", "b", "c",
                                               '<mimic joint="j1" multiplier="1"/>')),
                       "a", "c",
                       r"f.urdf: <joint name='j2'> mimics joint 'j1' and lies between "
                       "base_link and tip_link; .*choose a tip_link before it, or remove its "
                       "<mimic>"),
    "floating joint": (_urdf(SERIAL[0], _joint("j2", "floating", "b", "c")), "a", "c",
                       r"f.urdf: <joint name='j2'> has type 'floating' and lies between "
                       "base_link and tip_link; .*choose base_link/tip_link so that it is "
                       "outside, or make it fixed"),
    "planar joint": (_urdf(_joint("j1", "planar", "a", "b"), SERIAL[1]), "a", "c",
                     r"<joint name='j1'> has type 'planar'"),
    "no limit": (_urdf(SERIAL[0], SERIAL[1].replace('<limit lower="-1" upper="1" effort="1" '
                                                    'velocity="1"/>', "")), "a", "c",
                 r"f.urdf: <joint name='j2'>: a revolute joint needs <limit lower=\.\.\. "
                 r"upper=\.\.\.>; add it \(or, for an unbounded revolute joint, use "
                 'type="continuous"'),
    "bad origin": (_urdf(SERIAL[0], SERIAL[1].replace("</joint>",
                                                      '<origin xyz="0 0"/></joint>')),
                   "a", "c", r"f.urdf: <joint name='j2'> <origin> xyz='0 0': expected three "
                             "finite numbers"),
    "xacro as urdf": (_urdf(SERIAL[0], SERIAL[1].replace("</joint>",
                                                         '<origin xyz="0 0 ${l1}"/></joint>')),
                      "a", "c", r"xyz='0 0 \$\{l1\}': expected three finite numbers; it is a "
                                r"xacro expression: point \[robot\] urdf at the .xacro file"),
    "only fixed": (_urdf(_joint("j1", "fixed", "a", "b")), "a", "b",
                   r"f.urdf: no revolute, continuous or prismatic joint between base_link "
                   "'a' and tip_link 'b'"),
    "not xml": ("<robot><link name='a'></robot>", "a", "b", r"f.urdf: not valid XML"),
    "not a robot": ("<sdf/>", "a", "b", r"f.urdf: the top element is <sdf>, a URDF's is "
                                        "<robot>"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_urdfs_give_one_line_errors_naming_file_element_and_fix(case):
    text, base, tip, match = BAD[case]
    with pytest.raises(oc.SetupError, match=match) as e:
        chain_from_text(text, base, tip, "f.urdf")
    assert "\n" not in str(e.value)


def test_joints_off_the_chain_do_not_matter():
    """A mimic finger or a floating marker beside the chain reads fine."""
    text = _urdf(*SERIAL, _joint("m", "floating", "b", "d"))
    assert chain_from_text(text, "a", "c").names == ("j1", "j2")
    text, _ = _read("panda")
    with pytest.raises(oc.SetupError, match="<joint name='panda_finger_joint2'> mimics joint "
                                            "'panda_finger_joint1'"):
        chain_from_text(text, "panda_link0", "panda_rightfinger", "panda.urdf")


def test_a_xacro_that_does_not_expand(tmp_path):
    path = tmp_path / "bad.urdf.xacro"
    path.write_text('<robot xmlns:xacro="http://www.ros.org/wiki/xacro">'
                    '<xacro:no_such_macro/></robot>')
    with pytest.raises(oc.SetupError, match=r"bad.urdf.xacro: the xacro does not expand "
                                            r"\(XacroException: unknown macro name: "
                                            r"xacro:no_such_macro\); fix the xacro") as e:
        read_urdf(path, "a", "b")
    assert "\n" not in str(e.value)
    plain = tmp_path / "plain.urdf"
    plain.write_text(_urdf(*SERIAL))
    with pytest.raises(oc.SetupError, match="xacro_args are given but the file is not a "
                                            r"\.xacro"):
        read_urdf(plain, "a", "c", xacro_args={"x": "1"})


def test_a_missing_package_names_it_and_the_fix():
    path = FIXTURES["iiwa14_xacro"][0]
    with pytest.raises(oc.SetupError, match=r"lbr_iiwa_14_r820.xacro: package "
                                            r"'kuka_lbr_iiwa_support' .*add packages = "):
        read_urdf(path, "base_link", "tool0")
    assert read_urdf(path, "base_link", "tool0",
                     packages={"kuka_lbr_iiwa_support": IIWA}).n == 7
