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

import numpy as np
import pytest

from runtime.journal import WRITE_INTERVAL_S
from scenarios.cli import main
from scenarios.recording.reader import RecordingScan, read_recording
from tests.conftest import PAPER, SCENARIOS
from tests.realtime_judging import Messages, OtherLoad, against_offline, safe_state_problems, stretches

pytestmark = pytest.mark.realtime


@pytest.mark.parametrize("locked", [False, True], ids=["free", "phase_locked"])
def test_realtime_paper_example_agrees_with_offline(tmp_path, locked: bool) -> None:
    load = OtherLoad()
    duration = ["--set", "duration_s=5"]
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path / "off"), "--quiet",
                 "--no-report", *duration]) == 0
    assert main(["run", str(PAPER), "--mode", "realtime", "--out", str(tmp_path / "rt"), "--quiet",
                 "--no-report", *duration, *(["--phase-lock"] if locked else [])]) == 0
    realtime = json.loads((tmp_path / "rt" / "summary.json").read_text())
    assert realtime["stable"] and realtime["completed"] and realtime["mode"] == "realtime"
    assert realtime["master_restarts"] == 0
    assert realtime["link"]["master_to_slave"]["dropped"] == 0
    recording = read_recording(tmp_path / "rt" / "recording.mcap")
    # The recorder merged both stations' journals, which then went: the recording holds all they held.
    assert sorted(name.split("-")[0] for name in json.loads(recording.metadata["journals"]["files"])) == \
        ["master", "slave"]
    assert not list((tmp_path / "rt" / "logs").glob("*.journal"))
    statuses = Messages.from_recording(recording.path).statuses
    # The lock is the slave's alone; the master keeps its own deadlines whatever the slave does.
    assert {station: {s.phase_locked for s in statuses[station]} for station in statuses} == \
        {"master": {False}, "slave": {locked}}
    # Locked, the slave's ticks start as their state arrives, on the thread that received it (whatever the
    # load, some states come while no tick runs); free, and on the master, every tick waits its deadline.
    on_arrival = {station: statuses[station][-1].ticks_on_arrival for station in statuses}
    assert on_arrival["master"] == 0 and (on_arrival["slave"] > 0) == locked, on_arrival
    print(f"ticks started on their input's arrival: {on_arrival['slave']} of the slave's "
          f"{statuses['slave'][-1].ticks}")
    offline = read_recording(tmp_path / "off" / "recording.mcap").trace
    # Load may trip a watchdog (a station starved of input for 50 ms): each such stretch must be the
    # safe state done right, and the errors are compared only away from them (tests/realtime_judging.py).
    judged = against_offline(recording.path, offline)
    assert not judged.problems, judged.problems
    if min(judged.displayed_ticks, judged.tracking_ticks) < 500:  # half a second, 50 periods
        pytest.skip(f"the machine was too busy to judge the run (its safe states were right): "
                    f"{judged.report}")
    print(f"other processes used {load.share():.0%} of the machine; tracking {judged.tracking_m}, estimate "
          f"{judged.estimate_N}, displayed {judged.displayed_N} (allowance {judged.allowance_N:.4f} N); "
          f"{judged.report}")
    # In real time the slave tracks a master sample about one loopback latency plus up to a tick older
    # than offline. The slave moves on a time scale of seconds (m_S / (K1 T_2^2 / 2 T) ~ 4 s), so
    # tracking hardly changes: 10 %.
    assert judged.tracking_m[0] == pytest.approx(judged.tracking_m[1], rel=0.10), judged.report
    # 0.006 N: the allowance of an idle machine's latency, as for the displayed force (3.1 N/s x 2 ms).
    assert judged.estimate_N[0] <= judged.estimate_N[1] + 0.006, (judged.estimate_N, judged.report)
    assert judged.displayed_N[0] <= judged.displayed_N[1] + judged.allowance_N, \
        (judged.displayed_N, judged.allowance_N, judged.report)


