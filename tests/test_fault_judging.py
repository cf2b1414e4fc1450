"""The fault suite's verdicts, on recordings made up to show one behaviour each (no processes).

A made-up run: the link origin at 10 s on the recorder's clock, the stations streaming at 100 Hz, a 0.5 s
outage from link time 2.5 s (the ``outage`` case), the watchdog of the paper example (50 ms). Each test
changes one thing (when the slave goes safe, when it comes back, a lost message, a long stall) and
checks that exactly the criterion about it changes its verdict.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest

from common.messages import LinkDecision, MasterState, SlaveTruth, Status
from scenarios.fault_evidence import gather
from scenarios.faults import CASES, ENTRY_SLACK_MS, STALL_S, FaultCase, judge
from scenarios.realtime import RealtimeRun
from scenarios.recording import McapSink
from tests.conftest import paper

MS = 1_000_000
ORIGIN_NS = 10_000 * MS
PERIOD_NS = 10 * MS
OUTAGE = next(c for c in CASES if c.name == "outage")
FAULT_START_NS = ORIGIN_NS + 2500 * MS
FAULT_END_NS = ORIGIN_NS + 3000 * MS
END_NS = ORIGIN_NS + 6000 * MS


def _status(station: str, seq: int, at_ns: int, transitions: list[str], clock_ahead_ns: int) -> Status:
    return Status(epoch=1 if station == "master" else 2, seq=seq, mono_ns=at_ns + clock_ahead_ns, wall_ns=0,
                  station=station, state="running", sched_fifo=True, ticks=seq * 100, deadline_misses=0,
                  lateness_p50_us=0.0, lateness_p99_us=0.0, lateness_max_us=0.0, lateness_histogram=[],
                  accepted=0, rejected={}, latency_p50_ms=0.0, latency_p99_ms=0.0, clock_offset_ns=0,
                  round_trip_ns=0, peer_epoch=0, transitions=transitions)


@dataclass
class MadeUpRun:
    """The run's behaviour, as times on the recorder's clock (None: it does not happen)."""

    slave_safe_ns: int | None = FAULT_START_NS + 55 * MS
    slave_back_ns: int | None = FAULT_END_NS + 20 * MS
    master_fading_ns: int | None = FAULT_START_NS + 55 * MS
    master_back_ns: int | None = FAULT_END_NS + 25 * MS
    lost_master_seq: int | None = None
    #: A master state that never left the master: neither the recorder nor the link emulator has it.
    unsent_master_seq: int | None = None
    #: The recorder also lost the link emulator's decision on the lost master state.
    lost_its_decision: bool = False
    stall: tuple[int, int] | None = None  # a slave stretch in safe, away from the fault
    slave_clock_ahead_ns: int = 0
    #: The slave's clock steps forward by this much at this instant: (at_ns, step_ns).
    slave_step: tuple[int, int] | None = None
    failure: str | None = None
    master_positions_m: dict[int, float] = field(default_factory=dict)

    def transitions(self, station: str) -> list[tuple[int, str]]:
        safe, back = ((self.slave_safe_ns, self.slave_back_ns) if station == "slave"
                      else (self.master_fading_ns, self.master_back_ns))
        state = "safe" if station == "slave" else "fading"
        changes = [(ORIGIN_NS + 100 * MS, "waiting -> running: met")]
        if safe is not None:
            changes.append((safe, f"running -> {state}: no input for 50 ms"))
            if back is not None:
                changes.append((back, f"{state} -> running: input is back"))
        if station == "slave" and self.stall is not None:
            changes += [(self.stall[0], "running -> safe: stall"), (self.stall[1], "safe -> running: back")]
        return sorted(changes)

    def _ahead_ns(self, station: str, at_ns: int) -> int:
        """How far the station's clock is ahead of the recorder's at an instant."""
        if station != "slave":
            return 0
        stepped = self.slave_step is not None and at_ns >= self.slave_step[0]
        return self.slave_clock_ahead_ns + (self.slave_step[1] if stepped else 0)  # type: ignore[index]

    def write(self, path: Path) -> Path:
        decisions = {"master_to_slave": 0, "slave_to_master": 0}
        with McapSink(path, paper(), mode="realtime", pair="test") as sink:
            for k, at in enumerate(range(ORIGIN_NS, END_NS, PERIOD_NS)):
                sent_in_outage = FAULT_START_NS <= at < FAULT_END_NS
                if k not in (self.lost_master_seq, self.unsent_master_seq):
                    x = self.master_positions_m.get(k, 0.1)
                    sink.write("teleop/test/master/state", MasterState(
                        epoch=1, seq=k, mono_ns=at, wall_ns=0, position_m=x, velocity_m_per_s=0.0,
                        operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.25, tick=k), at)
                sink.write("teleop/test/slave/truth", SlaveTruth(
                    epoch=2, seq=k, mono_ns=at, wall_ns=0, environment_force_N=0.0, slave_position_m=0.1,
                    slave_velocity_m_per_s=0.0, instantaneous_estimate_N=0.0, held_estimate_N=0.0, phase=2),
                    at)
                for direction in ("master_to_slave", "slave_to_master"):
                    to_slave = direction == "master_to_slave"
                    if to_slave and k == self.unsent_master_seq:
                        continue  # the emulator never saw it, so it decided nothing
                    decision = decisions[direction]
                    decisions[direction] += 1
                    if to_slave and k == self.lost_master_seq and self.lost_its_decision:
                        continue
                    sink.write(f"teleop/test/link/{direction}", LinkDecision(
                        seq=decision, mono_ns=at, wall_ns=0, direction=direction, message_seq=k, sent_ns=at,
                        delivered_ns=-1 if sent_in_outage else at + MS, dropped=sent_in_outage,
                        reason="outage" if sent_in_outage else ""), at)
                if k % 10 == 0:  # Status at 10 Hz, listing the changes made by then
                    for station in ("master", "slave"):
                        ahead = self._ahead_ns(station, at)
                        listed = [f"{t + self._ahead_ns(station, t)} {change}"
                                  for t, change in self.transitions(station) if t <= at]
                        sink.write(f"teleop/test/{station}/status",
                                   _status(station, k // 10, at, listed[-8:], ahead), at)
        return path

    def verdict(self, tmp_path: Path, case: FaultCase = OUTAGE) -> dict[str, bool]:
        (tmp_path / "logs").mkdir(parents=True, exist_ok=True)
        recording = self.write(tmp_path / "recording.mcap")
        run = RealtimeRun(recording=recording, failure=self.failure)
        checks, _ = judge(case, paper(), gather(recording), run, tmp_path)
        return {c.name: c.passed for c in checks}


def test_a_run_that_behaves_passes_every_check(tmp_path: Path) -> None:
    verdict = MadeUpRun().verdict(tmp_path)
    assert verdict == {"stable": True, "injected": True, "recording": True, "slave safe entry": True,
                       "master safe entry": True, "recovery": True, "no other stretch": True}


@pytest.mark.parametrize("late_ms", [ENTRY_SLACK_MS + 5.0, 200.0])
def test_a_safe_state_entered_after_the_watchdog_and_its_slack_fails(tmp_path: Path,
                                                                      late_ms: float) -> None:
    # The last master state before the outage was delivered 1 ms after it was sent, at 2.49 s + 1 ms.
    last_in_ns = FAULT_START_NS - PERIOD_NS + MS
    run = MadeUpRun(slave_safe_ns=last_in_ns + round((50.0 + late_ms) * MS))
    verdict = run.verdict(tmp_path)
    assert not verdict["slave safe entry"] and verdict["master safe entry"]


def test_a_station_that_never_leaves_running_fails_the_safe_entry(tmp_path: Path) -> None:
    verdict = MadeUpRun(slave_safe_ns=None).verdict(tmp_path)
    assert not verdict["slave safe entry"] and verdict["recovery"]


@pytest.mark.parametrize("back_ms", [OUTAGE.recovery_s * 1e3 + 50.0, None])
def test_a_station_back_after_the_bound_or_never_fails_recovery(tmp_path: Path,
                                                                 back_ms: float | None) -> None:
    back_ns = None if back_ms is None else FAULT_END_NS + round(back_ms * MS)
    verdict = MadeUpRun(master_back_ns=back_ns).verdict(tmp_path)
    assert not verdict["recovery"] and verdict["master safe entry"] and verdict["no other stretch"]


def test_a_message_lost_before_the_fault_fails_the_recording_one_after_it_does_not(tmp_path: Path) -> None:
    assert not MadeUpRun(lost_master_seq=100).verdict(tmp_path / "before")["recording"]
    assert MadeUpRun(lost_master_seq=400).verdict(tmp_path / "after")["recording"]


def test_a_message_that_never_left_its_sender_is_counted_apart_and_does_not_fail_the_recording(
        tmp_path: Path) -> None:
    run = MadeUpRun(unsent_master_seq=100)
    gaps = gather(run.write(tmp_path / "recording.mcap")).gaps(FAULT_START_NS)
    assert (gaps.missing, gaps.sender_dropped, gaps.repeated) == (0, 1, 0)
    assert run.verdict(tmp_path / "judged")["recording"]


def test_a_message_whose_link_decision_was_lost_too_counts_against_the_recording(tmp_path: Path) -> None:
    # The recorder lost both the master state and the emulator's decision on it: the gap in the
    # decisions' own numbers shows that what the emulator saw is not known, so nothing is excused.
    run = MadeUpRun(lost_master_seq=100, lost_its_decision=True)
    gaps = gather(run.write(tmp_path / "recording.mcap")).gaps(FAULT_START_NS)
    assert (gaps.missing, gaps.sender_dropped) == (1, 0)
    assert not run.verdict(tmp_path / "judged")["recording"]


@pytest.mark.parametrize("length_s, passes", [(STALL_S - 0.2, True), (STALL_S + 0.1, False)])
def test_a_stretch_away_from_the_fault_passes_only_if_short(tmp_path: Path, length_s: float,
                                                            passes: bool) -> None:
    start_ns = ORIGIN_NS + 1000 * MS
    verdict = MadeUpRun(stall=(start_ns, start_ns + round(length_s * 1e9))).verdict(tmp_path)
    assert verdict["no other stretch"] is passes and verdict["recovery"]


def test_a_position_beyond_the_bound_fails_stability(tmp_path: Path) -> None:
    bound = paper().limits.position_bound_m
    assert not MadeUpRun(master_positions_m={300: 2 * bound}).verdict(tmp_path)["stable"]


def test_changes_stamped_on_a_stepped_clock_are_placed_on_the_recorder_clock(tmp_path: Path) -> None:
    # The slave's clock runs 1 s ahead of the recorder's: its stamps are moved back by the Status offset.
    run = MadeUpRun(slave_clock_ahead_ns=1000 * MS)
    evidence = gather(run.write(tmp_path / "recording.mcap"))
    placed = [(t.at_ns, t.new) for t in evidence.transitions["slave"]]
    assert placed == [(t, change.split(" -> ")[1].split(":")[0]) for t, change in run.transitions("slave")]
    assert run.verdict(tmp_path / "again")["slave safe entry"]


def test_the_link_origin_and_the_last_delivery_before_the_fault(tmp_path: Path) -> None:
    evidence = gather(MadeUpRun().write(tmp_path / "recording.mcap"))
    assert evidence.link_origin_ns() == ORIGIN_NS
    assert evidence.last_delivered_ns("master_to_slave", FAULT_START_NS) == FAULT_START_NS - PERIOD_NS + MS
    assert evidence.decision_counts["outage"] == 2 * 50  # 0.5 s at 100 Hz, both directions


def test_a_change_stamped_just_before_a_clock_step_stays_between_its_two_status_messages(
        tmp_path: Path) -> None:
    # The slave goes safe at 2.555 s, its clock steps 1 s forward at 2.560 s, and the first Status to list
    # the change comes at 2.6 s, stamped on the stepped clock. Moved by that Status's offset, the change
    # would land a second early; it happened after the previous Status (2.5 s) and before this one.
    safe_ns = FAULT_START_NS + 55 * MS
    run = MadeUpRun(slave_safe_ns=safe_ns, slave_step=(FAULT_START_NS + 60 * MS, 1000 * MS))
    evidence = gather(run.write(tmp_path / "recording.mcap"))
    placed = next(t.at_ns for t in evidence.transitions["slave"] if t.new == "safe")
    assert FAULT_START_NS <= placed <= FAULT_START_NS + 100 * MS
