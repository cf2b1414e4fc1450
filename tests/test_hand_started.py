"""Stations started by hand, watched and recorded: ``teleop-monitor``, ``teleop-record`` (and then
``report`` on its file), the stations' liveliness tokens, status queryables and sample encodings, and the
warning of a station whose scenario asks for a link impairment that nothing applies."""

from __future__ import annotations

import signal
import time
import uuid

import pytest
import zenoh

from common.messages import STREAM_TYPES, Status, key, wire_encoding
from common.wire import WireDecoder
from runtime.transport import free_loopback_port, peer_config
from scenarios.cli import main
from scenarios.recording.reader import read_recording
from tests.conftest import SCENARIOS
from tests.foxglove import foxglove_check
from tests.stations import Processes

pytestmark = pytest.mark.realtime

DELAYED = SCENARIOS / "delay_20ms.toml"
WARNING = "asks for impairment (master_to_slave, slave_to_master), which is NOT applied"


def _wait_for_line(proc, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if text in line:
            return
        assert line or proc.poll() is None, f"exited before printing {text!r}"
    raise AssertionError(f"no {text!r} within {timeout_s} s")


def test_stations_started_by_hand_are_watched_recorded_and_reported_on(tmp_path) -> None:
    pair = f"hand-{uuid.uuid4().hex[:6]}"
    slave_port, master_port = free_loopback_port(), free_loopback_port()
    both = ["-e", f"tcp/127.0.0.1:{slave_port}", "-e", f"tcp/127.0.0.1:{master_port}"]
    out = tmp_path / "hand.mcap"
    processes = Processes()
    try:
        recorder = processes.start("recorder", "scenarios.recording.recorder", "--pair", pair, "--config",
                                   str(DELAYED), "--out", str(out), *both)
        _wait_for_line(recorder, "ready", 30)
        processes.start("slave", "slave_station.station", "--config", str(DELAYED), "--pair", pair,
                        "--no-sched-fifo", "-l", f"tcp/127.0.0.1:{slave_port}")
        processes.start("master", "master_station.station", "--config", str(DELAYED), "--pair", pair,
                        "--no-sched-fifo", "--link-emulated", "--duration-s", "3",
                        "-l", f"tcp/127.0.0.1:{master_port}", "-e", f"tcp/127.0.0.1:{slave_port}")
        # teleop-monitor --once: both up, each with its state, as a status command.
        monitor = processes.start("monitor", "runtime.monitor", "--pair", pair, "--once", "--timeout", "30",
                                  *both)
        view, _ = monitor.communicate(timeout=60)
        assert monitor.returncode == 0, view
        rows = {line.split()[0]: line.split() for line in view.splitlines() if line.split()[:1] in
                (["master"], ["slave"])}
        assert rows["master"][1] == rows["slave"][1] == "up", view
        assert {rows["master"][2], rows["slave"][2]} <= {"waiting", "running", "safe", "fading"}, view
        with zenoh.open(peer_config(connect=[f"tcp/127.0.0.1:{slave_port}",
                                             f"tcp/127.0.0.1:{master_port}"])) as session:
            # Each station answers a query for its status with its newest Status...
            replies = [r.ok for r in session.get(key(pair, "*/status"), timeout=5) if r.ok is not None]
            decoder = WireDecoder(Status, require_finite=False)
            answered = {decoder.decode(r.payload.to_bytes()).station for r in replies}
            assert answered == {"master", "slave"}
            assert {str(r.encoding) for r in replies} == {wire_encoding(Status)}
            # ...and every sample it publishes says what it holds.
            seen: dict[str, set[str]] = {}
            session.declare_subscriber(key(pair, "**"), lambda s: seen.setdefault(
                str(s.key_expr).split("/", 2)[2], set()).add(str(s.encoding)))
            time.sleep(1.0)
        assert {"master/state", "slave/feedback", "slave/truth", "master/status"} <= set(seen), seen
        for name, encodings in seen.items():
            assert encodings == {wire_encoding(STREAM_TYPES[name])}, name
        # The master stops after its 3 s; then the slave; each goes, and the recorder says so.
        code, master_err = processes.output("master", timeout_s=60)
        assert code == 0, master_err
        processes.procs["slave"].send_signal(signal.SIGINT)
        _, slave_err = processes.output("slave", timeout_s=30)
        time.sleep(1.0)
        recorder.send_signal(signal.SIGINT)  # Ctrl-C: the file is closed cleanly
        code, recorder_err = processes.output("recorder", timeout_s=30)
        assert code == 0, recorder_err
    finally:
        processes.stop_all()
    for station in ("master", "slave"):
        assert f"the {station} station of pair {pair} is up" in recorder_err, recorder_err
        assert f"the {station} station of pair {pair} is gone" in recorder_err, recorder_err
    # Only the station started without --link-emulated warns that the [link] delay is not applied.
    assert WARNING in slave_err and WARNING not in master_err
    recording = read_recording(out)
    assert not recording.truncated and recording.mode == "realtime" and recording.pair == pair
    assert len(recording.trace) > 1000  # 3 s of the master at 1 kHz, joined with the slave's truth
    foxglove_check(out, tmp_path)
    assert main(["report", str(out), "--out", str(tmp_path / "report"), "--quiet", "--no-report"]) == 0
