"""The judging of real-time runs (tests/realtime_judging.py), on made-up runs in which one thing goes wrong.

The made-up run is 2 s of the paper example at 1 kHz. The master's states stop reaching the slave from
0.95 s to 1.2 s: the slave leaves running 50 ms after the last one arrived, holds, flags its feedback
invalid, and resumes when they come back; the master, shown invalid feedback, fades the displayed force
over 100 ms and resumes as well. Each test breaks one of those behaviours and expects the judging to
say so, and to say nothing about the run as it should be.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, replace

import msgspec
import numpy as np
import pytest

from common.messages import (
    NO_EPOCH,
    MasterState,
    Rejections,
    SlaveFeedback,
    SlaveTruth,
    Status,
    Time,
    envelope,
)
from tests.conftest import paper
from tests.realtime_judging import (
    SLACK_NS,
    Messages,
    Stretch,
    input_age_s,
    outside_stretches,
    safe_state_problems,
    stretches,
    tree_cpu_s,
)

SCENARIO = paper()
MS = 1_000_000
T0 = 10_000 * MS  # the stations' clock at the start of the made-up run
TICKS = 2000
SILENT_FROM_MS, SILENT_UNTIL_MS = 950, 1200  # no master state reaches the slave in between
WATCHDOG_MS, FADE_MS = SCENARIO.safety.watchdog_ms, SCENARIO.safety.fade_ms


@dataclass(frozen=True)
class Faults:
    """What the made-up stations do wrong (nothing by default)."""

    slave_trips_after_ms: float = WATCHDOG_MS  # how long after its last input the slave leaves running
    slave_drift_m_per_s: float = 0.0  # how fast the slave moves while it holds
    valid_while_safe: bool = False
    master_fade_ms: float = FADE_MS  # 0: no fade at all
    master_reason: str = "feedback flagged invalid"
    slave_state: str = "safe"
    slave_resumes: bool = True


def _status(station: str, at_ns: int, transitions: list[str], latency_p99_ms: float = 0.4) -> Status:
    return Status(**envelope(at_ns // (100 * MS), at_ns, 0, "1" if station == "master" else "2"),
                  station=station, state="running", sched_fifo=True, ticks=0, deadline_misses=0,
                  lateness_p50_us=0.0, lateness_p99_us=0.0, lateness_max_us=50.0, lateness_histogram=[],
                  accepted=0, rejected=Rejections(), latency_p50_ms=0.2, latency_p99_ms=latency_p99_ms,
                  clock_offset=Time(0, 0), round_trip=Time(0, 0), peer_epoch=NO_EPOCH,
                  transitions=transitions)


def made_up_run(faults: Faults = Faults()) -> Messages:
    """The run described in the module docstring, with ``faults``."""
    held = [0.5 * math.sin(2 * math.pi * (k // 10 * 10 + 5) / 1000) for k in range(TICKS + 1)]
    last_in = (SILENT_FROM_MS - 1) * MS + T0  # the last master state the slave got before the silence
    trip = last_in + MS + round(faults.slave_trips_after_ms * MS)  # it arrived 1 ms after it was sent
    back = T0 + SILENT_UNTIL_MS * MS + MS // 2
    master_trip, master_back = trip + 2 * MS, back + 2 * MS
    states, feedback, truth = [], [], []
    applied, fade_from = 0.0, None
    hold_x = None
    for k in range(TICKS + 1):
        t = T0 + k * MS
        safe = trip <= t + MS // 2 < back if faults.slave_resumes else trip <= t + MS // 2
        x = 0.1 * k / TICKS
        if safe:
            hold_x = x if hold_x is None else hold_x
            x = hold_x + faults.slave_drift_m_per_s * (t - trip) / 1e9
        else:
            hold_x = None
        silent = T0 + SILENT_FROM_MS * MS <= t < T0 + SILENT_UNTIL_MS * MS
        used = last_in if silent else t - MS
        feedback.append(SlaveFeedback(**envelope(k, t + MS // 2, 0), held_estimate_N=held[k],
                                      display_force_N=held[k], phase=1, cycle=k // 10, slave_position_m=x,
                                      master_seq=(used - T0) // MS, master_mono=Time.from_ns(used),
                                      valid=not safe or faults.valid_while_safe))
        truth.append(SlaveTruth(**envelope(k, t + MS // 2, 0), environment_force_N=held[k],
                                slave_position_m=x, slave_velocity_m_per_s=0.0 if safe else 0.05,
                                instantaneous_estimate_N=held[k], held_estimate_N=held[k],
                                estimate_error_N=0.0, tracking_error_m=0.0, phase=1))
        fading = master_trip <= t < master_back
        if fading:
            fade_from = applied if fade_from is None else fade_from
            fade_ns = faults.master_fade_ms * MS
            left = 1.0 if fade_ns == 0 else max(0.0, 1 - (t - master_trip) / fade_ns)
            applied = fade_from * left
        else:
            fade_from, applied = None, held[max(k - 1, 0)]
        states.append(MasterState(**envelope(k, t, 0), position_m=0.1 * k / TICKS,
                                  velocity_m_per_s=0.05, operator_force_N=1.0, feedback_force_N=applied,
                                  reference_m=0.25, tick=k))
    slave_changes = [f"{T0 - 5 * MS} waiting -> running: master state received",
                     f"{trip} running -> {faults.slave_state}: no master state for 50 ms"]
    master_changes = [f"{T0 - 3 * MS} waiting -> running: valid feedback from the slave",
                      f"{master_trip} running -> fading: {faults.master_reason}"]
    if faults.slave_resumes:
        slave_changes.append(f"{back} {faults.slave_state} -> running: master state stream is back")
        master_changes.append(f"{master_back} fading -> running: valid feedback from the slave")
    statuses = []
    for at in range(T0, T0 + TICKS * MS + 1, 100 * MS):
        statuses.append(_status("slave", at + 10, [c for c in slave_changes if int(c.split()[0]) <= at]))
        statuses.append(_status("master", at + 20, [c for c in master_changes if int(c.split()[0]) <= at]))
    return Messages.of([*states, *feedback, *truth, *statuses])


def _problems(faults: Faults) -> list[str]:
    run = made_up_run(faults)
    return safe_state_problems(run, stretches(run), SCENARIO)


def test_the_made_up_run_is_the_safe_state_done_right() -> None:
    run = made_up_run()
    found = stretches(run)
    assert [(s.station, s.state) for s in found] == [("slave", "safe"), ("master", "fading")]
    slave = found[0]
    silence_ms = SILENT_UNTIL_MS - SILENT_FROM_MS
    assert (slave.end_ns - slave.start_ns) / MS == pytest.approx(silence_ms - WATCHDOG_MS, abs=1.0)
    assert safe_state_problems(run, found, SCENARIO) == []


@pytest.mark.parametrize(("faults", "expected"), [
    (Faults(slave_trips_after_ms=20.0), "left running 21.5 ms after the master state it held was sent"),
    (Faults(slave_drift_m_per_s=0.05), "while holding"),
    (Faults(valid_while_safe=True), "feedback flagged valid while out of running"),
    (Faults(master_fade_ms=0.0), f"a force displayed {FADE_MS:g} ms into the fade"),
    (Faults(master_fade_ms=2 * FADE_MS), f"a force displayed {FADE_MS:g} ms into the fade"),
    (Faults(slave_state="estop"), "not a safe state"),
    (Faults(slave_resumes=False), "did not come back to running"),
], ids=["early-trip", "drifting-hold", "valid-feedback", "no-fade", "slow-fade", "estop", "never-back"])
def test_each_wrong_behaviour_is_named(faults: Faults, expected: str) -> None:
    problems = _problems(faults)
    assert any(expected in p for p in problems), problems


def test_a_fade_that_grows_is_not_a_fade() -> None:
    run = made_up_run()
    found = stretches(run)
    fade = found[1]
    grows = (fade.start_ns + 10 * MS, fade.start_ns + 20 * MS)
    grown = [msgspec.structs.replace(m, feedback_force_N=m.feedback_force_N * 1.5)
             if grows[0] <= m.mono_ns < grows[1] else m for m in run.master_states]
    run.master_states = grown
    assert any("did not fade monotonically" in p for p in safe_state_problems(run, found, SCENARIO))


def test_a_fade_for_invalid_feedback_needs_a_slave_that_flagged_it() -> None:
    run = made_up_run()
    found = [s for s in stretches(run) if s.station == "master"]
    assert any("never flagged its feedback invalid" in p for p in safe_state_problems(run, found, SCENARIO))
    # A fade for silence needs no such stretch of the slave.
    run = made_up_run(Faults(master_reason="no feedback for 50 ms"))
    found = [s for s in stretches(run) if s.station == "master"]
    assert safe_state_problems(run, found, SCENARIO) == []


def test_a_stretch_open_at_the_end_of_the_run_is_the_run_ending() -> None:
    run = made_up_run()
    end = run.end_ns()
    assert end == run.master_states[-1].mono_ns
    late = Stretch("slave", 2, "safe", "no master state for 50 ms", end + 50 * MS, None)
    assert safe_state_problems(run, [late], SCENARIO) == []
    early = replace(late, start_ns=end - 500 * MS)
    assert any("did not come back" in p for p in safe_state_problems(run, [early], SCENARIO))


def test_the_errors_are_judged_away_from_each_stretch() -> None:
    run = made_up_run()
    found = stretches(run)
    times = np.array([m.mono_ns for m in run.master_states], dtype=np.int64)
    keep = outside_stretches(times, found, SCENARIO)
    before = round(WATCHDOG_MS * MS) + SLACK_NS
    after = round(SCENARIO.controller.period_s * 1e9) + SLACK_NS
    first, last = min(s.start_ns for s in found), max(s.end_ns for s in found)
    expected = (times < first - before) | (times > last + after)
    assert np.array_equal(keep, expected)
    assert 0.8 * TICKS < keep.sum() < TICKS


def test_an_input_is_as_old_as_its_station_measured() -> None:
    statuses = [_status("master", T0 + i * 100 * MS, [], latency_p99_ms=p99)
                for i, p99 in enumerate((math.nan, 2.0, 30.0))]
    times = np.array([T0 - MS, T0 + 50 * MS, T0 + 150 * MS, T0 + 250 * MS], dtype=np.int64)
    age = input_age_s(times, statuses, 1e-3)
    # The window up to each Status: its p99 latency, a tick, the loop's largest lateness (50 us).
    assert math.isnan(age[0])
    assert age[1] == pytest.approx(2e-3 + 1e-3 + 50e-6)
    assert age[2] == pytest.approx(30e-3 + 1e-3 + 50e-6)
    assert math.isnan(age[3])  # after the last Status: not known


_SPIN = ("import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\n"
         "print(time.process_time())")
_SPIN_THEN_STAY = _SPIN + "\ntime.sleep(60)"
_PARENT = ("import subprocess, sys, time\nsubprocess.Popen([sys.executable, '-c', sys.argv[1]])\n"
           "time.sleep(60)")


def _descendants_cpu_s() -> float:
    """The CPU time tree_cpu_s counts beyond this process's own (whose polling would blur the test)."""
    own = os.times()
    return tree_cpu_s() - own.user - own.system


def test_the_cpu_of_this_process_and_its_descendants_is_not_other_load() -> None:
    # A machine is "idle" when processes other than the test's used little of it; the test's own
    # processes (the runner, and the stations it starts) must count as its own, reaped or alive,
    # children or grandchildren, or an idle machine would pass for a busy one.
    # /proc counts a live process's CPU in whole clock ticks, its user and system times truncated apart.
    truncated_s = 4 / os.sysconf("SC_CLK_TCK")
    start = _descendants_cpu_s()
    reaped = float(subprocess.run([sys.executable, "-c", _SPIN], capture_output=True, text=True,
                                  check=True).stdout)
    parent = subprocess.Popen([sys.executable, "-c", _PARENT, _SPIN_THEN_STAY], start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while _descendants_cpu_s() - start < reaped + 0.3 - truncated_s and time.monotonic() < deadline:
            time.sleep(0.05)
        grown = _descendants_cpu_s() - start
        assert parent.poll() is None  # the grandchild, still spinning or sleeping, is alive
    finally:
        os.killpg(parent.pid, signal.SIGKILL)
        parent.wait()
    assert grown >= reaped + 0.3 - truncated_s, (grown, reaped)
    assert grown < reaped + 0.3 + 1.0  # interpreter start-ups, not more
