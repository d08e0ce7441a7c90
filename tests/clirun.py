"""Running the installed command line from tests (shared by the test modules)."""

import json
import subprocess
import sys

from onlinecal.io.logs import read_truth

BASE_GAUGE = {"theta1", "alpha0", "a0", "d1"}


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "onlinecal.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def simulate_and_calibrate(tmp_path, samples, *calibrate_args):
    """``simulate --out log`` then ``calibrate log --out result.json ...``;
    returns (result.json, truth.toml) as dicts, after checking that the
    pinned parameters are the base gauge, reported with error 0 and no std."""
    r = run_cli("simulate", "--out", "log", "--samples", str(samples), cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    r = run_cli("calibrate", "log", "--out", "result.json", *calibrate_args, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    result = json.loads((tmp_path / "result.json").read_text())
    pinned = {n: p for n, p in result["parameters"].items() if not p["identifiable"]}
    assert set(pinned) == BASE_GAUGE
    assert all(p["std"] is None and p["error"] == 0.0 for p in pinned.values())
    return result, read_truth(tmp_path / "log")
