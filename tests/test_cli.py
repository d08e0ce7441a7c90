"""The command line's user errors (exit 2, one line naming file and key, no
traceback), setups of the wrong kind, what ``--help`` and the early errors
import (nothing heavy), the kernels' cache locators under lazy imports, the
[filter] variances, ``calibrate --rrd`` and ``--urdf``."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.cli import main
from onlinecal.io.logs import read_log
from onlinecal.io.urdf import write_urdf
from onlinecal_sim.cli import write_simulated_log
from tests.test_demo import read_rrd

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def logdir(tmp_path_factory):
    out = tmp_path_factory.mktemp("log") / "log"
    write_simulated_log(oc.Config().scenario, out, samples=30)
    return out


def fails(capsys, *argv) -> str:
    """Run the CLI in-process; it must exit 2 with one line on stderr."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


CONFIG_ERRORS = [
    (None, "missing.toml: file not found"),
    ("[filter\n", "cfg.toml: not valid TOML"),
    ("[filter]\nstage_swich = 3\n", "cfg.toml [filter] stage_swich: unknown key"),
    ("[filter.initial_std]\ntheta = -0.01\n", "cfg.toml [filter.initial_std] theta: must be "
                                              "positive"),
    ("[filter.initial_std]\nd = 0.0\n", "cfg.toml [filter.initial_std] d: must be positive"),
    ("[filter.initial_std]\na = inf\n", "cfg.toml [filter.initial_std] a: must be finite"),
    ("[filter.process_noise]\nomega = nan\n", "cfg.toml [filter.process_noise] omega: must be "
                                              "finite"),
    ("[filter.process_noise]\nlink_angle = -1e-9\n", "cfg.toml [filter.process_noise] "
                                                     "link_angle: must not be negative"),
    ("[filter]\nmeasurement_scale = 0\n", "cfg.toml [filter] measurement_scale: must be "
                                          "positive"),
    ("[scenario.stereo]\nnoise_px = -0.5\n", "cfg.toml [scenario.stereo] noise_px: must be "
                                             "positive"),
    ("[filter.initial_std]\ntheta = \"2 deg\"\n", "cfg.toml [filter.initial_std] theta: "
                                                  "expected a number"),
]


@pytest.mark.parametrize("command", ["demo", "simulate", "calibrate"])
@pytest.mark.parametrize("text, message", CONFIG_ERRORS)
def test_config_errors_exit_2_naming_file_and_key(tmp_path, capsys, logdir, command, text,
                                                  message):
    cfg = tmp_path / "missing.toml"
    if text is not None:
        cfg = tmp_path / "cfg.toml"
        cfg.write_text(text)
    argv = {"demo": ["demo", "--config", cfg, "--rrd", tmp_path / "x.rrd"],
            "simulate": ["simulate", "--config", cfg, "--out", tmp_path / "out"],
            "calibrate": ["calibrate", logdir, "--config", cfg, "--out", tmp_path / "r.json"]}
    assert message in fails(capsys, *argv[command])
    assert not (tmp_path / "x.rrd").exists() and not (tmp_path / "r.json").exists()


def _copy_log(src, dst):
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


def test_log_with_mismatched_joint_count_exits_2(tmp_path, capsys, logdir):
    bad = _copy_log(logdir, tmp_path / "bad")
    with np.load(bad / "samples.npz") as z:
        arrays = dict(z)
    arrays["q"] = np.hstack([arrays["q"], np.zeros((len(arrays["t"]), 1))])
    np.savez(bad / "samples.npz", **arrays)
    err = fails(capsys, "calibrate", bad, "--out", tmp_path / "r.json")
    assert "samples.npz: array 'q' has shape [30, 4], expected [30, 3]" in err


def test_bad_setup_and_missing_log_exit_2(tmp_path, capsys, logdir):
    bad = _copy_log(logdir, tmp_path / "bad")
    text = (bad / "setup.toml").read_text()
    (bad / "setup.toml").write_text(text.replace("image_sigma = ", "image_sigma = -"))
    assert "setup.toml [stereo] image_sigma: must be positive" in fails(
        capsys, "calibrate", bad, "--out", tmp_path / "r.json")
    assert "nolog: not a log directory" in fails(capsys, "calibrate", tmp_path / "nolog")


@pytest.mark.parametrize("option", ["--out", "--history", "--export", "--urdf", "--rrd"])
def test_unwritable_outputs_exit_2_naming_the_option(tmp_path, capsys, logdir, option):
    err = fails(capsys, "calibrate", logdir, option, tmp_path / "no" / "such" / "file")
    assert f"{option} " in err and "does not exist" in err
    err = fails(capsys, "calibrate", logdir, option, tmp_path)
    assert "is a directory" in err


def test_demo_unwritable_recording_exits_2(tmp_path, capsys):
    assert "--rrd" in fails(capsys, "demo", "--rrd", tmp_path / "no" / "x.rrd")


