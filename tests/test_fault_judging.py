"""The fault suite's verdicts, on recordings made up to show one behaviour each (no processes).

A made-up run: the link origin at 10 s on the recorder's clock, the stations streaming at 100 Hz, every
control message 1 ms through the link, the watchdog of the paper example (50 ms). For the ``outage`` case
the link drops everything sent in its 0.5 s window from link time 2.5 s. For the runner's faults (a kill,
a clock step) the case's own actions are played at their ``at_s`` after the master was started, which is
placed so that the fault starts at the same instant as the outage (link time 2.5 s). Each test changes
one thing (when a station goes safe, when it comes back, a lost message, a long stall, when a killed
station's new process runs, how much a killed recorder's file lost, a clock step's log line) and checks
that exactly the criterion about it changes its verdict.
"""

from __future__ import annotations

import itertools
import signal
import struct
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import cast

import pytest
from mcap.opcode import Opcode
from mcap.reader import make_reader

from common.messages import LinkDecision, MasterState, Message, Rejections, SlaveTruth, Status, Time, envelope
from common.wire import encode
from runtime.journal import Journal
from runtime.station import Station
from scenarios.faults.cases import CASES, PROCESS_FAULT_AT_S, STALL_S, FaultCase
from scenarios.faults.evidence import STATIONS, gather
from scenarios.faults.judging import ENTRY_SLACK_MS, FLUSH_LOSS_S, judge
from scenarios.realtime import RealtimeRun, RunProcesses
from scenarios.recording.reader import RecordingScan
from scenarios.recording.sink import FLUSH_INTERVAL_NS, McapSink
from scenarios.recording.timeline import ReceiptTimeline
from tests.conftest import paper

MS = 1_000_000
ORIGIN_NS = 10_000 * MS
#: The made-up recorder's wall clock is CLOCK_MONOTONIC plus about 54 years: its log times are Unix times
#: in 2024, which the evidence must take back to CLOCK_MONOTONIC.
RECORDER_CLOCKS = ReceiptTimeline(wall_minus_mono_ns=1_700_000_000 * 10**9)
PERIOD_NS = 10 * MS
#: How long every control message takes through the made-up link.
LATENCY_NS = MS
FAULT_START_NS = ORIGIN_NS + 2500 * MS
FAULT_END_NS = ORIGIN_NS + 3000 * MS
END_NS = ORIGIN_NS + 6000 * MS
#: When the runner started the master: its faults, PROCESS_FAULT_AT_S later, start where the outage does.
MASTER_STARTED_NS = FAULT_START_NS - round(PROCESS_FAULT_AT_S * 1e9)
#: A restarted station's new process publishes this long after the runner started it (Python, numpy and
#: zenoh take about a second), waiting for its peer until it runs.
STARTUP_NS = 900 * MS
#: Each station's epoch; a restarted station's new process has the other one, and counts from 0 again.
EPOCHS = {"master": "1", "slave": "2"}
RESTARTED_EPOCHS = {"master": "11", "slave": "12"}
WATCHDOG_MS = paper().safety.watchdog_ms
#: A Record's opcode and length; a Chunk record then starts with its first and last log times.
RECORD_START = struct.Struct("<BQ")
MCAP_MAGIC = b"\x89MCAP0\r\n"


def _case(name: str) -> FaultCase:
    return next(c for c in CASES if c.name == name)


OUTAGE = _case("outage")
KILL_RECORDER = _case("kill_recorder")
KILLS = [_case("kill_master"), _case("kill_slave")]
CLOCK_STEPS = [_case("clock_step_master"), _case("clock_step_slave")]
#: What the runner says when the recorder it SIGKILLed is found dead (RunProcesses.failed), its log empty.
RECORDER_DIED = f"the recorder died (exit code {-signal.SIGKILL}):\n    (no output)"


class _Runner:
    """Stands in for RunProcesses when a case's actions are played: answers in its words, starts nothing."""

    def __init__(self) -> None:
        self._pids = itertools.count(4000)

    def kill(self, name: str, expected: bool = True) -> str:
        return f"killed the {name} (pid {next(self._pids)})"

    def restart(self, name: str, **replaced: str) -> str:
        return f"restarted the {name} (pid {next(self._pids)})"

    def send_signal(self, name: str, signum: int) -> str:
        return f"sent {signal.Signals(signum).name} to the {name}"


