"""``calibrate --rrd`` of a device log (docs/formats.md "The recording"):
the arm, the target measured against predicted, and the link errors'
estimates converging with their ``±2σ`` bands, read back from the file."""

import json

import numpy as np
import pytest
from clirun import run_cli
from rrd import read_rrd

from onlinecal.io.logs import read_truth
from onlinecal.viz.recorder import DEG, group_of


@pytest.mark.parametrize("kind,sensor", [("pose", "flange"), ("position", "world")])
def test_a_device_log_is_recorded(tmp_path, kind, sensor):
    """Simulated (the built-in panda, 100 frames): every used frame draws
    the arm and the target measured and predicted; each identifiable
    parameter's last recorded estimate is result.json's, its band ±2σ
    about it, narrower than at the first fit; the estimate lies within 4.4
    of its σ of the truth (two-sided 1e-5 per parameter); the measured
    target ends within a few noise σ of the predicted one (3-D distance:
    about sqrt(3) σ) after starting far from it."""
    sim = run_cli("simulate", "--measurement", kind, "--sensor", sensor, "--out", "log",
                  cwd=tmp_path)
    assert sim.returncode == 0, sim.stderr
    r = run_cli("calibrate", "log", "--rrd", "run.rrd", "--out", "r.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "r.json").read_text())
    truth = read_truth(tmp_path / "log")["gauge"]
    rrd = read_rrd(tmp_path / "run.rrd")
    used = result["samples"]["used"]
    for path in ("/world/arm", "/world/arm/joints", "/world/sensor", "/world/target/measured",
                 "/world/target/predicted", "/residual/position"):
        assert rrd[path]["rows"] == used, path
    if kind == "pose":
        assert rrd["/residual/rotation"]["rows"] == used
    else:
        assert "/residual/rotation" not in rrd
    ident = [n for n, p in result["parameters"].items() if p["identifiable"]]
    assert len(ident) > 20 and any(n.startswith("world_") for n in ident)
    for name in ident:
        p, g = result["parameters"][name], group_of(name)
        scale = DEG if g in ("theta", "alpha", "mount_rotation", "world_rotation") else 1.0
        est, band = rrd[f"/links/{g}/{name}/estimate"], rrd[f"/links/{g}/{name}/band"]
        assert est["values"][-1][0] == pytest.approx(p["error"] * scale, rel=1e-9, abs=1e-15)
        hi, lo = band["values"][-1]
        assert hi - lo == pytest.approx(4 * p["std"] * scale, rel=1e-9)
        assert band["values"][0][0] - band["values"][0][1] > hi - lo, name   # it narrows
        assert abs(p["error"] - truth[name]) < 4.4 * p["std"], name
    distance = np.array(rrd["/residual/position"]["values"])[:, 0]
    sigma = 1e-4                        # the simulator's noise per coordinate
    assert np.median(distance[-20:]) < 3 * sigma < 30 * sigma < distance[0]
