"""Config validation, setup.toml and log files, and the command line."""

import json
from pathlib import Path

import numpy as np
import pytest
from clirun import run_cli, simulate_and_calibrate

import onlinecal as oc
from onlinecal.io.logs import dumps_toml, read_log, write_log
from onlinecal.model.config import Scenario, config_from_dict
from onlinecal_sim.cli import write_simulated_log

ROOT = Path(__file__).resolve().parents[1]


def test_demo_config_documents_the_defaults():
    assert oc.load_config(ROOT / "demos" / "paper.toml") == oc.Config()


@pytest.mark.parametrize("data, key", [
    ({"scenario": {"sampels": 10}}, "sampels"),
    ({"scenerio": {}}, "scenerio"),
    ({"scenario": {"stereo": {"noise_px": -0.5}}},
     r"\[scenario.stereo\] noise_px: must be positive"),
    ({"scenario": {"stereo": {"noise_px": float("nan")}}}, "noise_px: must be finite"),
    ({"scenario": {"stereo": {"focal_length": "one"}}}, "focal_length: expected a number"),
    ({"scenario": {"samples": 1.5}}, "samples: expected an integer"),
    ({"scenario": {"samples": True}}, "samples: expected an integer"),
    ({"scenario": {"motion": {"model": "wobble"}}}, "model: 'wobble' is not one of"),
    ({"scenario": {"motion": {"rotation_axis": [0, 0]}}}, "rotation_axis: expected shape 3"),
    ({"scenario": {"motion": {"rotation_axis": [0, 0, 0]}}}, "rotation_axis: must not be the zero"),
    ({"scenario": {"robot": {"model": "custom", "alpha": [0, 1], "a": [1]}}}, "a: has 1 entries"),
    ({"scenario": {"robot": {"model": "custom", "alpha": [0, 1], "a": [1, 2], "dd": [1]}}}, "dd"),
    ({"scenario": {"schedule": {"depth_min": 200.0}}}, "depth_max: must be >= depth_min"),
    ({"scenario": {"link_errors": {"length": -1.0}}}, "length: must not be negative"),
    ({"scenario": "x"}, r"\[scenario\]: expected a table"),
])
def test_bad_config_names_the_key(data, key):
    with pytest.raises(oc.ConfigError, match=key):
        config_from_dict(data, "my.toml")
    with pytest.raises(oc.ConfigError, match="my.toml"):
        config_from_dict(data, "my.toml")


def test_config_file_errors(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario\nsamples = 3")
    with pytest.raises(oc.ConfigError, match="bad.toml: not valid TOML"):
        oc.load_config(bad)
    with pytest.raises(oc.ConfigError, match="missing.toml: file not found"):
        oc.load_config(tmp_path / "missing.toml")
    good = tmp_path / "good.toml"
    good.write_text("[scenario.stereo]\nnoise_px = 0.25\n[scenario.link_errors.values]\n"
                    "theta2 = 0.01\n")
    s = oc.load_config(good).scenario
    assert s.image_sigma == 0.25 / 512 and s.error_values == {"theta2": 0.01}


def test_unknown_link_error_name_is_a_config_error():
    import dataclasses

    from onlinecal_sim import build_world
    with pytest.raises(oc.ConfigError, match="theta9: unknown parameter"):
        build_world(dataclasses.replace(Scenario(), error_values={"theta9": 0.1}))


@pytest.fixture(scope="module")
def small_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("small")
    write_simulated_log(Scenario(samples=12), out)
    return out


def test_log_round_trip_is_bit_identical(small_log, tmp_path):
    log = read_log(small_log)
    write_log(tmp_path, log.setup, log.t, log.q, log.uv_left, log.uv_right)
    again = read_log(tmp_path)
    for k in ("t", "q", "uv_left", "uv_right"):
        assert np.array_equal(getattr(log, k), getattr(again, k))
    assert dumps_toml(again.setup.to_dict()) == dumps_toml(log.setup.to_dict())
    frames = list(again.samples())
    assert len(frames) == 12 and isinstance(frames[0], oc.Sample)
    r = log.setup.robot
    assert np.array_equal(again.setup.robot.fk(log.q), r.fk(log.q))


def _edit_setup(logdir, old, new):
    p = Path(logdir) / "setup.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("old, new, message", [
    ("focal_length = 1.0", "focal_length = 1.0\nfocal = 2.0", r"\[stereo\] focal: unknown key"),
    ("a = [300.0, 300.0, 300.0]", "a = [300.0, 300.0]", r"robot.a: has 2 entries"),
    ("image_sigma = 0.0009765625", "image_sigma = -1.0", r"image_sigma: must be positive"),
    ("[robot.mount]\n", "[robot.mount]\n#", r"\[robot.mount\] translation: is required"),
    ("quaternion = [0.5, 0.5, 0.5, 0.5]", "quaternion = [1.0, 0.5, 0.5, 0.5]", "unit quaternion"),
])
def test_bad_setup_names_file_and_key(small_log, tmp_path, old, new, message):
    import shutil
    d = tmp_path / "log"
    shutil.copytree(small_log, d)
    _edit_setup(d, old, new)
    with pytest.raises(oc.SetupError, match=message) as info:
        read_log(d)
    assert "setup.toml" in str(info.value)


