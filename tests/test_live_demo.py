"""``onlinecal demo`` live: frames sent at ``--rate`` (checked on the
wall-clock stamps a sink records as each frame's rows arrive), the
recording's ``time`` timeline in the scenario's seconds, and ``--connect``
streaming into a Rerun gRPC server already running on 127.0.0.1."""

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader
from rrd import read_rrd

import onlinecal as oc
from onlinecal.viz import recorder as visualisation
from onlinecal_sim import demo
from onlinecal_sim.pacing import Pacer, frame_rate

RATE = 20.0
SAMPLES = 30


class StampingStream:
    """A recording stream that records the wall-clock time
    (``time.monotonic``) at which each of the arm's rows (or batches of
    them) is sent."""

    def __init__(self, stream: rr.RecordingStream):
        self._stream, self.stamps = stream, []

    def _stamp(self, path):
        if path == "world/arm":
            self.stamps.append(time.monotonic())

    def send_columns(self, path, **kw):
        self._stamp(path)
        self._stream.send_columns(path, **kw)

    def log(self, path, *args, static=False, **kw):
        if not static:          # the style, logged once at the start, is no frame
            self._stamp(path)
        self._stream.log(path, *args, static=static, **kw)

    def __getattr__(self, name):
        return getattr(self._stream, name)


@pytest.fixture(scope="module")
def paced(tmp_path_factory):
    """The demo written to a file at ``--rate 20``, through a stamping sink."""
    path = tmp_path_factory.mktemp("paced") / "paced.rrd"
    sinks = []

    def stamped(*args, **kw):
        sinks.append(StampingStream(visualisation.open_recording(*args, **kw)))
        return sinks[0]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(demo, "open_recording", stamped)
        demo.run_demo(oc.Config(), rrd=path, samples=SAMPLES, rate=RATE)
    return sinks[0].stamps, path


def test_frames_are_sent_at_the_rate(paced):
    """Every frame's rows leave on their own (the arm is drawn every frame of
    the default scenario), 1/20 s apart: the median gap within 20% of it.
    Single gaps are the machine's: a frame whose work (about 4 ms of CPU)
    does not get a core before its slot leaves late, and its stamp may be
    taken late after it left; on the 2 shared cores this runs on (load
    average 9-12) single gaps of 35-117 ms were seen beside medians of
    50-52 ms. Unpaced, the gaps are the frame's work, a few ms, and in
    columns of 25 frames most are 0."""
    stamps, _ = paced
    assert len(stamps) == SAMPLES
    gaps = np.diff(stamps)
    assert abs(np.median(gaps) * RATE - 1) < 0.2, gaps
    assert np.min(gaps) * RATE > 0.5, gaps      # no burst of frames sent together


def test_the_time_line_is_in_the_scenarios_seconds(paced):
    """Frame k sits at k x sample_interval on ``time`` (and at k on
    ``sample``); the viewer's time panel shows ``time``."""
    _, path = paced
    interval = oc.Config().scenario.sample_interval
    rows = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        if chunk.entity_path == "/world/arm" and not chunk.is_static:
            batch = chunk.to_record_batch()
            for k, t in zip(batch.column("sample").to_pylist(),
                            batch.column("time").to_pylist()):
                rows[k] = t
    assert sorted(rows) == list(range(SAMPLES))
    for k, t in rows.items():
        seconds = t.total_seconds() if hasattr(t, "total_seconds") else t.value * 1e-9
        assert seconds == pytest.approx(k * interval, abs=1e-9), k
    assert visualisation.blueprint().time_panel.timeline == "time"


def test_the_default_rate_is_real_time_to_a_viewer_and_unpaced_to_a_file():
    assert frame_rate(None, live=True, sample_interval=0.25) == 4.0
    assert frame_rate(None, live=False, sample_interval=0.25) == 0.0
    assert frame_rate(0.0, live=True, sample_interval=0.25) == 0.0
    assert frame_rate(20.0, live=False, sample_interval=0.25) == 20.0
    slept = []
    unpaced = Pacer(0.0, clock=lambda: 0.0, sleep=slept.append)
    for _ in range(3):
        unpaced.wait()
    assert unpaced.period == 0.0 and slept == []


def test_a_late_frame_restarts_the_schedule_without_a_burst():
    """Slots 0, 0.05, 0.10; the fourth call comes at 0.30 (late): it returns
    at once and the next slot is 0.35."""
    now, slept = [0.0], []

    def sleep(dt):
        slept.append(round(dt, 12))
        now[0] += dt

    pacer = Pacer(RATE, clock=lambda: now[0], sleep=sleep)
    for arrive in (0.0, 0.01, 0.02, 0.30, 0.31):
        now[0] = max(now[0], arrive)
        pacer.wait()
    assert slept == [0.04, 0.05, 0.04]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # the server's, read while open
def test_connect_streams_into_a_running_viewer(tmp_path):
    """A headless Rerun gRPC server on 127.0.0.1 (the ``rerun`` CLI saving
    what it receives; ``timeout`` ends it whatever happens to the test)
    receives the whole run from ``demo --connect``."""
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent))
    port, saved = _free_port(), tmp_path / "received.rrd"
    server = subprocess.Popen(["timeout", "120", exe, "--save", str(saved), "--bind",
                               "127.0.0.1", "--port", str(port)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, env={**os.environ,
                                                              "RERUN_APP_ONLY": "true"})
    try:
        deadline = time.monotonic() + 30
        while not visualisation._listening(port):
            assert server.poll() is None and time.monotonic() < deadline, "server did not start"
            time.sleep(0.1)
        r = subprocess.run([sys.executable, "-m", "onlinecal.cli", "demo", "--samples", "15",
                            "--rate", "0", "--connect", f"127.0.0.1:{port}"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert "streamed to the viewer" in r.stdout and not list(tmp_path.glob("*demo.rrd"))
        deadline = time.monotonic() + 20
        while read_rrd(saved)["/world/arm"]["rows"] < 15:
            assert time.monotonic() < deadline, "the server did not receive every frame"
            time.sleep(0.2)
        rrd = read_rrd(saved)
        assert sorted(rrd["/world/arm"]["samples"]) == list(range(15))
        assert rrd["/links/theta/theta2/error"]["rows"] > 0
    finally:
        server.terminate()
        server.wait(timeout=30)


def test_connect_to_nothing_is_a_one_line_error(tmp_path):
    port = _free_port()
    r = subprocess.run([sys.executable, "-m", "onlinecal.cli", "demo", "--samples", "5",
                        "--connect", str(port)], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip() == (f"onlinecal demo: error: --connect {port}: no Rerun viewer "
                                f"listens on 127.0.0.1:{port} (start one with `rerun`, or use "
                                "--spawn)")
    for bad in ("ftp://x:1/proxy", "host:port"):
        with pytest.raises(oc.OnlinecalError, match="expected PORT, HOST:PORT"):
            visualisation.viewer_url(bad)