def _played(case: FaultCase) -> list[tuple[int, str]]:
    """The runner's events for a case (RealtimeRun.events): its actions, in order, at their times."""
    runner = cast(RunProcesses, _Runner())
    return [(MASTER_STARTED_NS + round(a.at_s * 1e9), a.act(runner))
            for a in sorted(case.actions, key=lambda a: a.at_s)]


def _last_input_ns(before_ns: int) -> int:
    """When the last control message sent before an instant was delivered (sent on a tick, 1 ms late)."""
    return ORIGIN_NS + (before_ns - 1 - ORIGIN_NS) // PERIOD_NS * PERIOD_NS + LATENCY_NS


def _status(station: str, epoch: str, seq: int, at_ns: int, transitions: list[str],
            clock_ahead_ns: int) -> Status:
    return Status(**envelope(seq, at_ns + clock_ahead_ns, 0, epoch),
                  station=station, state="running", sched_fifo=True, ticks=seq * 100, deadline_misses=0,
                  lateness_p50_us=0.0, lateness_p99_us=0.0, lateness_max_us=0.0, lateness_histogram=[],
                  accepted=0, rejected=Rejections(), latency_p50_ms=0.0, latency_p99_ms=0.0,
                  clock_offset=Time(0, 0), round_trip=Time(0, 0), peer_epoch="0", transitions=transitions)


