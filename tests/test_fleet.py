"""``onlinecal calibrate LOG [LOG ...] --out-dir DIR``: each log's result.json
byte for byte the single command's, on local worker processes and on a
local Ray cluster, without compiling a kernel in a worker; fleet.json as
specified; a bad log reported while the others complete (exit 1); the
argument errors (exit 2); ``--compare`` naming exactly the parameter that
changed between two simulated shifts of one arm. A study's runs on the
same executors give the serial numbers."""

import json
from pathlib import Path

import numpy as np
import pytest

import onlinecal as oc
from onlinecal.cli import main
from onlinecal_sim import build_world, demo_config
from onlinecal_sim.cli import write_simulated_log
from onlinecal_sim.study import SERIAL, Executor, online_runs

PACKAGE = Path(oc.__file__).parent


@pytest.fixture(scope="module")
def arms(tmp_path_factory):
    """Four simulated arms (60 frames, seeds 1-4) and each one's result.json
    calibrated alone (the single command, in this process)."""
    root = tmp_path_factory.mktemp("arms")
    scenario = oc.Config().scenario
    logs, alone = [], {}
    for seed in range(1, 5):
        log = root / "logs" / f"arm{seed}"
        write_simulated_log(scenario, log, samples=60, seed=seed)
        assert main(["calibrate", str(log), "--out", str(root / f"arm{seed}.json")]) == 0
        logs.append(log)
        alone[log.name] = (root / f"arm{seed}.json").read_bytes()
    return logs, alone


@pytest.fixture(scope="module")
def ray_cluster():
    """A local Ray cluster of two worker CPUs for this module's Ray tests."""
    ray = pytest.importorskip("ray", reason="ray is not installed (the 'ray' extra)")
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning")
    yield ray
    ray.shutdown()


@pytest.fixture
def bad_log(tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "setup.toml").write_text("[robot\n")
    return bad


def _kernel_cache_files() -> dict:
    """Every file of numba's cache under the package, with its modification time."""
    return {p: p.stat().st_mtime_ns for p in PACKAGE.rglob("__pycache__/*.nb*")}


def _check_fleet(out: Path, alone: dict, bad: Path | None = None) -> dict:
    """fleet.json exactly as specified, and each good log's result the same
    bytes as alone."""
    report = json.loads((out / "fleet.json").read_text())
    assert set(report) == {"logs", "moved"} and report["moved"] == {}
    for name, data in alone.items():
        assert report["logs"][name] == {"ok": True, "error": None,
                                        "result": f"{name}/result.json"}
        assert (out / name / "result.json").read_bytes() == data, name
    assert set(report["logs"]) == set(alone) | ({bad.name} if bad else set())
    return report


def _check_bad(report: dict, bad: Path, capsys) -> None:
    """The bad log's entry: not ok, the single command's error, no result."""
    assert main(["calibrate", str(bad), "--out", str(bad.parent / "r.json")]) == 2
    alone_error = capsys.readouterr().err.strip().removeprefix("onlinecal calibrate: error: ")
    assert alone_error.startswith(f"{bad}/setup.toml: not valid TOML")
    assert report["logs"][bad.name] == {"ok": False, "error": alone_error, "result": None}


def test_two_local_workers_give_the_results_of_each_log_alone(tmp_path, arms, capsys):
    """Four logs on two spawned workers: identical bytes, and the workers load
    the kernels from the cache (no cache file is written or rewritten)."""
    logs, alone = arms
    before = _kernel_cache_files()
    assert main(["calibrate", *map(str, logs), "--out-dir", str(tmp_path / "out"),
                 "--workers", "2"]) == 0
    assert _kernel_cache_files() == before
    _check_fleet(tmp_path / "out", alone)
    out = capsys.readouterr().out
    assert "calibrated 4 of 4 logs" in out
    assert all(f"\n{name} " in out for name in alone)


def test_a_bad_log_among_good_ones_exits_1_with_its_error(tmp_path, arms, bad_log, capsys):
    logs, alone = arms
    assert main(["calibrate", str(logs[0]), str(bad_log), str(logs[1]), "--out-dir",
                 str(tmp_path / "out"), "--workers", "1"]) == 1
    captured = capsys.readouterr()
    assert "calibrated 2 of 3 logs" in captured.out and "1 failed" in captured.out
    assert f"bad: error: {bad_log}/setup.toml: not valid TOML" in captured.err
    first_two = {n: alone[n] for n in (logs[0].name, logs[1].name)}
    report = _check_fleet(tmp_path / "out", first_two, bad_log)
    assert not (tmp_path / "out" / "bad").exists()
    _check_bad(report, bad_log, capsys)


def test_a_local_ray_cluster_of_two_workers_gives_the_same(tmp_path, arms, bad_log, capsys,
                                                           ray_cluster):
    """The four logs and a bad one as Ray tasks on ``ray.init(num_cpus=2)``
    (``--ray`` uses the cluster this process joined)."""
    logs, alone = arms
    before = _kernel_cache_files()
    code = main(["calibrate", *map(str, logs), str(bad_log), "--out-dir",
                 str(tmp_path / "out"), "--ray"])
    assert _kernel_cache_files() == before
    assert ray_cluster.is_initialized()
    assert code == 1
    capsys.readouterr()
    _check_bad(_check_fleet(tmp_path / "out", alone, bad_log), bad_log, capsys)


