"""``onlinecal demo`` and the Rerun recording: the recording read
back, the summary table, decimation, the progress bar, the screenshot."""

import dataclasses
import io
import os
import shutil
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rrd import read_rrd
from scipy.stats import chi2

import onlinecal as oc
from onlinecal.model.config import FilterConfig
from onlinecal.viz import recorder as visualisation
from onlinecal.viz.recorder import DEG, group_of
from onlinecal_sim.demo import Progress, run_demo, summary_table

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = 40
SCREENSHOT_TOOL = ROOT.parent / "shared" / "tools" / "rrd_screenshot.py"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    path = tmp_path_factory.mktemp("demo") / "demo.rrd"
    result = run_demo(oc.Config(), rrd=path, samples=SAMPLES)
    return result, read_rrd(path), path


def test_every_identifiable_parameter_has_error_and_band_series(demo):
    r, rrd, _ = demo
    cfg = FilterConfig()
    assert r.calibrator.used == SAMPLES          # the default scenario rejects no frame
    # the filter has a covariance from the step that ends the first fit of
    # the window (started at sample identify_after - 1, spread over the
    # steps after it) on: one row each
    window = cfg.identification_frames("constant_rotation")
    est = r.estimate
    ident = [n for n, v in est.identifiable.items() if v]
    assert len(ident) == 8
    first = rrd[f"/links/{group_of(ident[0])}/{ident[0]}/error"]["samples"][0]
    assert window - 1 < first < 20
    rows = SAMPLES - first
    for name in ident:
        g = group_of(name)
        scale = DEG if g in ("theta", "alpha") else 1.0
        error, band = rrd[f"/links/{g}/{name}/error"], rrd[f"/links/{g}/{name}/band"]
        assert error["rows"] == band["rows"] == rows, name
        assert sorted(error["samples"]) == list(range(first, SAMPLES))
        last = error["values"][error["samples"].index(SAMPLES - 1)]
        assert last[0] == pytest.approx((est.link_errors[name] - r.truth[name]) * scale,
                                        rel=1e-12, abs=1e-15)
        hi, lo = band["values"][band["samples"].index(SAMPLES - 1)]
        assert hi == pytest.approx(2 * est.link_std[name] * scale, rel=1e-12) and lo == -hi
        crlb = rrd[f"/links/{g}/{name}/crlb"]              # from the rank test's frame on
        assert crlb["rows"] == SAMPLES - window + 1
        assert crlb["values"][-1][0] == pytest.approx(2 * r.bound[name] * scale, rel=1e-12)
        assert "sample" in error["columns"] and "time" in error["columns"]
    for name in set(est.identifiable) - set(ident):       # pinned: never plotted
        assert f"/links/{group_of(name)}/{name}/error" not in rrd


def test_recording_holds_motion_consistency_and_the_3d_scene(demo):
    r, rrd, _ = demo
    # from the step that ends the first fit of the window on (the series of
    # the previous test: after identify_after frames and within 20)
    first = rrd["/links/theta/theta2/error"]["samples"][0]
    assert FilterConfig().identification_frames("constant_rotation") - 1 < first < 20
    frames_with_estimate = SAMPLES - first
    for path in ("/motion/omega/estimate", "/motion/omega/truth", "/motion/velocity/estimate",
                 "/motion/velocity/truth"):
        assert rrd[path]["rows"] == frames_with_estimate, path
    omega = np.array(rrd["/motion/omega/estimate"]["values"][-1])
    assert omega == pytest.approx(np.array(r.estimate.motion["omega"]) * DEG, rel=1e-12)
    # NIS from the first update after the initial fit; band = chi-square 95% at 16 dof
    assert rrd["/nis/nis"]["rows"] == rrd["/nis/band"]["rows"] == frames_with_estimate - 1
    assert rrd["/nis/band"]["values"][0] == pytest.approx(chi2.ppf([0.025, 0.975], 16),
                                                          rel=1e-12)
    assert rrd["/links/theta/stage"]["rows"] == 1          # initialising -> full
    for path in ("/world/arm", "/world/arm/joints", "/world/rig", "/world/rig/measured"):
        assert rrd[path]["rows"] == SAMPLES, path
    for path in ("/world/object/predicted", "/world/object/predicted/edges"):
        assert rrd[path]["rows"] == frames_with_estimate, path
    assert rrd["/world/object/trajectory"]["rows"] >= 1
    for side in ("left", "right"):
        assert any(c.startswith("Pinhole:") for c in rrd[f"/world/rig/{side}"]["columns"])
    assert "Transform3D:translation" in rrd["/world/rig"]["columns"]