def _cut_off(path: Path, from_ns: int | None) -> None:
    """Cut a recording as a recorder killed while writing a chunk leaves it.

    The cut goes mid-way through the chunk holding the first message received at or after ``from_ns`` (on
    the recorder's CLOCK_MONOTONIC; None: the
    last chunk, the one McapSink still held when the recorder died; every earlier chunk was handed to the
    operating system when it closed): that chunk, any later one and the summary are lost.
    """
    data = path.read_bytes()
    chunks: list[tuple[int, int, int]] = []  # offset, record length, last log time
    offset = len(MCAP_MAGIC)
    while offset < len(data):
        opcode, length = RECORD_START.unpack_from(data, offset)
        if opcode == Opcode.FOOTER:
            break
        if opcode == Opcode.CHUNK:
            (end_ns,) = struct.unpack_from("<Q", data, offset + RECORD_START.size + 8)
            chunks.append((offset, length, end_ns))
        offset += RECORD_START.size + length
    from_log_ns = None if from_ns is None else from_ns + RECORDER_CLOCKS.wall_minus_mono_ns
    offset, length, _ = chunks[-1] if from_log_ns is None else next(c for c in chunks if c[2] >= from_log_ns)
    with path.open("r+b") as stream:
        stream.truncate(offset + RECORD_START.size + length // 2)


@dataclass
class MadeUpRun:
    """The run's behaviour, as times on the recorder's clock (None: it does not happen)."""

    case: FaultCase = OUTAGE
    slave_safe_ns: int | None = FAULT_START_NS + 55 * MS
    slave_back_ns: int | None = FAULT_END_NS + 20 * MS
    master_fading_ns: int | None = FAULT_START_NS + 55 * MS
    master_back_ns: int | None = FAULT_END_NS + 25 * MS
    lost_master_seq: int | None = None
    #: A master state that never left the master: neither the recorder nor the link emulator has it.
    unsent_master_seq: int | None = None
    #: The recorder also lost the link emulator's decision on the lost master state.
    lost_its_decision: bool = False
    #: The recorder missed the link emulator's first decisions in each direction (it subscribed late).
    first_decisions_lost: int = 0
    stall: tuple[int, int] | None = None  # a slave stretch in safe, away from the fault
    slave_clock_ahead_ns: int = 0
    #: A station's clock steps by ``step_ns`` at ``at_ns``: (station, at_ns, step_ns).
    clock_step: tuple[str, int, int] | None = None
    #: When the killed station's new process is back in running (None: it waits for its peer for ever).
    restarted_running_ns: int | None = None
    #: Whether the killed station's new process publishes at all.
    restart_heard: bool = True
    #: The killed recorder's file is cut mid-way through the chunk holding the first message at or after
    #: this (None: through its last chunk, the one it was writing when it died).
    lost_from_ns: int | None = None
    #: The processes' logs under ``logs/``, by name.
    logs: dict[str, str] = field(default_factory=dict)
    #: The stations' journals, written when the recorder is killed, are left for the judge.
    journals_kept: bool = True
    end_ns: int = END_NS
    failure: str | None = None
    master_positions_m: dict[int, float] = field(default_factory=dict)
    #: What the runner did when (RealtimeRun.events): the case's actions.
    events: list[tuple[int, str]] = field(init=False)

    def __post_init__(self) -> None:
        self.events = _played(self.case)

    def transitions(self, station: str, restarted: bool = False) -> list[tuple[int, str]]:
        """The state changes of the station's first process, or of its restarted one."""
        if restarted:
            running = self.restarted_running_ns
            return [] if running is None else [(running, "waiting -> running: met")]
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
        ahead = self.slave_clock_ahead_ns if station == "slave" else 0
        if self.clock_step is not None and self.clock_step[0] == station and at_ns >= self.clock_step[1]:
            ahead += self.clock_step[2]
        return ahead

    def _process(self, station: str, k: int) -> tuple[int, int] | None:
        """The epoch and first tick of the station's process that publishes at tick ``k`` (None: dead)."""
        if station != self.case.killed or ORIGIN_NS + k * PERIOD_NS < self.events[0][0]:
            return EPOCHS[station], 0
        first = -(-(self.events[-1][0] + STARTUP_NS - ORIGIN_NS) // PERIOD_NS)  # killed, then restarted
        return (RESTARTED_EPOCHS[station], first) if k >= first and self.restart_heard else None

    def write(self, path: Path) -> Path:
        decisions = {"master_to_slave": 0, "slave_to_master": 0}
        # A killed recorder records nothing from its death on; the stations' journals (kept for such a
        # run only) go on to the end. The made-up send times are on the recorder's clock, as on one host.
        recorded_until_ns = self.events[0][0] if self.case.kills_recorder else self.end_ns
        now = [ORIGIN_NS]
        journals = {station: Journal(path.parent / "logs", "test", station, EPOCHS[station], lambda: now[0])
                    for station in STATIONS} if self.case.kills_recorder else {}
        with McapSink(path, paper(), mode="realtime", pair="test", timeline=RECORDER_CLOCKS) as sink:

            def send(station: str, stream: str, message: Message, at: int) -> None:
                if at < recorded_until_ns:
                    sink.write(f"teleop/test/{station}/{stream}", message, at)
                if station in journals:
                    journals[station].append(f"{station}/{stream}", message.seq, encode(message))

            for k, at in enumerate(range(ORIGIN_NS, self.end_ns, PERIOD_NS)):
                now[0] = at
                if at >= recorded_until_ns and not journals:
                    break
                processes = {station: self._process(station, k) for station in STATIONS}
                master, slave = processes["master"], processes["slave"]
                first_master = master is not None and master[0] == EPOCHS["master"]
                if master is not None and not (first_master and k in (self.lost_master_seq,
                                                                      self.unsent_master_seq)):
                    x = self.master_positions_m.get(k, 0.1)
                    send("master", "state", MasterState(
                        **envelope(k - master[1], at + self._ahead_ns("master", at), 0, master[0]),
                        position_m=x, velocity_m_per_s=0.0, operator_force_N=0.0,
                        feedback_force_N=0.0, reference_m=0.25, tick=k - master[1]), at)
                if slave is not None:
                    send("slave", "truth", SlaveTruth(
                        **envelope(k - slave[1], at + self._ahead_ns("slave", at), 0, slave[0]),
                        environment_force_N=0.0, slave_position_m=0.1, slave_velocity_m_per_s=0.0,
                        instantaneous_estimate_N=0.0, held_estimate_N=0.0, phase=2, estimate_error_N=0.0,
                        tracking_error_m=0.0), at)
                if at >= recorded_until_ns:
                    continue  # the emulator's decisions and the Status: only what the recorder got
                sent_in_outage = self.case is OUTAGE and FAULT_START_NS <= at < FAULT_END_NS
                for direction, sender in (("master_to_slave", master), ("slave_to_master", slave)):
                    if sender is None:
                        continue  # a dead station sends nothing, so the emulator decides nothing
                    to_slave = direction == "master_to_slave"
                    if to_slave and first_master and k == self.unsent_master_seq:
                        continue  # the emulator never saw it, so it decided nothing
                    decision = decisions[direction]
                    decisions[direction] += 1
                    if decision < self.first_decisions_lost:
                        continue
                    if to_slave and first_master and k == self.lost_master_seq and self.lost_its_decision:
                        continue
                    sink.write(f"teleop/test/link/{direction}", LinkDecision(
                        **envelope(decision, at, 0), direction=direction, message_seq=k - sender[1],
                        sent=Time.from_ns(at),
                        delivered=Time.from_ns(-1 if sent_in_outage else at + LATENCY_NS),
                        dropped=sent_in_outage, reason="outage" if sent_in_outage else ""), at)
                for station, process in processes.items():
                    if process is None or (k - process[1]) % 10:
                        continue  # Status at 10 Hz, listing the changes its process made by then
                    restarted = process[0] != EPOCHS[station]
                    listed = [f"{t + self._ahead_ns(station, t)} {change}"
                              for t, change in self.transitions(station, restarted) if t <= at]
                    sink.write(f"teleop/test/{station}/status", _status(
                        station, process[0], (k - process[1]) // 10, at, listed[-8:],
                        self._ahead_ns(station, at)), at)
        for journal in journals.values():
            journal.close()
            if not self.journals_kept:
                journal.path.unlink()
        if self.case.kills_recorder:
            _cut_off(path, self.lost_from_ns)
        return path

    def verdict(self, out: Path) -> dict[str, bool]:
        (out / "logs").mkdir(parents=True, exist_ok=True)
        for name, text in self.logs.items():
            (out / "logs" / f"{name}.log").write_text(text)
        recording = self.write(out / "recording.mcap")
        run = RealtimeRun(recording=recording, failure=self.failure, events=self.events,
                          journals=out / "logs")
        checks, _ = judge(self.case, paper(), gather(recording), run)
        return {c.name: c.passed for c in checks}


def killed_run(case: FaultCase, back_after_restart_s: float | None = 1.0,
               entry_ms: float = WATCHDOG_MS + 5.0) -> MadeUpRun:
    """A run of a kill case.

    The killed station's new process is back in running ``back_after_restart_s`` after the runner
    restarted it (None: never). The other station, cut off from it, leaves running ``entry_ms`` after its
    last input (the watchdog, noticed on a later tick) and is back 20 ms after its peer.
    """
    run = MadeUpRun(case=case, slave_safe_ns=None, slave_back_ns=None, master_fading_ns=None,
                    master_back_ns=None)
    (killed_ns, _), (restarted_ns, _) = run.events[0], run.events[-1]
    if back_after_restart_s is not None:
        run.restarted_running_ns = restarted_ns + round(back_after_restart_s * 1e9)
    left_ns = _last_input_ns(killed_ns) + round(entry_ms * MS)
    back_ns = None if run.restarted_running_ns is None else run.restarted_running_ns + 20 * MS
    if case.killed == "master":
        run.slave_safe_ns, run.slave_back_ns = left_ns, back_ns
    else:
        run.master_fading_ns, run.master_back_ns = left_ns, back_ns
    run.end_ns = restarted_ns + round((case.recovery_s + 1.5) * 1e9)  # room for a restart past the bound
    return run


def recorder_run(failure: str | None = RECORDER_DIED, lost_from_ns: int | None = None,
                 journals_kept: bool = True) -> MadeUpRun:
    """A run of ``kill_recorder``: the stations stay running; the recorder's file is cut off at its death."""
    return MadeUpRun(case=KILL_RECORDER, slave_safe_ns=None, slave_back_ns=None, master_fading_ns=None,
                     master_back_ns=None, failure=failure, lost_from_ns=lost_from_ns,
                     journals_kept=journals_kept)


def stepped_run(case: FaultCase, back_after_fault_s: float, log: str) -> MadeUpRun:
    """A run of a clock-step case.

    The stepped station's clock steps 1 ms after the runner's signal (its Status ``mono_ns`` and its
    transition stamps jump by ``step_ms``); it leaves running 5 ms later (its inputs suddenly look a
    second old, or from the future) and is back ``back_after_fault_s`` after the signal. The other
    station stays running. ``log`` is the stepped station's log.
    """
    run = MadeUpRun(case=case, slave_safe_ns=None, slave_back_ns=None, master_fading_ns=None,
                    master_back_ns=None, logs={cast(str, case.step): log})
    signalled_ns = run.events[0][0]
    step_ns = signalled_ns + MS
    run.clock_step = (cast(str, case.step), step_ns, round(case.step_ms * MS))
    left_ns, back_ns = step_ns + 5 * MS, signalled_ns + round(back_after_fault_s * 1e9)
    if case.step == "master":
        run.master_fading_ns, run.master_back_ns = left_ns, back_ns
    else:
        run.slave_safe_ns, run.slave_back_ns = left_ns, back_ns
    return run


def step_logged(case: FaultCase, capfd: pytest.CaptureFixture[str]) -> str:
    """What the stepped station writes to its log on SIGUSR1: runtime.station's own words.

    The station is given ``--clock-step-ms`` as the runner formats it (``run_case``).
    """
    station = SimpleNamespace(name=case.step, pair="test", _offset_ns=0,
                              options=SimpleNamespace(clock_step_ms=float(f"{case.step_ms:g}")))
    Station._step_clock(cast(Station, station), signal.SIGUSR1, None)
    assert station._offset_ns == round(case.step_ms * MS)  # the step it logs is the one it takes
    return capfd.readouterr().err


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
    # Placed by the message before it: seq 99, received 99 periods after the recording's first message.
    assert gaps.where == [f"master/state (epoch {EPOCHS['master']}): 1 missing, 0 repeated, 0 dropped by "
                          f"the sender, of {FAULT_START_NS // PERIOD_NS - ORIGIN_NS // PERIOD_NS} "
                          f"(seq 100 after {99 * PERIOD_NS / 1e9:.3f} s)"]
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


def test_a_recording_without_the_emulators_first_decision_cannot_place_a_link_fault(tmp_path: Path) -> None:
    # The next decision recorded would place the fault late by as much as was missed, and then judge the
    # stations' safe entries against the wrong instant.
    evidence = gather(MadeUpRun(first_decisions_lost=12).write(tmp_path / "recording.mcap"))
    assert evidence.link_origin_ns() is None
    assert MadeUpRun(first_decisions_lost=12).verdict(tmp_path / "again") == {
        "stable": True, "injected": True, "fault located": False}


def test_a_change_stamped_just_before_a_clock_step_stays_between_its_two_status_messages(
        tmp_path: Path) -> None:
    # The slave goes safe at 2.555 s, its clock steps 1 s forward at 2.560 s, and the first Status to list
    # the change comes at 2.6 s, stamped on the stepped clock. Moved by that Status's offset, the change
    # would land a second early; it happened after the previous Status (2.5 s) and before this one.
    safe_ns = FAULT_START_NS + 55 * MS
    run = MadeUpRun(slave_safe_ns=safe_ns, clock_step=("slave", FAULT_START_NS + 60 * MS, 1000 * MS))
    evidence = gather(run.write(tmp_path / "recording.mcap"))
    placed = next(t.at_ns for t in evidence.transitions["slave"] if t.new == "safe")
    assert FAULT_START_NS <= placed <= FAULT_START_NS + 100 * MS


def test_changes_listed_by_one_status_across_a_backward_clock_step_keep_their_order(tmp_path: Path) -> None:
    # The slave goes safe at 2.555 s, its clock steps 1 s back at 2.560 s, it is back in running at 2.580 s;
    # the Status at 2.6 s lists both changes (in the order they happened). Moved by that Status's offset,
    # the first would land a second late; clamped to the Status, it still comes after the second, and the
    # stretch out of running would never end.
    safe_ns, back_ns = FAULT_START_NS + 55 * MS, FAULT_START_NS + 80 * MS
    run = MadeUpRun(slave_safe_ns=safe_ns, slave_back_ns=back_ns,
                    clock_step=("slave", FAULT_START_NS + 60 * MS, -1000 * MS))
    evidence = gather(run.write(tmp_path / "recording.mcap"))
    assert [t.new for t in evidence.transitions["slave"]] == ["running", "safe", "running"]
    (stretch,) = evidence.excursions("slave")
    assert FAULT_START_NS <= stretch.start_ns <= back_ns and stretch.end_ns == back_ns


# -- a killed and restarted station ----------------------------------------------------------------


def _passing_kill(case: FaultCase) -> dict[str, bool]:
    cut_off = "slave" if case.killed == "master" else "master"  # the station whose input the kill stops
    return {"stable": True, "injected": True, "recording": True, f"{cut_off} safe entry": True,
            "recovery": True, "no other stretch": True}


@pytest.mark.parametrize("case", KILLS, ids=lambda c: c.name)
def test_a_killed_station_whose_new_process_runs_within_the_bound_passes(tmp_path: Path,
                                                                         case: FaultCase) -> None:
    run = killed_run(case)
    assert run.verdict(tmp_path) == _passing_kill(case)
    # The new process (a new epoch, its sequence numbers from 0 again) is neither a gap nor a repeat.
    evidence = gather(tmp_path / "recording.mcap")
    epochs = {epoch for stream, epoch in evidence.received if stream == f"{case.killed}/status"}
    assert epochs == {EPOCHS[str(case.killed)], RESTARTED_EPOCHS[str(case.killed)]}
    gaps = evidence.gaps(run.end_ns)
    assert (gaps.missing, gaps.repeated) == (0, 0)


@pytest.mark.parametrize("case", KILLS, ids=lambda c: c.name)
@pytest.mark.parametrize("beyond_s", [0.5, None], ids=["late", "never"])
def test_a_killed_station_back_after_the_bound_or_never_fails_recovery_only(
        tmp_path: Path, case: FaultCase, beyond_s: float | None) -> None:
    # The bound counts from the restart, the fault's last action.
    back_after_restart_s = None if beyond_s is None else case.recovery_s + beyond_s
    verdict = killed_run(case, back_after_restart_s).verdict(tmp_path)
    assert verdict == {**_passing_kill(case), "recovery": False}


@pytest.mark.parametrize("case", KILLS, ids=lambda c: c.name)
@pytest.mark.parametrize("entry_ms, passes", [(WATCHDOG_MS + ENTRY_SLACK_MS - 1.0, True),
                                              (WATCHDOG_MS + ENTRY_SLACK_MS + 5.0, False)])
def test_the_cut_off_station_enters_its_safe_state_in_time_from_its_last_input(
        tmp_path: Path, case: FaultCase, entry_ms: float, passes: bool) -> None:
    cut_off = "slave" if case.killed == "master" else "master"
    verdict = killed_run(case, entry_ms=entry_ms).verdict(tmp_path)
    assert verdict == {**_passing_kill(case), f"{cut_off} safe entry": passes}


@pytest.mark.parametrize("case", KILLS, ids=lambda c: c.name)
def test_a_restart_that_no_new_process_answers_fails_injected_and_recovery(tmp_path: Path,
                                                                           case: FaultCase) -> None:
    # The runner says it restarted the station, but nothing of a new process ever reached the recorder.
    run = killed_run(case, back_after_restart_s=None)
    run.restart_heard = False
    assert run.verdict(tmp_path) == {**_passing_kill(case), "injected": False, "recovery": False}


def test_a_long_stall_after_a_killed_station_is_back_is_not_the_fault_s(tmp_path: Path) -> None:
    # The restarted master is back 1 s after its restart and the slave 20 ms later; 1 s after that, well
    # within the kill's 5 s bound, a stall of the machine holds the slave for 1 s. That is not the kill's
    # recovery, which was over: it is another stretch, and longer than STALL_S.
    case = next(c for c in KILLS if c.killed == "master")
    run = killed_run(case)
    assert run.restarted_running_ns is not None
    stall_ns = run.restarted_running_ns + 1_000 * MS
    run.stall = (stall_ns, stall_ns + 1_000 * MS)
    assert run.stall[1] < run.events[-1][0] + case.recovery_s * 1e9 and STALL_S < 1.0
    assert run.verdict(tmp_path) == {**_passing_kill(case), "no other stretch": False}


def test_a_runner_fault_without_events_cannot_be_located(tmp_path: Path) -> None:
    # The kill happened, but the runner's events say nothing of it: the fault cannot be placed, and
    # nothing shows that it was injected.
    recording = killed_run(KILLS[0]).write(tmp_path / "recording.mcap")
    checks, _ = judge(KILLS[0], paper(), gather(recording), RealtimeRun(recording=recording))
    assert {c.name: c.passed for c in checks} == {"stable": True, "injected": False, "fault located": False}


@pytest.mark.parametrize("case", KILLS, ids=lambda c: c.name)
def test_a_short_stall_that_the_kill_cuts_short_is_not_a_long_stretch(tmp_path: Path,
                                                                       case: FaultCase) -> None:
    # The killed station had left running (a stall of the machine tripped its watchdog) 150 ms before the
    # kill, as its last Status (100 ms before the kill) says; its process died in that state. The stretch
    # lasted until the death, far less than STALL_S, not until the new process runs 1.5 s later.
    run = killed_run(case)
    left_ns = run.events[0][0] - 150 * MS
    assert run.events[0][0] - left_ns < STALL_S * 1e9
    if case.killed == "master":
        run.master_fading_ns = left_ns
    else:
        run.slave_safe_ns = left_ns
    assert run.verdict(tmp_path) == _passing_kill(case)


# -- the killed recorder -----------------------------------------------------------------------------

PASSING_RECORDER = {"stable": True, "injected": True, "run failed, naming the recorder": True,
                    "cut-off file read": True, "recording": True, "salvage": True}


def test_a_recorder_killed_while_writing_a_chunk_passes_and_its_file_is_salvaged(tmp_path: Path) -> None:
    # The chunk the recorder was writing is lost: at most one chunk span (a chunk is closed at most
    # FLUSH_INTERVAL_NS after its first message) and a tick or two, within FLUSH_LOSS_S.
    assert FLUSH_INTERVAL_NS + 2 * PERIOD_NS <= FLUSH_LOSS_S * 1e9
    assert recorder_run().verdict(tmp_path) == PASSING_RECORDER
    evidence = gather(tmp_path / "recording.mcap")
    assert evidence.truncated
    killed_ns = _played(KILL_RECORDER)[0][0]
    assert 0 < killed_ns - evidence.last_ns <= FLUSH_LOSS_S * 1e9
    # The judge salvaged it for real, with the stations' journals: a complete file next to the run, that
    # the standard reader opens, with every state and truth the stations sent to the run's end.
    with (tmp_path / "salvaged.mcap").open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        seqs: dict[str, list[int]] = {}
        for _, channel, message in reader.iter_messages():
            seqs.setdefault(channel.topic, []).append(message.sequence)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == sum(map(len, seqs.values())) > evidence.messages
    ticks = (END_NS - ORIGIN_NS) // PERIOD_NS
    for stream in ("master/state", "slave/truth"):
        assert sorted(seqs[f"teleop/test/{stream}"]) == list(range(ticks))


def test_a_killed_recorder_s_file_salvaged_without_the_journals_fails_salvage(tmp_path: Path) -> None:
    assert recorder_run(journals_kept=False).verdict(tmp_path) == {**PASSING_RECORDER, "salvage": False}


@pytest.mark.parametrize("failure", [None, "the master did not finish within duration_s + 30 s"],
                         ids=["no failure", "another failure"])
def test_a_run_whose_failure_does_not_name_the_recorder_fails_that_check_only(tmp_path: Path,
                                                                              failure: str | None) -> None:
    verdict = recorder_run(failure=failure).verdict(tmp_path)
    assert verdict == {**PASSING_RECORDER, "run failed, naming the recorder": False}


def test_another_process_s_death_whose_log_mentions_the_recorder_does_not_name_it(tmp_path: Path) -> None:
    # The runner names the process that failed on the first line; the lines after it are that process's
    # log (RunProcesses.failed). Here the master died, and its last words mention the recorder.
    failure = ("the master died (exit code 1):\n"
               "    teleop-master[test]: cannot publish to tcp/127.0.0.1:7447 (the recorder's endpoint)")
    verdict = recorder_run(failure=failure).verdict(tmp_path)
    assert verdict == {**PASSING_RECORDER, "run failed, naming the recorder": False}


def test_a_recording_that_lost_more_than_the_flush_loss_before_the_kill_fails_the_recording(
        tmp_path: Path) -> None:
    # The file loses everything from the chunk that holds the message FLUSH_LOSS_S before the kill on.
    killed_ns = _played(KILL_RECORDER)[0][0]
    run = recorder_run(lost_from_ns=killed_ns - round(FLUSH_LOSS_S * 1e9))
    assert run.verdict(tmp_path) == {**PASSING_RECORDER, "recording": False}
    assert killed_ns - gather(tmp_path / "recording.mcap").last_ns > FLUSH_LOSS_S * 1e9


def test_a_salvage_that_cannot_write_its_file_fails_salvage_only(tmp_path: Path) -> None:
    (tmp_path / "salvaged.mcap").mkdir()  # in the way of the salvaged file
    assert recorder_run().verdict(tmp_path) == {**PASSING_RECORDER, "salvage": False}


# -- a station's clock steps -----------------------------------------------------------------------

PASSING_STEP = {"stable": True, "injected": True, "recording": True, "recovery": True,
                "no other stretch": True}


@pytest.mark.parametrize("case", CLOCK_STEPS, ids=lambda c: c.name)
def test_a_station_whose_clock_steps_and_that_is_back_in_time_passes(
        tmp_path: Path, case: FaultCase, capfd: pytest.CaptureFixture[str]) -> None:
    run = stepped_run(case, case.recovery_s / 2, step_logged(case, capfd))
    assert run.verdict(tmp_path) == PASSING_STEP
    # The made-up run does step the station's clock: its Status stamps jump by step_ms, once.
    offsets = {r.message.mono_ns - (r.log_time_ns - RECORDER_CLOCKS.wall_minus_mono_ns)
               for r in RecordingScan(tmp_path / "recording.mcap")
               if isinstance(r.message, Status) and r.message.station == case.step}
    assert offsets == {0, round(case.step_ms * MS)}
    # Its changes, stamped on the stepped clock, are placed on the recorder's: out of running just after
    # the signal, back when it came back.
    evidence = gather(tmp_path / "recording.mcap")
    assert run.clock_step is not None
    (stretch,) = evidence.excursions(str(case.step))
    assert (stretch.start_ns, stretch.end_ns) == (run.clock_step[1] + 5 * MS,
                                                  run.events[0][0] + round(case.recovery_s / 2 * 1e9))


@pytest.mark.parametrize("case", CLOCK_STEPS, ids=lambda c: c.name)
def test_a_stepped_station_back_after_the_bound_fails_recovery_only(
        tmp_path: Path, case: FaultCase, capfd: pytest.CaptureFixture[str]) -> None:
    run = stepped_run(case, case.recovery_s + 0.1, step_logged(case, capfd))
    assert run.verdict(tmp_path) == {**PASSING_STEP, "recovery": False}


@pytest.mark.parametrize("case", CLOCK_STEPS, ids=lambda c: c.name)
def test_a_run_whose_station_log_does_not_show_the_step_fails_injected_only(tmp_path: Path,
                                                                            case: FaultCase) -> None:
    # The station says nothing of a step (e.g. it was not given --clock-step-ms): the stretch out of
    # running is there, but nothing shows that the fault was injected.
    run = stepped_run(case, case.recovery_s / 2, f"teleop-{case.step}[test]: running\n")
    assert run.verdict(tmp_path) == {**PASSING_STEP, "injected": False}


def test_a_status_merged_from_a_journal_at_the_files_end_is_read_where_it_was_received(
        tmp_path: Path) -> None:
    # The recorder missed the Status that first listed a change and took it from the journal when it
    # stopped: it sits after every other message in the file, but its change happened before the next
    # Status, and the newest Status of the process is the one with the highest seq.
    second = 1_000_000_000
    entry = f"{int(1.5 * second)} running -> safe: no master state for 50 ms"
    path = tmp_path / "recording.mcap"
    with McapSink(path, paper(), mode="realtime", pair="test", timeline=ReceiptTimeline(0)) as sink:
        topic = "teleop/test/slave/status"
        sink.write_many([(topic, _status("slave", "5", 0, 1 * second, [], 0), 1 * second),
                         (topic, _status("slave", "5", 2, 3 * second, [entry], 0), 3 * second)])
        sink.write_many([(topic, _status("slave", "5", 1, 2 * second, [entry], 0), 2 * second)])
    evidence = gather(path)
    assert [(t.at_ns, t.new) for t in evidence.transitions["slave"]] == [(int(1.5 * second), "safe")]
    assert evidence.last_status["slave"].seq == 2