def _shift(root: Path, name: str, seed: int, a2: float | None) -> Path:
    """One shift's log of the same arm (``arm``): the default link errors,
    ``a2`` changed when given; its own seed (schedule and noise)."""
    cfg = root / f"{name}.toml"
    cfg.write_text(f"[scenario]\nseed = {seed}\n"
                   + (f"[scenario.link_errors.values]\na2 = {a2}\n" if a2 is not None else ""))
    log = root / name / "arm"
    assert main(["simulate", "--config", str(cfg), "--out", str(log), "--samples", "80"]) == 0
    return log


def test_compare_names_exactly_the_parameter_that_changed(tmp_path, capsys):
    """Two shifts of the paper arm, 80 frames each, a2's true error 5 -> 6
    (about 50 combined 1-sigmas): ``moved`` is exactly ["a2"]. Each of the
    other 7 identifiable parameters moves by more than 3 combined sigmas with
    probability 0.27% when the 1-sigmas are honest (about 2% for any of
    them); the seeds are fixed."""
    first = _shift(tmp_path, "monday", 11, None)
    second = _shift(tmp_path, "tuesday", 12, 6.0)
    assert main(["calibrate", str(first), "--out-dir", str(tmp_path / "mon")]) == 0
    capsys.readouterr()
    assert main(["calibrate", str(second), "--out-dir", str(tmp_path / "tue"), "--compare",
                 str(tmp_path / "mon")]) == 0
    report = json.loads((tmp_path / "tue" / "fleet.json").read_text())
    assert report["moved"] == {"arm": ["a2"]}
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("arm "))
    assert "moved: a2 +" in row
    old, new = (json.loads((tmp_path / d / "arm" / "result.json").read_text())["parameters"]
                for d in ("mon", "tue"))
    assert 0.9 < new["a2"]["error"] - old["a2"]["error"] < 1.1


@pytest.mark.parametrize("count, extra, message", [
    (2, [], "2 logs: several logs need --out-dir DIR"),
    (1, ["--workers", "2"], "--workers: calibrates many logs, needs --out-dir DIR"),
    (1, ["--ray"], "--ray: calibrates many logs, needs --out-dir DIR"),
    (2, ["--out-dir", "D", "--out", "r.json"], "--out r.json: with --out-dir each log's result"),
    (2, ["--out-dir", "D", "--history", "sub/h.csv"], "--history sub/h.csv: with --out-dir, a "
                                                      "file name"),
    (2, ["--out-dir", "D", "--compare", "nothere"], "--compare nothere: no fleet.json"),
    (2, ["--out-dir", "D", "--config", "missing.toml"], "missing.toml: file not found"),
])
def test_bad_arguments_exit_2_in_one_line(tmp_path, arms, capsys, monkeypatch, count, extra,
                                          message):
    monkeypatch.chdir(tmp_path)
    logs, _ = arms
    assert main(["calibrate", *map(str, logs[:count]), *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "D").exists()


@pytest.mark.parametrize("address, message", [
    ("127.0.0.1:1", "--ray 127.0.0.1:1: no Ray cluster answers there"),
    ("nonsense", "--ray nonsense: expected HOST:PORT, ray://HOST:PORT or auto"),
])
def test_a_ray_address_where_no_cluster_answers_exits_2(tmp_path, arms, capsys, address,
                                                        message):
    pytest.importorskip("ray", reason="ray is not installed (the 'ray' extra)")
    logs, _ = arms
    assert main(["calibrate", *map(str, logs[:2]), "--out-dir", str(tmp_path / "D"), "--ray",
                 address]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "D").exists()


def test_two_logs_of_one_name_exit_2(tmp_path, arms, capsys):
    logs, _ = arms
    other = tmp_path / logs[0].name
    other.mkdir()
    assert main(["calibrate", str(logs[0]), str(other), "--out-dir", str(tmp_path / "D")]) == 2
    assert f"logs named ['{logs[0].name}'] more than once" in capsys.readouterr().err


def _same_runs(a, b) -> None:
    """Two lists of study runs with identical numbers."""
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.names == y.names and x.nis == y.nis and x.nis_dof == y.nis_dof
        for k in x.estimates:
            assert np.array_equal(x.estimates[k], y.estimates[k])
            assert np.array_equal(x.cov[k], y.cov[k])


@pytest.fixture(scope="module")
def study():
    """Three runs of the paper scenario (40 frames, noise seeds 5-7) in this
    process, and how to run them elsewhere."""
    cfg = demo_config("paper")
    world = build_world(cfg.scenario)

    def runs(executor):
        return online_runs(world, cfg, 40, (30, 40), range(5, 8), executor=executor)
    serial = runs(SERIAL)
    assert not np.array_equal(serial[0].estimates[40], serial[1].estimates[40])
    return serial, runs


def test_a_study_gives_the_serial_numbers_on_two_workers(study):
    """Every estimate, covariance and NIS identical, in seed order."""
    serial, runs = study
    _same_runs(serial, runs(Executor(2)))


def test_a_study_gives_the_serial_numbers_on_ray(study, ray_cluster):
    serial, runs = study
    _same_runs(serial, runs(Executor(None, "")))
