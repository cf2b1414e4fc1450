"""``teleop-scenario run --mode realtime``: real processes end to end, and what happens when one dies."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scenarios.cli import main
from scenarios.recording.reader import RecordingScan, read_recording
from tests.conftest import PAPER

pytestmark = pytest.mark.realtime


def test_realtime_paper_example_agrees_with_offline(tmp_path) -> None:
    duration = ["--set", "duration_s=5"]
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path / "off"), "--quiet",
                 "--no-report", *duration]) == 0
    assert main(["run", str(PAPER), "--mode", "realtime", "--out", str(tmp_path / "rt"), "--quiet",
                 "--no-report", *duration]) == 0
    offline = json.loads((tmp_path / "off" / "summary.json").read_text())
    realtime = json.loads((tmp_path / "rt" / "summary.json").read_text())
    assert realtime["stable"] and realtime["completed"] and realtime["mode"] == "realtime"
    # In real time the slave tracks a master sample about one loopback latency plus up to a tick
    # older than offline, and the master displays an estimate as much later. The slave moves on a time
    # scale of seconds (m_S / (K1 T_2^2 / 2 T) ~ 4 s), so tracking hardly changes, except that every
    # watchdog trip of a loaded machine (a 50 ms stall) holds the slave still for a while: 10 %.
    # The held estimate gains at most |dF_E/dt| x (latency + tick) ~ 3.1 N/s x 2 ms = 0.006 N of error.
    assert realtime["tracking_rmse_m"] == pytest.approx(offline["tracking_rmse_m"], rel=0.10)
    assert realtime["estimate_rmse_N"] <= offline["estimate_rmse_N"] + 0.006
    assert realtime["displayed_rmse_N"] <= offline["displayed_rmse_N"] + 0.006
    assert realtime["link"]["master_to_slave"]["dropped"] == 0


def test_the_slaves_clock_starts_one_slave_to_master_delay_before_the_masters(tmp_path) -> None:
    # As the README says: the slave starts its scenario clock (waiting -> running) at the first master
    # state, the master its own at the first feedback, which is one slave->master delay (50 ms) later,
    # plus the first messages' latency and the stations' ticks (a few ms, tens on a loaded machine). The
    # master->slave delay (100 ms) is where a lead of the other delay, or of the round trip, would start.
    delay = ["--set", "link.master_to_slave.delay_ms=100", "--set", "link.slave_to_master.delay_ms=50"]
    assert main(["run", str(PAPER), "--mode", "realtime", "--out", str(tmp_path), "--quiet", "--no-report",
                 "--set", "duration_s=1", *delay]) == 0
    trace = read_recording(tmp_path / "recording.mcap").trace

    def started_s(station: str) -> float:
        return next(at_s for at_s, change in trace.stations[station].changes if change.after == "running")

    lead_s = started_s("master") - started_s("slave")
    assert 0.050 <= lead_s < 0.100, lead_s
    # The trace is on the master's time: F_E = 0.5 sin(2 pi t) N is already that far along at its t = 0.
    slave_time_at_zero_s = trace.time_s[0] - started_s("slave")
    assert trace.environment_force_N[0] == pytest.approx(0.5 * math.sin(2 * math.pi * slave_time_at_zero_s),
                                                         abs=0.01)


def _start_runner(tmp_path: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "scenarios.cli", "run", str(PAPER), "--mode", "realtime", "--out",
         str(tmp_path), "--no-report", "--set", "duration_s=20"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def _wait_for_pids(tmp_path: Path, names: set[str], timeout_s: float = 60.0) -> dict[str, int]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        path = tmp_path / "logs" / "processes.json"
        if path.exists():
            try:
                pids = json.loads(path.read_text())
            except json.JSONDecodeError:
                pids = {}
            if names <= pids.keys():
                return pids
        time.sleep(0.1)
    raise AssertionError(f"the runner did not start {names} within {timeout_s} s")


def _wait_for_operation(tmp_path: Path, samples: int, timeout_s: float = 90.0) -> None:
    """Wait until the (still growing) recording holds ``samples`` slave samples of operation."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.5)
        try:
            seen = sum(1 for r in RecordingScan(tmp_path / "recording.mcap") if r.key.endswith("slave/truth"))
        except Exception:  # the file may not have a complete chunk yet
            continue
        if seen >= samples:
            return
    raise AssertionError(f"the recording did not reach {samples} slave samples within {timeout_s} s")


def _kill_all(runner: subprocess.Popen, tmp_path: Path) -> None:
    if runner.poll() is None:
        runner.kill()
        runner.wait()
    path = tmp_path / "logs" / "processes.json"
    if path.exists():
        for pid in json.loads(path.read_text()).values():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)


def test_killed_slave_fails_the_run_and_keeps_the_recording(tmp_path) -> None:
    runner = _start_runner(tmp_path)
    try:
        pids = _wait_for_pids(tmp_path, {"slave", "master", "recorder"})
        _wait_for_operation(tmp_path, 2500)
        os.kill(pids["slave"], signal.SIGKILL)
        _, err = runner.communicate(timeout=120)
        assert runner.returncode == 1
        assert "the slave died" in err
    finally:
        _kill_all(runner, tmp_path)
    recording = read_recording(tmp_path / "recording.mcap")
    assert not recording.truncated
    # Complete up to the kill: the slave's samples run without a gap until they stop.
    scan = RecordingScan(tmp_path / "recording.mcap")
    seqs = sorted(r.message.seq for r in scan if r.key.endswith("slave/truth"))
    assert len(seqs) > 2000
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), "slave samples missing before the kill"


def test_killed_recorder_fails_the_run_and_the_partial_file_is_readable(tmp_path) -> None:
    runner = _start_runner(tmp_path)
    try:
        pids = _wait_for_pids(tmp_path, {"slave", "master", "recorder"})
        _wait_for_operation(tmp_path, 2500)
        os.kill(pids["recorder"], signal.SIGKILL)
        _, err = runner.communicate(timeout=120)
        assert runner.returncode == 1
        assert "the recorder died" in err
    finally:
        _kill_all(runner, tmp_path)
    partial = tmp_path / "recording.mcap"
    recording = read_recording(partial)
    assert recording.truncated
    assert recording.messages_read > 1000
    assert main(["report", str(partial), "--out", str(tmp_path / "report")]) in (0, 1)
    assert main(["salvage", str(partial), str(tmp_path / "salvaged.mcap")]) == 0
    salvaged = read_recording(tmp_path / "salvaged.mcap")
    assert not salvaged.truncated and salvaged.messages_read == recording.messages_read
