"""Judging a fault case from its recording and from what the runner did.

A case must pass every criterion that applies to it:

``stable``
    no position became non-finite or left the scenario's ``limits.position_bound_m``;
``safe entry``
    a station whose input the fault cuts off leaves ``running`` (the slave for ``safe``, the master for
    ``fading``) within ``safety.watchdog_ms`` + :data:`ENTRY_SLACK_MS` of the last input it received;
``recovery``
    every stretch out of ``running`` that starts during the fault (within the case's bound after it,
    and for a kill before the restarted process is back in ``running`` and its peer has had a watchdog
    and :data:`ENTRY_SLACK_MS` to see it) ends within the case's bound after the fault ends, with a
    killed station's restarted process back in ``running`` too; any other stretch (a stall of the
    machine tripping a watchdog) is shorter than :data:`scenarios.faults.cases.STALL_S`;
``recording``
    every message of every station stream recorded before the fault is there exactly once (no gap in
    its sequence numbers); for the recorder's own death, at most :data:`FLUSH_LOSS_S` before it is
    missing, the cut-off file is read and ``salvage`` turns it into one the standard reader opens;
``injected``
    the fault visibly happened (drops, duplicates or reorderings in the link's decisions, the
    rejections they cause, the restarted station's new epoch, the clock step in the station's log).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader

from common.config import Scenario
from scenarios.faults.cases import STALL_S, FaultCase
from scenarios.faults.evidence import RUNNING, STATIONS, Evidence, gather
from scenarios.realtime import RealtimeRun
from scenarios.recording.reader import RecordingError
from scenarios.recording.salvage import salvage, salvaged_path

#: The safe entry may exceed the watchdog by this much: the tick it is noticed on, the loop's wake-up,
#: the emulator's release and a short stall of the VM.
ENTRY_SLACK_MS = 20.0
#: How much of a killed recorder's last moments may be lost: it closes a chunk every 100 ms, plus the
#: time its last chunk may take to be written.
FLUSH_LOSS_S = 0.15


@dataclass(frozen=True)
class Check:
    """One criterion of one case."""

    name: str
    passed: bool
    detail: str


@dataclass
class CaseResult:
    """The verdict on one case, with its figures."""

    case: FaultCase
    checks: list[Check]
    figures: dict[str, Any]
    out: Path
    failure: str | None

    @property
    def passed(self) -> bool:
        """Whether every check passed."""
        return all(c.passed for c in self.checks)


def _fault_span_ns(case: FaultCase, evidence: Evidence, run: RealtimeRun) -> tuple[int, int] | None:
    """Where the fault acted, on CLOCK_MONOTONIC."""
    if case.link_window is not None:
        origin = evidence.link_origin_ns()
        if origin is None:
            return None
        return origin + round(case.link_window[0] * 1e9), origin + round(case.link_window[1] * 1e9)
    if not run.events:
        return None
    return run.events[0][0], run.events[-1][0]


def judge(case: FaultCase, scenario: Scenario, evidence: Evidence,
          run: RealtimeRun) -> tuple[list[Check], dict[str, Any]]:
    """The checks of one case (see the module docstring) and its figures.

    Parameters
    ----------
    case : FaultCase
        The case.
    scenario : Scenario
        The scenario it ran.
    evidence : Evidence
        What its recording shows.
    run : RealtimeRun
        What the runner did and saw; a recording it salvages goes beside ``run.recording``.

    Returns
    -------
    (list of Check, dict)
        The checks, and the figures for the table.
    """
    checks: list[Check] = []
    figures: dict[str, Any] = {"max_abs_position_m": evidence.max_abs_position_m,
                               "deadline_misses": sum(evidence.deadline_misses.values()),
                               "messages": evidence.messages}
    bound = scenario.limits.position_bound_m
    checks.append(Check("stable", evidence.finite and evidence.max_abs_position_m < bound,
                        f"max |x| = {evidence.max_abs_position_m:.3g} m (bound {bound:g} m)"
                        + ("" if evidence.finite else ", a position was not finite")))
    injected, how = case.injected(evidence, run)
    checks.append(Check("injected", injected, how))
    span = _fault_span_ns(case, evidence, run)
    if span is None:
        checks.append(Check("fault located", False, "no runner events, or not the link emulator's first "
                                                    "decision on the master's states, to place the fault by"))
        return checks, figures
    start_ns, end_ns = span
    if case.kills_recorder:
        checks.extend(_recorder_checks(evidence, run, start_ns, figures))
        return checks, figures
    gaps = evidence.gaps(start_ns)
    figures["lost_before_fault"], figures["sender_dropped"] = gaps.missing, gaps.sender_dropped
    figures["recovered_from_journals"] = evidence.recovered_from_journals
    checks.append(Check("recording", not gaps.missing and not gaps.repeated,
                        f"{gaps.missing} missing, {gaps.repeated} repeated before the fault "
                        f"({gaps.sender_dropped} never left their sender; "
                        f"{evidence.recovered_from_journals} in the run recovered from the stations' "
                        "journals)"
                        + (": " + "; ".join(gaps.where[:3]) if gaps.where else "")))
    if run.failure:
        checks.append(Check("run", False, run.failure.splitlines()[0]))
    watchdog_ms = scenario.safety.watchdog_ms
    entries = []
    for direction in case.cuts:
        station = "slave" if direction == "master_to_slave" else "master"
        last_in = evidence.last_delivered_ns(direction, start_ns)
        left = next((x for x in evidence.excursions(station) if x.start_ns >= start_ns - 1_000_000), None)
        if last_in is None or left is None:
            checks.append(Check(f"{station} safe entry", False, f"the {station} never left running"))
            continue
        entry_ms = (left.start_ns - last_in) / 1e6
        entries.append(entry_ms)
        checks.append(Check(f"{station} safe entry", entry_ms <= watchdog_ms + ENTRY_SLACK_MS,
                            f"{left.state} {entry_ms:.1f} ms after its last input "
                            f"(bound {watchdog_ms:g} + {ENTRY_SLACK_MS:g} ms)"))
    figures["safe_entry_ms"] = max(entries) if entries else None
    checks.extend(_recovery_checks(case, evidence, start_ns, end_ns, watchdog_ms, figures))
    return checks, figures


def _recovery_checks(case: FaultCase, evidence: Evidence, start_ns: int, end_ns: int, watchdog_ms: float,
                     figures: dict[str, Any]) -> list[Check]:
    limit_ns = end_ns + round(case.recovery_s * 1e9)
    # The killed station's death leaves no state change; its new process's first run ends it.
    restarted = None if case.killed is None else next(
        (c.at_ns for c in evidence.transitions[case.killed] if c.at_ns > start_ns and c.new == RUNNING), None)
    # A stretch is the fault's if it starts while the fault acts, or (a kill) before the restarted
    # station is back and its peer has had a watchdog's time to see it; one after that is another.
    fault_until_ns = limit_ns if restarted is None else min(
        limit_ns, restarted + round((watchdog_ms + ENTRY_SLACK_MS) * 1e6))
    late: list[str] = []
    stalls: list[str] = []
    back_ns = [end_ns]
    for station in STATIONS:
        for stretch in evidence.excursions(station):
            if stretch.start_ns >= evidence.master_last_ns:
                continue  # the run's end: the master stopped first
            if start_ns - 1_000_000 <= stretch.start_ns <= fault_until_ns:  # the fault's
                if stretch.end_ns is None or stretch.end_ns > limit_ns:
                    late.append(f"{station} {stretch.state} from {(stretch.start_ns - start_ns) / 1e9:.2f} s "
                                f"into the fault, {_ended(stretch.end_ns, end_ns)}")
                else:
                    back_ns.append(stretch.end_ns)
                continue
            length_s = stretch.length_ns(evidence.master_last_ns) / 1e9
            if length_s >= STALL_S:
                stalls.append(f"{station} {stretch.state} for {length_s:.2f} s")
    if case.killed is not None:
        if restarted is None or restarted > limit_ns:
            late.append(f"the restarted {case.killed} {_ended(restarted, end_ns)}")
        else:
            back_ns.append(restarted)
    figures["recovery_ms"] = None if late else (max(back_ns) - end_ns) / 1e6
    bound = f"(bound {case.recovery_s * 1e3:.0f} ms after the fault)"
    return [
        Check("recovery", not late, "; ".join(late) + f" {bound}" if late
              else f"both back in running {figures['recovery_ms']:.0f} ms after the fault {bound}"),
        Check("no other stretch", not stalls,
              "; ".join(stalls) or f"every other stretch out of running under {STALL_S:g} s"),
    ]


def _ended(at_ns: int | None, end_ns: int) -> str:
    return "never back in running" if at_ns is None else \
        f"back in running {(at_ns - end_ns) / 1e9:.2f} s after the fault"


def _recorder_checks(evidence: Evidence, run: RealtimeRun, killed_ns: int,
                     figures: dict[str, Any]) -> list[Check]:
    # The runner names the failed process on the first line; the lines after it are that process's log.
    named = run.failure is not None and "recorder" in run.failure.splitlines()[0]
    checks = [Check("run failed, naming the recorder", named,
                    (run.failure or "the run did not fail").splitlines()[0])]
    checks.append(Check("cut-off file read", evidence.truncated and evidence.messages > 0,
                        f"{evidence.messages} messages read; "
                        + (evidence.problem or "the file was complete (the recorder finished it?)")))
    lost_s = (killed_ns - evidence.last_ns) / 1e9
    figures["recording_lost_s"] = lost_s
    gaps = evidence.gaps(evidence.last_ns + 1)
    figures["lost_before_fault"], figures["sender_dropped"] = gaps.missing, gaps.sender_dropped
    checks.append(Check("recording", lost_s <= FLUSH_LOSS_S and not gaps.missing and not gaps.repeated,
                        f"the last {lost_s * 1e3:.0f} ms before the kill lost "
                        f"(bound {FLUSH_LOSS_S * 1e3:.0f} ms); {gaps.missing} missing, {gaps.repeated} "
                        f"repeated before that ({gaps.sender_dropped} never left their sender)"
                        + (": " + "; ".join(gaps.where[:3]) if gaps.where else "")))
    checks.append(_salvage_check(evidence, run, killed_ns, salvaged_path(run.recording), figures))
    return checks


def _salvage_check(evidence: Evidence, run: RealtimeRun, killed_ns: int, salvaged: Path,
                   figures: dict[str, Any]) -> Check:
    # The runner keeps the stations' journals when the recorder died: the salvaged file, with them,
    # must hold every message the stations sent, the time after the kill included.
    try:
        result = salvage(run.recording, salvaged, [] if run.journals is None else [run.journals])
        with salvaged.open("rb") as stream:
            count = sum(1 for _ in make_reader(stream).iter_messages())
        fixed = gather(salvaged)
    except (RecordingError, McapError, OSError, ValueError) as error:
        return Check("salvage", False, str(error))
    recovered = result.merged.total if result.merged is not None else 0
    figures["salvage_recovered_from_journals"] = recovered
    gaps = fixed.gaps(fixed.last_ns + 1)
    after_s = (fixed.master_last_ns - killed_ns) / 1e9
    ok = (count == evidence.messages + recovered and result.messages == evidence.messages
          and not gaps.missing and not gaps.repeated and after_s > 0)
    return Check("salvage", ok, f"{count} messages in the salvaged file, standard reader: {result.messages} "
                                f"copied, {recovered} from the stations' journals; {gaps.missing} missing, "
                                f"{gaps.repeated} repeated; the master's last state "
                                f"{after_s * 1e3:.0f} ms after the kill"
                                + (": " + "; ".join(gaps.where[:3]) if gaps.where else ""))