def test_the_bundled_outage_holds_the_slave_as_long_offline_as_in_real_time(tmp_path) -> None:
    # Both directions go dark for 0.5 s at 3 s. The slave's watchdog trips 50 ms after the last master
    # state that arrived, and it runs again at the first one after the outage: it holds for the outage
    # less the watchdog, plus a tick (0.451 s), offline by construction and in real time within 10 %. The
    # master fades from its own watchdog to the first valid feedback after the slave resumed (0.457 s).
    outage = SCENARIOS / "outage_500ms.toml"
    duration = ["--set", "duration_s=4.5"]
    summaries = {}
    for mode in ("offline", "realtime"):
        assert main(["run", str(outage), "--mode", mode, "--out", str(tmp_path / mode), "--quiet",
                     "--no-report", *duration]) == 0
        summaries[mode] = json.loads((tmp_path / mode / "summary.json").read_text())["safety"]
    recording = read_recording(tmp_path / "realtime" / "recording.mcap")
    scenario = recording.scenario
    hold_s = 0.5 - scenario.safety.watchdog_ms / 1e3 + scenario.tick_s
    messages = Messages.from_recording(recording.path)
    found = stretches(messages)
    problems = safe_state_problems(messages, found, scenario)
    assert not problems, problems
    origin = messages.origin_ns()
    # Load may add short watchdog trips elsewhere in the run; the outage's hold is the one that spans 3.2 s.
    fade_s = hold_s + scenario.link.slave_to_master.delay_ms / 1e3 + scenario.tick_s
    for station, expected_s in (("slave", hold_s), ("master", fade_s)):
        [outage_stretch] = [s for s in found if s.station == station and s.end_ns is not None
                            and s.start_ns <= origin + 3.2e9 <= s.end_ns] or [None]
        assert outage_stretch is not None, [s.describe(origin) for s in found]
        lasted_s = (outage_stretch.end_ns - outage_stretch.start_ns) / 1e9
        assert lasted_s == pytest.approx(expected_s, rel=0.10), outage_stretch.describe(origin)
        assert summaries["offline"][station]["safe_s"] == pytest.approx(expected_s, abs=1e-9)
        assert summaries["offline"][station]["safe_entries"] == 1
        assert summaries["realtime"][station]["safe_s"] >= 0.9 * expected_s


def test_the_slaves_clock_starts_one_slave_to_master_delay_before_the_masters(tmp_path) -> None:
    # As docs/commands.md says: the slave starts its scenario clock (waiting -> running) at the first master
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