def test_an_estimated_mount_is_plotted_beside_the_links(tmp_path):
    """With the hand-eye unknown (demos/handeye.toml) its six errors get the
    same series as a link parameter, in two plot groups of their own."""
    from onlinecal_sim import demo_config
    r = run_demo(demo_config("handeye"), rrd=tmp_path / "he.rrd", samples=SAMPLES)
    rrd = read_rrd(tmp_path / "he.rrd")
    est = r.estimate
    for name in oc.model.kinematics.MOUNT_PARAMETERS:
        assert est.identifiable[name]
        g = group_of(name)
        assert g == ("mount_rotation" if name.startswith("mount_r") else "mount_translation")
        for kind in ("error", "band", "crlb"):
            assert rrd[f"/links/{g}/{name}/{kind}"]["rows"] > 0, (name, kind)
    # degrees for the rotation, as theta/alpha
    last = rrd["/links/mount_rotation/mount_rx/error"]["values"][-1][0]
    assert last == pytest.approx((est.link_errors["mount_rx"] - r.truth["mount_rx"]) * DEG)


def test_a_changing_arm_is_plotted_against_its_moving_truth(tmp_path):
    """demos/drift.toml shortened: a 0.5 deg knock on theta2 at 80 s of 110.
    Each link plot holds the estimate from the truth at the start and the
    truth's own change (the knock, exactly, from its frame on); the change
    test's declaration is marked on the theta plot and the NIS within 10
    frames of the knock (the detection delay the change test is built for)."""
    from onlinecal_sim import demo_config
    cfg = demo_config("drift")
    knock = (80.0, "theta2", np.radians(0.5))
    cfg = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, knocks=(knock,),
                                                                  drift_warmup={}))
    r = run_demo(cfg, rrd=tmp_path / "k.rrd", samples=110)
    rrd = read_rrd(tmp_path / "k.rrd")
    truth = rrd["/links/theta/theta2/truth"]
    moved = dict(zip(truth["samples"], (v[0] for v in truth["values"])))
    assert all(v == 0.0 for k, v in moved.items() if k < 80)
    assert all(v == pytest.approx(0.5, rel=1e-12) for k, v in moved.items() if k >= 80)
    est = r.estimate                              # r.truth: the truth at the end
    start = r.truth["theta2"] - knock[2]
    last = rrd["/links/theta/theta2/error"]["values"][-1][0]
    assert last == pytest.approx((est.link_errors["theta2"] - start) * DEG, rel=1e-12)
    assert [c["parameters"] for c in r.calibrator.changes] == [["theta2"]]
    for path in ("/links/theta/change", "/nis/change"):
        assert 80 <= rrd[path]["samples"][0] <= 90, path


def test_decimation_records_every_kth_frame(tmp_path):
    every = 3
    run_demo(oc.Config(), rrd=tmp_path / "d.rrd", samples=25, every=every)
    rrd = read_rrd(tmp_path / "d.rrd")
    first = FilterConfig().identification_frames("constant_rotation") - 1
    samples = sorted(rrd["/links/theta/theta2/error"]["samples"])
    # every k-th frame from the one that ends the first fit (spread over
    # the steps after sample identify_after - 1, within 20) on
    assert first < samples[0] < 20 + every
    assert samples == [k for k in range(samples[0], 25) if k % every == 0]
    assert sorted(rrd["/world/arm"]["samples"]) == list(range(0, 25, every))


def test_summary_table_lists_every_parameter(demo):
    r, _, _ = demo
    lines = summary_table(r).splitlines()
    assert lines[0].split()[:3] == ["parameter", "unit", "initial"]
    rows = {line.split()[0]: line for line in lines[2:]}
    assert list(rows) == list(r.world.setup.robot.parameter_names)
    for name, line in rows.items():
        pinned = not r.estimate.identifiable[name]
        assert line.endswith("no (pinned: gauge)") == pinned
        assert line.split()[1] == ("deg" if group_of(name) in ("theta", "alpha") else "length")
        if not pinned:
            initial = float(line.split()[2])
            scale = DEG if group_of(name) in ("theta", "alpha") else 1.0
            assert initial == pytest.approx(-r.truth[name] * scale, rel=1e-3)
            # 4.4 sigma: two-sided 1e-5 per parameter
            assert abs(r.estimate.link_errors[name] - r.truth[name]) < 4.4 * r.estimate.link_std[
                name]


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_only_on_a_terminal():
    pipe, tty = io.StringIO(), _Tty()
    est = oc.Estimate(t=0.0, stage="full", link_errors={}, link_std={}, identifiable={},
                      motion={})
    for k in range(1, 11):
        Progress(10, pipe)(k, est)
        Progress(10, tty)(k, est)
    assert pipe.getvalue() == ""
    assert "10/10 frames" in tty.getvalue() and tty.getvalue().endswith("\n")