def test_calibrate_records_the_run_and_writes_a_urdf(tmp_path, capsys, logdir):
    """``calibrate --rrd --urdf``: the recording has the estimates with their
    bands, and the URDF parsed back by roboticstoolbox reproduces
    ``Calibrator.corrected_robot().fk`` to 1e-9 at 100 random configurations."""
    pytest.importorskip("roboticstoolbox")
    assert main(["calibrate", str(logdir), "--out", str(tmp_path / "r.json"), "--rrd",
                 str(tmp_path / "cal.rrd"), "--urdf", str(tmp_path / "corrected.urdf")]) == 0
    log = read_log(logdir)
    cal = oc.Calibrator(log.setup)
    rows = 0
    for s in log.samples():
        est = cal.step(s)
        rows += est.stage != "initialising"
    rrd = read_rrd(tmp_path / "cal.rrd")
    for name in (n for n, v in est.identifiable.items() if v):
        g = name.rstrip("0123456789")
        assert rrd[f"/links/{g}/{name}/estimate"]["rows"] == rows
        assert rrd[f"/links/{g}/{name}/band"]["rows"] == rows
    assert rrd["/world/arm"]["rows"] == len(log)
    robot = _parse_urdf(tmp_path / "corrected.urdf")
    _assert_same_fk(robot, cal.corrected_robot())


def _parse_urdf(path):
    import roboticstoolbox as rtb
    from roboticstoolbox.models.URDF.URDFRobot import URDF_file

    links, name, _ = URDF_file(Path(path).resolve())
    return rtb.Robot(links, name=name)


def _assert_same_fk(parsed, model):
    Q = np.random.default_rng(7).uniform(-np.pi, np.pi, (100, model.n))
    assert parsed.n == model.n
    for q in Q:
        np.testing.assert_allclose(parsed.fkine(q, end="rig").A, model.fk(q), rtol=0, atol=1e-9)


@pytest.mark.parametrize("robot", ["paper_arm", "puma560", "panda"])
def test_urdf_round_trip_of_every_builtin_arm(tmp_path, robot):
    pytest.importorskip("roboticstoolbox")
    model = oc.robots.BUILTIN[robot]()
    model = model.with_errors(np.random.default_rng(3).normal(0, 0.02, 4 * model.n))
    write_urdf(tmp_path / "r.urdf", model)
    _assert_same_fk(_parse_urdf(tmp_path / "r.urdf"), model)


def test_every_demo_config_loads_and_noisy_changes_only_the_noise():
    configs = {p.stem: oc.load_config(p) for p in (ROOT / "demos").glob("*.toml")}
    assert {"paper", "puma560", "panda", "noisy"} <= set(configs)
    noisy, paper = configs["noisy"].scenario, configs["paper"].scenario
    assert (noisy.noise_px, noisy.samples) == (2.0, 400)
    import dataclasses
    assert dataclasses.replace(noisy, noise_px=paper.noise_px, samples=paper.samples) == paper
    assert configs["noisy"].filter == configs["paper"].filter


def test_holdout_scores_a_camera_log(tmp_path, capsys):
    """Every 5th of 150 frames held out: the calibrated arm predicts their
    image points to the noise (a point's 2-D distance has RMS sqrt(2)
    sigma; 30 frames x 4 points x 2 cameras = 240 distances put the RMS
    within ~5% of it, plus the estimate's own error), the nominal arm with
    the motion refitted misses by tens of sigmas."""
    log = tmp_path / "log"
    write_simulated_log(oc.Config().scenario, log, samples=150)
    out = tmp_path / "r.json"
    assert main(["calibrate", str(log), "--holdout", "0.2", "--out", str(out)]) == 0
    assert "rms pixels" in capsys.readouterr().out
    v = json.loads(out.read_text())["validation"]
    sigma = read_log(log).setup.rig.image_sigma
    assert v["frames"] == 30
    assert 0.85 < v["rms_pixels_after"] / (np.sqrt(2) * sigma) < 1.25
    assert v["rms_pixels_before"] > 10 * v["rms_pixels_after"]


#: what the command line must not import before it runs a command
HEAVY = ("numba", "llvmlite", "cv2", "rerun", "rosbags", "scipy", "onlinecal.model",
         "onlinecal.estimators", "onlinecal.calibrator", "onlinecal_sim.stream")

#: a driver that runs the command line and writes its exit code and modules
_DRIVER = """
import json, sys
from onlinecal.cli import main
try:
    code = main(sys.argv[2:])
except SystemExit as e:
    code = e.code
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "modules": sorted(sys.modules)}, f)
"""