def test_a_sampled_drive_runs_in_real_time_and_estimates_a_constant_force(tmp_path) -> None:
    # The slave's 10 kHz drive runs inside its process, ten samples a tick; whatever the load does to the
    # ticks, the force fitted to each phase 1 is the constant 2 N of the environment: at 10 kg, where the
    # paper's estimate has not converged (K0 T0 / m = 0.5), switching_fit needs no converged brake, and a
    # safe state only restarts the phase it interrupts.
    sampled = ["--set", "drive.kind=sampled", "--set", "drive.rate_hz=10000", "--set", "controller.K0=1000",
               "--set", "controller.method=switching_fit", "--set", "plant.slave_mass_kg=10"]
    assert main(["run", str(SCENARIOS / "constant_force.toml"), "--mode", "realtime", "--out", str(tmp_path),
                 "--quiet", "--no-report", "--set", "duration_s=2", *sampled]) == 0
    recording = read_recording(tmp_path / "recording.mcap")
    assert recording.scenario.drive.kind == "sampled"
    trace = recording.trace
    held = trace.held_estimate_N[trace.time_s > 0.1]  # after the first periods' estimates
    held = held[np.isfinite(held)]
    assert len(held) > 1000
    # Offline the fit is exact to 3e-9 N here, where the paper's estimate is off by tens of newtons.
    assert np.max(np.abs(held - 2.0)) < 1e-3, np.max(np.abs(held - 2.0))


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
    load = OtherLoad()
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
    # Any stretch out of running before the kill, which a busy machine may cause, was the safe state.
    messages = Messages.from_recording(recording.path)
    problems = safe_state_problems(messages, stretches(messages), recording.scenario)
    assert not problems, problems
    # Complete up to the kill: the slave's samples run without a gap until they stop.
    scan = RecordingScan(tmp_path / "recording.mcap")
    seqs = sorted(r.message.seq for r in scan if r.key.endswith("slave/truth"))
    assert len(seqs) > 2000
    assert len(set(seqs)) == len(seqs), "slave samples recorded twice"
    # A station's zenoh drops a sample for a subscriber whose queue is full (congestion control DROP,
    # by design), as it may for a starved recorder on a busy machine; the recorder then takes it from the
    # slave's journal. The journal reaches its file every WRITE_INTERVAL_S, so a killed slave's last two
    # intervals may lack what the network dropped: complete before that whatever the load, and to the end
    # on an idle machine.
    journaled = seqs[-1] - max(1, round(2 * WRITE_INTERVAL_S * recording.scenario.timing.rate_hz))
    before = [seq for seq in seqs if seq <= journaled]
    assert before[-1] - before[0] + 1 == len(before), "slave samples missing from the recording"
    missing = seqs[-1] - seqs[0] + 1 - len(seqs)
    if load.idle():
        assert missing == 0, f"{missing} slave samples missing before the kill"
    else:
        print(f"{missing} slave samples missing in the last 0.1 s before the kill, other processes using "
              f"{load.share():.0%} of the machine")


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
    # No recorder merged the journals: they stay, with what the stations sent after the recorder died.
    assert sorted(path.name.split("-")[0] for path in (tmp_path / "logs").glob("*.journal")) == \
        ["master", "slave"]
    assert recording.messages_read > 1000
    assert main(["report", str(partial), "--out", str(tmp_path / "report")]) in (0, 1)
    assert main(["salvage", str(partial), str(tmp_path / "chunks.mcap")]) == 0
    chunks = read_recording(tmp_path / "chunks.mcap")
    assert not chunks.truncated and chunks.messages_read == recording.messages_read
    # The run itself salvaged the cut-off file with the journals: the master's states go on past the
    # recorder's death, every one of them once, and the run's summary counts the salvaged file's samples.
    logs = tmp_path / "logs"
    assert f"{tmp_path / 'salvaged.mcap'} holds its complete chunks" in err and str(logs) in err, err
    complete = read_recording(tmp_path / "salvaged.mcap")
    assert complete.salvaged and not complete.truncated
    states = sorted(m.message.seq for m in RecordingScan(complete.path) if m.key.endswith("/master/state"))
    assert states == list(range(states[0], states[-1] + 1))
    assert len(states) > recording.messages_per_key[next(k for k in recording.messages_per_key
                                                         if k.endswith("/master/state"))]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["samples"] == len(complete.trace) > len(recording.trace)


def test_a_runner_killed_outright_stops_its_processes_and_the_recording_is_finished(tmp_path) -> None:
    runner = _start_runner(tmp_path)
    try:
        pids = _wait_for_pids(tmp_path, {"slave", "master", "recorder", "link emulator"})
        _wait_for_operation(tmp_path, 1000)
        runner.kill()  # SIGKILL: the runner stops nothing itself
        runner.wait()
        deadline = time.monotonic() + 60
        alive = set(pids.values())
        while alive and time.monotonic() < deadline:
            for pid in list(alive):
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    alive.discard(pid)
                else:
                    # A child that has exited stays a zombie until its parent (gone: now init) reaps it.
                    with contextlib.suppress(FileNotFoundError):
                        if Path(f"/proc/{pid}/stat").read_text().split(") ", 1)[1].startswith("Z"):
                            alive.discard(pid)
            time.sleep(0.1)
        assert not alive, f"still running after the runner's death: {alive} of {pids}"
    finally:
        _kill_all(runner, tmp_path)
    # Each child was told to stop as if the runner had: the recorder finished its file.
    recording = read_recording(tmp_path / "recording.mcap")
    assert not recording.truncated and recording.messages_read > 1000