def test_demo_command_prints_the_table_and_writes_the_recording(tmp_path):
    r = subprocess.run([sys.executable, "-m", "onlinecal.cli", "demo", "--samples", "20",
                        "--rrd", "out.rrd"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "parameter  unit" in r.stdout and "theta2     deg" in r.stdout
    assert "wrote out.rrd" in r.stdout and (tmp_path / "out.rrd").stat().st_size > 0
    assert r.stderr == ""               # no progress bar: stderr is not a terminal


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="needs Debian's chromium (apt-get install -y "
                    "chromium) to render the recording in the Rerun web viewer")
@pytest.mark.skipif(not SCREENSHOT_TOOL.exists(),
                    reason=f"needs the screenshot tool {SCREENSHOT_TOOL}")
def test_recording_renders_in_the_web_viewer(demo, tmp_path):
    """End to end: the web viewer draws the curves (the palette's orange and
    green error lines), not a blank page. The viewer streams the recording
    in and draws it progressively: on a machine busy with other tests a
    shot after 15 s can catch it half drawn, so a page still short of the
    curves is shot again after 45 s, and after 90 s (at a load average of
    18 on 2 cores the 45 s shot once held 109 and 8 of the 200 pixels)."""
    import cv2

    _, _, path = demo
    png = tmp_path / "shot.png"
    rerun_dir = str(Path(sys.executable).parent)
    colours = ((255, 127, 14), (44, 160, 44))                 # theta2/a1..., theta3/a2...
    for wait in (15, 45, 90):
        r = subprocess.run([sys.executable, str(SCREENSHOT_TOOL), str(path), str(png),
                            "--wait", str(wait), "--size", "1280,800"], capture_output=True,
                           text=True, timeout=240, env={
                               **os.environ,
                               "PATH": rerun_dir + os.pathsep + os.environ.get("PATH",
                                                                               "/usr/bin:/bin")})
        assert r.returncode == 0, r.stderr
        img = cv2.imread(str(png))[..., ::-1].astype(int)        # RGB
        drawn = {c: int((np.abs(img - np.array(c)).sum(axis=-1) < 60).sum()) for c in colours}
        if min(drawn.values()) > 200:
            break
    assert img.shape[1] == 1280         # the height is the window's less its frame
    background = np.median(img.reshape(-1, 3), axis=0)
    assert np.mean(np.abs(img - background).sum(axis=-1) > 60) > 0.02
    assert min(drawn.values()) > 200, drawn


FAKE_VIEWER = """#!{python}
import os, socket, sys, time
args = sys.argv[1:]
open({log!r}, "w").write(" ".join(args) + "\\n" + str(os.getpid()))
if {fail}:
    sys.exit(1)
s = socket.socket()
s.bind((args[args.index("--bind") + 1], int(args[args.index("--port") + 1])))
s.listen()
time.sleep(30)
"""


@pytest.mark.parametrize("fail", [False, True])
def test_spawned_viewer_listens_on_loopback_only(tmp_path, monkeypatch, fail):
    """``--spawn`` starts ``rerun --bind 127.0.0.1`` (``rr.spawn`` would bind
    0.0.0.0) and fails with a clear error when the viewer cannot start."""
    fake = tmp_path / "rerun"
    log = tmp_path / "args"
    fake.write_text(FAKE_VIEWER.format(python=sys.executable, log=str(log), fail=fail))
    fake.chmod(0o755)
    monkeypatch.setattr(visualisation.shutil, "which", lambda *a, **k: str(fake))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    if fail:
        with pytest.raises(oc.OnlinecalError, match="viewer exited at start"):
            visualisation.spawn_viewer(port, timeout=20)
        return
    try:
        url = visualisation.spawn_viewer(port, timeout=20)
        assert url == f"rerun+http://127.0.0.1:{port}/proxy"
        assert f"--bind 127.0.0.1 --port {port}" in log.read_text()
    finally:
        os.kill(int(log.read_text().split()[-1]), signal.SIGTERM)
