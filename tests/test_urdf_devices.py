"""A URDF arm calibrated from a device log: the joint-origin error model
(``J.x .. J.offset``) through the device factor and filter, the rank test's
count of what a pose or a position device identifies, the estimate's
consistency, and the log written and read back with its URDF beside it."""

import json

import numpy as np
import pytest
from clirun import run_cli
from restore import stepped_twins
from scipy.stats import chi2
from urdf_fixtures import FIXTURES

from onlinecal.io.logs import read_log
from onlinecal.model.urdf import read_urdf
from onlinecal_sim.devices import DeviceScenario, build_device_world, run_device

PANDA = (str(FIXTURES["panda"][0]), "panda_link0", "panda_link8")
IIWA = (str(FIXTURES["iiwa14"][0]), "base_link", "tool0")


def _identifiable(chain, kind: str) -> int:
    """What a pose (position) device identifies of a serial arm with both of
    its poses unknown: 4 per revolute joint, 2 per prismatic, 6 (3) for
    the two poses together."""
    prismatic = int(chain.prismatic.sum())
    return 4 * (chain.n - prismatic) + 2 * prismatic + (6 if kind == "pose" else 3)


@pytest.mark.parametrize("urdf,kind", [(PANDA, "pose"), (IIWA, "position")])
def test_a_urdf_arm_is_identified_and_consistent(urdf, kind):
    """The rank test keeps exactly the identifiable count and pins the rest,
    and over 4 noise draws the online estimate's NEES against the truth in
    the estimator's gauge lies in the 99% band of the mean of 4 chi-square
    variables with k degrees of freedom (chi2(4k) / 4)."""
    world = build_device_world(DeviceScenario(kind=kind, sensor="flange", samples=160,
                                              urdf=urdf, seed=3))
    chain = world.setup.robot
    names = world.setup.parameters().names
    assert names[:7] == tuple(f"{chain.names[0]}.{p}" for p in
                              ("x", "y", "z", "roll", "pitch", "yaw", "offset"))
    runs = [run_device(world, k) for k in range(4)]
    active = runs[0].active
    assert active.size == _identifiable(chain, kind)
    truth = world.gauge_errors[active]
    nees = [(r.online - truth) @ np.linalg.solve(r.covariance, r.online - truth) for r in runs]
    k = active.size
    lo, hi = chi2.ppf([0.005, 0.995], 4 * k) / 4
    assert lo <= np.mean(nees) <= hi, (np.mean(nees), lo, hi)


def test_a_urdf_device_log_is_written_read_and_calibrated(tmp_path):
    """``simulate --urdf`` copies the URDF into the log and names it
    relatively; the log reads back to the same chain; ``calibrate`` reports
    the URDF's joint names; a checkpoint continues bit-identically."""
    log = tmp_path / "log"
    r = run_cli("simulate", "--measurement", "pose", "--urdf", PANDA[0], "--base-link", PANDA[1],
                "--tip-link", PANDA[2], "--samples", "90", "--out", str(log), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert 'urdf = "panda.urdf"' in (log / "setup.toml").read_text()
    back = read_log(log)
    chain = back.setup.robot
    assert chain.names == tuple(f"panda_joint{i}" for i in range(1, 8))
    world = build_device_world(DeviceScenario(kind="pose", urdf=PANDA, samples=90))
    np.testing.assert_array_equal(chain.origins, world.setup.robot.origins)
    r = run_cli("calibrate", str(log), "--out", "result.json", "--urdf-out", "calibrated.urdf",
                "--kinematics-yaml", "kinematics.yaml", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "result.json").read_text())
    assert "panda_joint4.offset" in result["parameters"]
    errors = back.setup.parameters().vector(
        {n: p["error"] for n, p in result["parameters"].items()})[:7 * chain.n]
    written = read_urdf(tmp_path / "calibrated.urdf", PANDA[1], PANDA[2], mount=chain.mount)
    Q = np.random.default_rng(0).uniform(chain.lower, chain.upper, (50, chain.n))
    np.testing.assert_allclose(written.fk(Q), chain.with_errors(errors).fk(Q), atol=1e-12)
    old = (log / "panda.urdf").read_text().splitlines()
    new = (tmp_path / "calibrated.urdf").read_text().splitlines()
    assert len(old) == len(new)
    changed = [a for a, b in zip(old, new) if a != b]
    assert changed and all("<origin" in a for a in changed)
    assert "panda_joint1:" in (tmp_path / "kinematics.yaml").read_text()
    frames = list(back.samples())
    _, pairs = stepped_twins(back.setup, frames, 45)
    for x, y in pairs:
        np.testing.assert_array_equal(x.errors, y.errors)
        np.testing.assert_array_equal(x.covariance, y.covariance)
