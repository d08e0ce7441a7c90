"""A URDF arm's bad inputs on the command line: ``onlinecal calibrate`` of
a device log whose ``[robot]`` names a missing link, a branching chain, a
mimic joint or a floating or planar joint inside the chain, or a xacro that
does not expand exits 2 with one line naming the file, the element and the
fix (no traceback). The messages themselves are checked on the Python API
in tests/test_urdf_read.py; a bag's JointState lacking a chain joint (the
seventh bad input) in tests/test_urdf_joints.py, as ``onlinecal track``
takes no URDF arm yet."""

import re
import shutil

import pytest
from clirun import run_cli
from urdf_fixtures import simulated_panda_log

SETUP_LINKS = 'base_link = "panda_link0"\ntip_link = "panda_link8"'
BAD_XACRO = ('<robot xmlns:xacro="http://www.ros.org/wiki/xacro" name="r">'
             "<xacro:no_such_macro/></robot>")


def _links(base, tip):
    return lambda setup, urdf: (setup.replace(SETUP_LINKS, f'base_link = "{base}"\n'
                                                           f'tip_link = "{tip}"'), urdf)


def _joint4(kind):
    return lambda setup, urdf: (setup, urdf.replace('<joint name="panda_joint4" '
                                                    'type="revolute">',
                                                    f'<joint name="panda_joint4" type="{kind}">'))


#: case -> (edit of (setup.toml, panda.urdf) texts, what the one line says)
CASES = {
    "missing link": (_links("panda_link0", "panda_link9"),
                     r"setup.toml \[robot\] urdf: .*panda.urdf: \[robot\] tip_link "
                     r"'panda_link9' is not a <link> of this URDF; did you mean 'panda_link8'"),
    "branching chain": (_links("panda_leftfinger", "panda_rightfinger"),
                        r"panda.urdf: tip_link 'panda_rightfinger' is not below base_link "
                        r"'panda_leftfinger' .*choose a base_link on the way"),
    "mimic joint": (_links("panda_link0", "panda_rightfinger"),
                    r"panda.urdf: <joint name='panda_finger_joint2'> mimics joint "
                    r"'panda_finger_joint1' .*choose a tip_link before it, or remove its "
                    r"<mimic>"),
    "floating joint": (_joint4("floating"),
                       r"panda.urdf: <joint name='panda_joint4'> has type 'floating' .*or "
                       "make it fixed"),
    "planar joint": (_joint4("planar"),
                     r"panda.urdf: <joint name='panda_joint4'> has type 'planar' .*or make "
                     "it fixed"),
    "xacro": (lambda setup, urdf: (setup.replace('urdf = "panda.urdf"',
                                                 'urdf = "bad.urdf.xacro"'), urdf),
              r"bad.urdf.xacro: the xacro does not expand \(XacroException: unknown macro "
              r"name: xacro:no_such_macro\); fix the xacro"),
}


@pytest.fixture(scope="module")
def panda_log(tmp_path_factory):
    return simulated_panda_log(tmp_path_factory.mktemp("panda_log"), 20)


@pytest.mark.parametrize("case", CASES)
def test_a_bad_urdf_input_exits_2_with_one_line(panda_log, tmp_path, case):
    edit, match = CASES[case]
    log = tmp_path / "log"
    shutil.copytree(panda_log, log)
    before = (log / "setup.toml").read_text(), (log / "panda.urdf").read_text()
    setup, urdf = edit(*before)
    assert (setup, urdf) != before                                  # the edit took
    (log / "setup.toml").write_text(setup)
    (log / "panda.urdf").write_text(urdf)
    (log / "bad.urdf.xacro").write_text(BAD_XACRO)
    r = run_cli("calibrate", str(log), "--out", "result.json", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("onlinecal calibrate: error: ")
    assert re.search(match, lines[0]), lines[0]
    assert not (tmp_path / "result.json").exists()
