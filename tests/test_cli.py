"""The command line's user errors (exit 2, one line naming file and key, no
traceback), the [filter] variances, ``calibrate --rrd`` and ``--urdf``."""

import json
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