@pytest.mark.parametrize("argv, code", [
    (["--help"], 0), (["calibrate", "--help"], 0), (["track", "--help"], 0),
    (["simulate", "--help"], 0), (["demo", "--help"], 0), (["bench", "--help"], 0),
    (["calibrate"], 2), (["calibrate", "LOG", "--workers", "0"], 2),
    (["calibrate", "nolog"], 2), (["calibrate", "a", "b"], 2),
    (["calibrate", ".", "--config", "missing.toml"], 2),
    (["track", "nothere", "--setup", "s.toml", "--out", "o"], 2),
    (["track", ".", "--setup", "missing.toml", "--out", "o"], 2),
    (["demo", "--config", "missing.toml"], 2), (["simulate", "--out", "o", "--samples", "x"], 2),
])
def test_help_and_early_errors_import_nothing_heavy(tmp_path, argv, code):
    """In a fresh process: the exit status, and none of numba, OpenCV, Rerun,
    rosbags, scipy or the kernels' modules imported."""
    record = tmp_path / "modules.json"
    r = subprocess.run([sys.executable, "-c", _DRIVER, str(record), *argv], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    ran = json.loads(record.read_text())
    assert ran["code"] == code, r.stderr
    heavy = [m for m in ran["modules"] if m.split(".")[0] in HEAVY or m.startswith(HEAVY)]
    assert not heavy, f"{argv} imported {heavy}"


_LOCATORS_DRIVER = """
import importlib, json, sys
from numba.core import caching
from numba.core.dispatcher import Dispatcher
wrong = {}
for module in sys.argv[2:]:
    for name in [m for m in sys.modules if m.split(".")[0] == "onlinecal"]:
        del sys.modules[name]
    caching.CacheImpl._locator_classes[:] = [
        c for c in caching.CacheImpl._locator_classes
        if not c.__module__.startswith("onlinecal")]
    mod = importlib.import_module(module)
    cache = sys.modules.get("onlinecal.numerics.kernel_cache")
    ours = tuple(cache._LOCATORS) if cache else ()
    for k, v in vars(mod).items():
        if isinstance(v, Dispatcher) and v.__module__ == module and v._cache._enabled:
            if not isinstance(v._cache._impl.locator, ours):
                wrong.setdefault(module, []).append(k)
json.dump(wrong, open(sys.argv[1], "w"))
"""


def test_every_kernel_module_imported_first_gets_the_cache_locators(tmp_path):
    """``import onlinecal`` no longer sets up numba's cache locators (it imports
    no numba): every module that defines cached kernels, imported first in a
    process, must still have them in place before its kernels are decorated
    (each module is imported afresh with numba's own locators restored)."""
    package = Path(oc.__file__).parent
    modules = sorted(
        ".".join(("onlinecal", *p.relative_to(package).with_suffix("").parts))
        for p in package.rglob("*.py")
        if "cache=True" in p.read_text() and p.name != "kernel_cache.py")
    assert len(modules) >= 10
    record = tmp_path / "wrong.json"
    r = subprocess.run([sys.executable, "-c", _LOCATORS_DRIVER, str(record), *modules],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert json.loads(record.read_text()) == {}


@pytest.fixture(scope="module")
def device_setup(tmp_path_factory):
    out = tmp_path_factory.mktemp("device") / "log"
    assert main(["simulate", "--measurement", "pose", "--samples", "10", "--out", str(out)]) == 0
    return out / "setup.toml"


@pytest.mark.parametrize("command, given", [
    ("track", "device"), ("track", "stereo"), ("track", "config"),
    ("calibrate", "device"), ("calibrate", "stereo"), ("simulate", "device"),
    ("simulate", "stereo"), ("demo", "device"), ("demo", "stereo"),
])
def test_a_file_of_the_wrong_kind_exits_2_in_one_line(tmp_path, capsys, logdir, device_setup,
                                                      command, given):
    """A setup where a setup of another kind (or a config) is needed, and a
    setup given as ``--config``: one line naming the file and what it holds."""
    path = {"device": device_setup, "stereo": logdir / "setup.toml",
            "config": ROOT / "demos" / "paper.toml"}[given]
    argv = {"track": ["track", logdir, "--setup", path, "--out", tmp_path / "t"],
            "calibrate": ["calibrate", logdir, "--config", path, "--out", tmp_path / "r.json"],
            "simulate": ["simulate", "--config", path, "--out", tmp_path / "s"],
            "demo": ["demo", "--config", path, "--rrd", tmp_path / "d.rrd"]}[command]
    err = fails(capsys, *argv)
    assert f"{path}: " in err
    assert {"device": "a device setup", "stereo": "a stereo setup",
            "config": "a config"}[given] in err
    assert ("onlinecal track needs pixel cameras" if command == "track"
            else "not a config; --config takes") in err
    assert not any((tmp_path / n).exists() for n in ("t", "r.json", "s", "d.rrd"))


@pytest.mark.parametrize("setup_of, samples_of", [("device", "stereo"), ("stereo", "device")])
def test_a_log_whose_setup_and_samples_differ_in_kind_exits_2(tmp_path, capsys, logdir,
                                                              device_setup, setup_of,
                                                              samples_of):
    """A log folder with one kind's setup.toml and another kind's samples.npz:
    one line naming the missing array, what the setup needs and what the file holds."""
    dirs = {"stereo": logdir, "device": device_setup.parent}
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    (mixed / "setup.toml").write_bytes((dirs[setup_of] / "setup.toml").read_bytes())
    (mixed / "samples.npz").write_bytes((dirs[samples_of] / "samples.npz").read_bytes())
    err = fails(capsys, "calibrate", mixed, "--out", tmp_path / "r.json")
    assert f"{mixed}/samples.npz: missing array" in err
    assert "the setup.toml beside it needs" in err and "the file holds ['t', 'q'," in err