def test_log_with_wrong_joint_count_or_truncated_npz(small_log, tmp_path):
    log = read_log(small_log)
    write_log(tmp_path / "a", log.setup, log.t, log.q[:, :2], log.uv_left, log.uv_right)
    with pytest.raises(oc.LogError, match=r"samples.npz: array 'q' has shape \[12, 2\]"):
        read_log(tmp_path / "a")
    write_log(tmp_path / "b", log.setup, log.t, log.q, log.uv_left, log.uv_right)
    npz = tmp_path / "b" / "samples.npz"
    npz.write_bytes(npz.read_bytes()[:300])
    with pytest.raises(oc.LogError, match="samples.npz: unreadable or truncated"):
        read_log(tmp_path / "b")


def test_cli_simulate_writes_a_readable_log(tmp_path):
    r = run_cli("simulate", "--config", str(ROOT / "demos" / "paper.toml"), "--out", "log",
                "--samples", "20", "--seed", "5", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "wrote log/: 20 samples" in r.stdout
    log = read_log(tmp_path / "log")
    assert len(log) == 20 and (tmp_path / "log" / "truth.toml").exists()


@pytest.mark.parametrize("setup_file, message", [
    (None, "missing.toml: file not found"),
    ("[scenario]\nsampels = 3\n", "cfg.toml [scenario] sampels: unknown key"),
    ("[scenario.stereo]\nnoise_px = -1.0\n", "cfg.toml [scenario.stereo] noise_px: must be"),
    ("[scenario\n", "cfg.toml: not valid TOML"),
])
def test_cli_user_errors_exit_2_without_traceback(tmp_path, setup_file, message):
    cfg = "missing.toml"
    if setup_file is not None:
        (tmp_path / "cfg.toml").write_text(setup_file)
        cfg = "cfg.toml"
    r = run_cli("simulate", "--config", cfg, "--out", "log", cwd=tmp_path)
    assert r.returncode == 2
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_calibrate_end_to_end(tmp_path):
    """simulate -> calibrate -> result.json agrees with truth.toml."""
    result, truth = simulate_and_calibrate(tmp_path, 60, "--history", "h.csv", "--export",
                                           "corrected.toml")
    params = result["parameters"]
    for name, p in params.items():
        if p["identifiable"]:
            # 4.4 sigma: two-sided 1e-5 per parameter
            assert abs(p["error"] - truth["link_errors"][name]) < 4.4 * p["std"], name
            assert 0.9 < p["std"] / p["crlb"] < 1.1
    assert result["samples"] == {"used": 60, "rejected": 0, "reasons": {}, "points_rejected": 0}
    assert result["estimator"] == "full" and result["consistency"]["nis_dof"] == 16
    rows = (tmp_path / "h.csv").read_text().splitlines()
    assert len(rows) == 61 and rows[0].startswith("sample,t,accepted,reason,stage")
    import tomllib
    table = tomllib.loads((tmp_path / "corrected.toml").read_text())["robot"]
    setup = read_log(tmp_path / "log").setup
    assert table["a"][1] == pytest.approx(setup.robot.a[1] + params["a1"]["error"], abs=1e-12)
    r = run_cli("calibrate", "log", "--batch", "--out", "batch.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    batch = json.loads((tmp_path / "batch.json").read_text())
    assert batch["estimator"] == "batch"
    for name, p in batch["parameters"].items():
        if p["identifiable"]:
            assert abs(p["error"] - params[name]["error"]) < 0.5 * p["crlb"], name


def test_cli_calibrate_bad_log_exits_2(tmp_path):
    r = run_cli("calibrate", "nolog", cwd=tmp_path)
    assert r.returncode == 2 and "nolog: not a log directory" in r.stderr
    assert "Traceback" not in r.stderr
