"""``teleop-scenario faults``: a scripted suite of real-time fault scenarios, each with a verdict.

Each case runs the scenario (the paper example by default) for :data:`FAULT_RUN_S` on real processes,
as ``run --mode realtime`` does, with one fault injected about 2 s into the operation: through the link
emulator (outage, burst loss, a delay spike, a duplicate storm, reordering), by the runner (killing and
restarting a station, killing the recorder, a CPU hog on the second core) or by a station (a clock step,
signalled by the runner). Then its recording (:mod:`scenarios.fault_evidence`) is judged by:

``stable``
    no position became non-finite or left the scenario's ``limits.position_bound_m``;
``safe entry``
    a station whose input the fault cuts off leaves ``running`` (the slave for ``safe``, the master for
    ``fading``) within ``safety.watchdog_ms`` + :data:`ENTRY_SLACK_MS` of the last input it received;
``recovery``
    every stretch out of ``running`` that starts during the fault ends within the case's bound after
    the fault ends, with a killed station's restarted process back in ``running`` too; any other
    stretch (a stall of the machine tripping a watchdog) is shorter than :data:`STALL_S`;
``recording``
    every message of every station stream recorded before the fault is there exactly once (no gap in
    its sequence numbers); for the recorder's own death, at most :data:`FLUSH_LOSS_S` before it is
    missing, the cut-off file is read and ``salvage`` turns it into one the standard reader opens;
``injected``
    the fault visibly happened (drops, duplicates or reorderings in the link's decisions, the
    rejections they cause, the restarted station's new epoch, the clock step in the station's log).

It prints a table (``DIR/faults.json`` keeps every figure, ``DIR/<case>/`` every run) and exits 1 if a
case fails. ``--quick`` runs the subset :data:`QUICK` that CI runs.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.reader import make_reader

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenario, parse_override
from runtime.bad_input import bad_input
from runtime.signals import EXIT_INTERRUPTED
from scenarios.fault_evidence import RUNNING, STATIONS, Evidence, gather
from scenarios.realtime import RealtimeRun, TimedAction, run_realtime
from scenarios.recording import RecordingError, salvage

#: Length of every fault run (operation), seconds.
FAULT_RUN_S = 6.0
#: Where the faults start: link time (from the first master state the emulator sees) for link faults,
#: seconds after the master process was started for the runner's (the stations meet about 1 s in).
LINK_FAULT_AT_S = 2.5
PROCESS_FAULT_AT_S = 3.0
#: How long a killed station stays dead before it is restarted.
DEAD_S = 0.5
#: The safe entry may exceed the watchdog by this much: the tick it is noticed on, the loop's wake-up,
#: the emulator's release and a short stall of the VM.
ENTRY_SLACK_MS = 20.0
#: A stretch out of ``running`` that no fault explains must be shorter than this: the machine's own
#: stalls of 10 to 170 ms (DESIGN 4) trip the 50 ms watchdog now and then, and the stations ride
#: through them.
STALL_S = 0.5
#: How much of a killed recorder's last moments may be lost: it closes a chunk every 100 ms, plus the
#: time its last chunk may take to be written.
FLUSH_LOSS_S = 0.15
#: How long a restarted station may take to be back in ``running``: starting Python, importing numpy
#: and scipy and opening a zenoh session take about a second here, more on a loaded machine.
RESTART_RECOVERY_S = 5.0

DEFAULT_SCENARIO = Path(__file__).resolve().parent / "paper_example.toml"

PROG = "teleop-scenario"
EXIT_PASSED, EXIT_FAILED = 0, 1


def _both(setting: str) -> tuple[str, ...]:
    return tuple(f"link.{d}.{setting}" for d in ("master_to_slave", "slave_to_master"))


def _window(length_s: float) -> tuple[float, float]:
    return LINK_FAULT_AT_S, LINK_FAULT_AT_S + length_s


@dataclass(frozen=True)
class Check:
    """One criterion of one case."""

    name: str
    passed: bool
    detail: str


#: Whether (and how) a fault visibly happened, from a run's evidence.
Injected = Callable[[Evidence, RealtimeRun], tuple[bool, str]]


@dataclass(frozen=True)
class FaultCase:
    """One fault scenario and what it must show.

    ``link_window`` is where a link fault acts, in link seconds; a fault by the runner acts from its
    first action to its last. ``cuts`` names the link directions whose stream the fault stops: the
    station at the receiving end must leave ``running`` in time. ``killed`` is the station the fault
    kills and restarts, ``step`` the station whose clock it steps, by ``step_ms``.
    """

    name: str
    what: str
    overrides: tuple[str, ...] = ()
    link_window: tuple[float, float] | None = None
    actions: tuple[TimedAction, ...] = ()
    cuts: tuple[str, ...] = ()
    recovery_s: float = STALL_S
    killed: str | None = None
    step: str | None = None
    step_ms: float = 0.0
    kills_recorder: bool = False
    #: How the fault shows it happened: every case must say (a fault that did nothing passes the rest).
    injected: Injected = field(kw_only=True)


def _decisions(reason: str, least: int = 1) -> Injected:
    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        count = evidence.decision_counts.get(reason, 0)
        return count >= least, f"{count} link decisions '{reason}'"
    return seen


def _decisions_and_rejections(reason: str, rejection: str) -> Injected:
    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        count = evidence.decision_counts.get(reason, 0)
        refused = sum(evidence.rejected.get(s, {}).get(rejection, 0) for s in STATIONS)
        return count > 0 and refused > 0, \
            f"{count} link decisions '{reason}', {refused} refused as {rejection}"
    return seen


def _delayed(least_ms: float) -> Injected:
    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        late = sum(1 for deliveries in evidence.deliveries.values() for d in deliveries
                   if d.delivered_ns >= 0 and d.delivered_ns - d.sent_ns >= least_ms * 1e6)
        return late > 0, f"{late} control messages delayed by {least_ms:g} ms or more"
    return seen


def _events(*words: str) -> Injected:
    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        done = [what for _, what in run.events]
        return all(any(w in what for what in done) for w in words), "; ".join(done)
    return seen


def _restarted(station: str) -> Injected:
    """The runner killed and restarted the station, and a new process of it was heard after the kill."""
    runner_did = _events(f"killed the {station}", f"restarted the {station}")

    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        done, how = runner_did(evidence, run)
        killed_ns = next((at for at, what in run.events if f"killed the {station}" in what), None)
        new = killed_ns is not None and any(
            first_ns > killed_ns for first_ns, _ in evidence.epochs_heard(station).values())
        return done and new, how + (f"; a new {station} process was heard" if new
                                    else f"; no new {station} process was heard after the kill")
    return seen


def _stepped(station: str, step_ms: float) -> Injected:
    def seen(evidence: Evidence, run: RealtimeRun) -> tuple[bool, str]:
        log = run.recording.parent / "logs" / f"{station}.log"
        stepped = log.exists() and f"clock stepped by {step_ms:+g} ms" in log.read_text(errors="replace")
        return stepped, f"the {station}'s log {'shows' if stepped else 'does not show'} the step"
    return seen


def _kill_and_restart(station: str) -> tuple[TimedAction, ...]:
    # The restarted master runs what is left of the operation; the slave follows whoever is master.
    remaining_s = f"{max(1.0, FAULT_RUN_S - PROCESS_FAULT_AT_S - DEAD_S + 1.0):g}"
    restart: dict[str, str] = {"duration_s": remaining_s} if station == "master" else {}
    return (TimedAction(PROCESS_FAULT_AT_S, lambda run: run.kill(station)),
            TimedAction(PROCESS_FAULT_AT_S + DEAD_S, lambda run: run.restart(station, **restart)))


def _clock_step(name: str, what: str, station: str, step_ms: float) -> FaultCase:
    """A case in which one station's clock steps by ``step_ms``.

    The runner sends SIGUSR1 to the station, which was started with ``--clock-step-ms``.
    """
    signal_it = TimedAction(PROCESS_FAULT_AT_S, lambda run: run.send_signal(station, signal.SIGUSR1))
    return FaultCase(name, what, actions=(signal_it,), step=station, step_ms=step_ms, recovery_s=1.0,
                     injected=_stepped(station, step_ms))


CASES: tuple[FaultCase, ...] = (
    FaultCase(
        "outage", "link outage of 500 ms, both directions",
        overrides=tuple(f"{k}=[[{LINK_FAULT_AT_S}, 0.5]]" for k in _both("outages")),
        link_window=_window(0.5), cuts=("master_to_slave", "slave_to_master"), recovery_s=0.3,
        injected=_decisions("outage")),
    FaultCase(
        "burst_loss", "Gilbert-Elliott burst loss for 2 s (p = 0.02, r = 0.2: 9 % lost in bursts of 5)",
        overrides=tuple(f"{k}=[{{at_s = {LINK_FAULT_AT_S}, gilbert_elliott = {{p = 0.02, r = 0.2}}}}, "
                        f"{{at_s = {LINK_FAULT_AT_S + 2.0}, gilbert_elliott = {{p = 0.0}}}}]"
                        for k in _both("schedule")),
        link_window=_window(2.0), injected=_decisions("gilbert_elliott", least=20)),
    FaultCase(
        # Twice the paper example's stale_ms: a spike of exactly stale_ms would be refused as stale only by
        # the loopback's fraction of a millisecond.
        "delay_spike", "the delay jumps from 0 to 400 ms for 1 s, both directions",
        overrides=tuple(f"{k}=[{{at_s = {LINK_FAULT_AT_S}, delay_ms = 400.0}}, "
                        f"{{at_s = {LINK_FAULT_AT_S + 1.0}, delay_ms = 0.0}}]" for k in _both("schedule")),
        link_window=_window(1.0), cuts=("master_to_slave", "slave_to_master"), recovery_s=0.8,
        injected=_delayed(390.0)),
    FaultCase(
        "duplicate_storm", "every message sent twice for 1 s, both directions",
        overrides=tuple(f"{k}=[{{at_s = {LINK_FAULT_AT_S}, duplicate = 1.0}}, "
                        f"{{at_s = {LINK_FAULT_AT_S + 1.0}, duplicate = 0.0}}]" for k in _both("schedule")),
        link_window=_window(1.0), injected=_decisions_and_rejections("duplicate", "duplicate")),
    FaultCase(
        "reordering", "5 ms delay, a third of the messages sent ahead of the delayed ones, for 1 s",
        overrides=tuple(f"{k}=[{{at_s = {LINK_FAULT_AT_S}, delay_ms = 5.0, reorder = 0.33}}, "
                        f"{{at_s = {LINK_FAULT_AT_S + 1.0}, delay_ms = 0.0, reorder = 0.0}}]"
                        for k in _both("schedule")),
        link_window=_window(1.0), injected=_decisions_and_rejections("reordered", "out_of_order")),
    FaultCase(
        "kill_master", f"SIGKILL the master, restart it {DEAD_S:g} s later",
        actions=_kill_and_restart("master"), cuts=("master_to_slave",), recovery_s=RESTART_RECOVERY_S,
        killed="master", injected=_restarted("master")),
    FaultCase(
        "kill_slave", f"SIGKILL the slave, restart it {DEAD_S:g} s later",
        actions=_kill_and_restart("slave"), cuts=("slave_to_master",), recovery_s=RESTART_RECOVERY_S,
        killed="slave", injected=_restarted("slave")),
    FaultCase(
        "kill_recorder", "SIGKILL the recorder: the run fails, the recording up to it survives",
        actions=(TimedAction(PROCESS_FAULT_AT_S, lambda run: run.kill("recorder", expected=False)),),
        kills_recorder=True, injected=_events("killed the recorder")),
    FaultCase(
        "cpu_hog", "a process spinning on the second core for 2.5 s",
        actions=(TimedAction(PROCESS_FAULT_AT_S - 0.5, lambda run: run.start_hog(1)),
                 TimedAction(PROCESS_FAULT_AT_S + 2.0, lambda run: run.stop_hog())),
        injected=_events("started a CPU hog", "stopped the CPU hog")),
    _clock_step("clock_step_master", "the master's clock steps 1 s forward", "master", 1000.0),
    _clock_step("clock_step_slave", "the slave's clock steps 1 s back", "slave", -1000.0),
)

#: The subset CI runs (``--quick``): one fault of each kind.
QUICK = ("outage", "delay_spike", "kill_slave", "kill_recorder", "clock_step_master")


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


# -- judging -------------------------------------------------------------------------------------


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


def judge(case: FaultCase, scenario: Scenario, evidence: Evidence, run: RealtimeRun,
          out: Path) -> tuple[list[Check], dict[str, Any]]:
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
        What the runner did and saw.
    out : Path
        The run's directory, for the salvaged file (the stations' logs are read from beside the
        recording, in ``logs/``).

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
        checks.append(Check("fault located", False, "no link decisions or runner events to place the fault"))
        return checks, figures
    start_ns, end_ns = span
    if case.kills_recorder:
        checks.extend(_recorder_checks(evidence, run, start_ns, out, figures))
        return checks, figures
    gaps = evidence.gaps(start_ns)
    figures["lost_before_fault"], figures["sender_dropped"] = gaps.missing, gaps.sender_dropped
    checks.append(Check("recording", not gaps.missing and not gaps.repeated,
                        f"{gaps.missing} missing, {gaps.repeated} repeated before the fault "
                        f"({gaps.sender_dropped} never left their sender)"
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
    checks.extend(_recovery_checks(case, evidence, start_ns, end_ns, figures))
    return checks, figures


def _recovery_checks(case: FaultCase, evidence: Evidence, start_ns: int, end_ns: int,
                     figures: dict[str, Any]) -> list[Check]:
    limit_ns = end_ns + round(case.recovery_s * 1e9)
    late: list[str] = []
    stalls: list[str] = []
    back_ns = [end_ns]
    for station in STATIONS:
        for stretch in evidence.excursions(station):
            if stretch.start_ns >= evidence.master_last_ns:
                continue  # the run's end: the master stopped first
            if start_ns - 1_000_000 <= stretch.start_ns <= limit_ns:  # the fault's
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
        # The killed station's death leaves no state change; its new process's first run ends it.
        restarted = next((c.at_ns for c in evidence.transitions[case.killed]
                          if c.at_ns > start_ns and c.new == RUNNING), None)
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


def _recorder_checks(evidence: Evidence, run: RealtimeRun, killed_ns: int, out: Path,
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
    salvaged = out / "salvaged.mcap"
    try:
        copied = salvage(run.recording, salvaged)
        with salvaged.open("rb") as stream:
            reader = make_reader(stream)
            count = sum(1 for _ in reader.iter_messages())
        ok = count == evidence.messages == copied
        checks.append(Check("salvage", ok, f"{count} messages in the salvaged file, standard reader"))
    except (RecordingError, McapError, OSError, ValueError) as error:
        checks.append(Check("salvage", False, str(error)))
    return checks


# -- running ---------------------------------------------------------------------------------------


def run_case(case: FaultCase, scenario_file: Path, overrides: Sequence[str], out: Path) -> CaseResult:
    """Run one fault case and judge it.

    Parameters
    ----------
    case : FaultCase
        The case.
    scenario_file : Path
        The scenario it runs.
    overrides : sequence of str
        The user's ``--set`` overrides (the case's own and ``duration_s`` come after them).
    out : Path
        The case's directory.

    Returns
    -------
    CaseResult
        The verdict.

    Raises
    ------
    ConfigError
        When the scenario with the overrides is not valid.
    """
    everything = [*overrides, f"duration_s={FAULT_RUN_S}", *case.overrides]
    scenario = load_scenario(scenario_file, everything)
    out.mkdir(parents=True, exist_ok=True)
    station_args = {case.step: ["--clock-step-ms", f"{case.step_ms:g}"]} if case.step else {}
    run = run_realtime(scenario_file, everything, scenario, out, actions=case.actions,
                       station_args=station_args)
    if run.interrupted:
        raise KeyboardInterrupt
    try:
        evidence = gather(run.recording)
    except RecordingError as error:
        return CaseResult(case, [Check("recording", False, str(error))], {}, out, run.failure)
    checks, figures = judge(case, scenario, evidence, run, out)
    return CaseResult(case, checks, figures, out, run.failure)


def _cell(value: Any, unit: str) -> str:
    return "-" if value is None else f"{value:.0f} {unit}" if unit == "ms" else f"{value}"


def table(results: Sequence[CaseResult]) -> str:
    """The results as a text table, with every failed check spelled out below it.

    Parameters
    ----------
    results : sequence of CaseResult
        The verdicts.

    Returns
    -------
    str
        The table.
    """
    head = ("fault", "result", "safe entry", "recovery", "lost before", "sender drops", "max |x|", "misses")
    rows = [head]
    for r in results:
        f = r.figures
        rows.append((r.case.name, "pass" if r.passed else "FAIL",
                     "-" if f.get("safe_entry_ms") is None else f"{f['safe_entry_ms']:.1f} ms",
                     _cell(f.get("recovery_ms"), "ms"), _cell(f.get("lost_before_fault"), ""),
                     _cell(f.get("sender_dropped"), ""),
                     "-" if "max_abs_position_m" not in f else f"{f['max_abs_position_m']:.3f} m",
                     _cell(f.get("deadline_misses"), "")))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in results:
        for check in r.checks:
            if not check.passed:
                lines.append(f"  {r.case.name}: {check.name} failed: {check.detail}")
    return "\n".join(lines)


def _looks_like_a_file(name: str) -> bool:
    return name.endswith(".toml") or Path(name).is_file()


def _selection_problem(only: Sequence[str], quick: bool) -> str | None:
    """Why ``--only`` and ``--quick`` select no case to run (None when they select some)."""
    names = [c.name for c in CASES]
    unknown = [n for n in only if n not in names]
    if unknown:
        message = f"--only {', '.join(unknown)}: no such fault (see --list: {', '.join(names)})"
        files = [n for n in unknown if _looks_like_a_file(n)]
        if files:
            # --only takes one or more names, so argparse hands it the scenario file that follows.
            message += (f"; {files[0]} looks like the scenario FILE, which --only took as a case name: "
                        f"put FILE before --only, or after --, as in {PROG} faults FILE --only NAME ...")
        return message
    left_out = [n for n in only if n not in QUICK] if quick else []
    if left_out:
        # --quick keeps only the quick cases: a named case outside them would silently not run.
        empty = "selects no case" if len(left_out) == len(only) else f"would not run {', '.join(left_out)}"
        return (f"--only {', '.join(only)} with --quick {empty}: {', '.join(left_out)} "
                f"{'is' if len(left_out) == 1 else 'are'} not in the quick set ({', '.join(QUICK)}); "
                f"drop --quick to run {'it' if len(only) == 1 else 'all of them'}")
    return None


def _suite_keys(case: FaultCase) -> dict[str, str]:
    """The keys the suite sets for a case, each with why (a user's --set of one would be overridden)."""
    keys = {"duration_s": f"every case runs {FAULT_RUN_S:g} s, its fault at fixed times in it"}
    why = f"the {case.name} case sets it to inject its fault; --only can leave that case out"
    for override in case.overrides:
        keys[override.partition("=")[0].strip()] = why
    return keys


def _contains(value: Any, rest: Sequence[str]) -> bool:
    """Whether a table value (from ``--set link.master_to_slave={...}``) sets the key path ``rest``."""
    for segment in rest:
        if not isinstance(value, dict) or segment not in value:
            return False
        value = value[segment]
    return True


def _overrides_conflict(text: str, suite_key: str) -> bool:
    """Whether the user's ``--set`` text sets ``suite_key``, itself, a part of it or a table holding it."""
    user = text.partition("=")[0].strip().split(".")
    suite = suite_key.split(".")
    if user[: len(suite)] == suite:
        return True
    if suite[: len(user)] != user:
        return False
    try:
        _, value = parse_override(text)
    except ValueError:  # malformed: load_scenario says so
        return False
    return _contains(value, suite[len(user):])


def _overrides_problem(scenario_file: Path, overrides: Sequence[str],
                       chosen: Sequence[FaultCase]) -> str | None:
    """Why the user's ``--set`` overrides cannot be used with the chosen cases (None when they can).

    A key the suite sets itself is refused rather than silently overridden; the overrides are validated
    on their own first, so that an error names only what the user typed, then with each case's own.
    """
    for text in overrides:
        for case in chosen:
            for key, why in _suite_keys(case).items():
                if _overrides_conflict(text, key):
                    given = text.partition("=")[0].strip()
                    return f"--set {given}: the fault suite sets {key} itself ({why})"
    try:
        load_scenario(scenario_file, list(overrides))
    except ConfigError as error:
        return str(error)
    source = f"{scenario_file}" + (f" (with --set {' --set '.join(overrides)})" if overrides else "")
    for case in chosen:  # every case's scenario is checked before anything runs
        try:
            load_scenario(scenario_file, [*overrides, f"duration_s={FAULT_RUN_S}", *case.overrides])
        except ConfigError as error:
            where = f"{source}: {error.key}" if error.key else source
            return (f"{where}: {error.reason} (in the {case.name} case, which sets "
                    f"{', '.join(_suite_keys(case))})")
    return None


def command_faults(args: argparse.Namespace) -> int:
    """``teleop-scenario faults``: run the cases, print the table, write ``DIR/faults.json``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when every case passed, 1 when one failed, 2 for bad input, 130 when interrupted.
    """
    if args.list:
        for case in CASES:
            print(f"{case.name:18} {'quick ' if case.name in QUICK else '      '}{case.what}")
        return EXIT_PASSED
    problem = _selection_problem(args.only, args.quick)
    if problem:
        return bad_input(PROG, problem)
    chosen = [c for c in CASES
              if (not args.only or c.name in args.only) and (not args.quick or c.name in QUICK)]
    scenario_file = Path(args.file)
    problem = _overrides_problem(scenario_file, args.set, chosen)
    if problem:
        return bad_input(PROG, problem)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return bad_input(PROG, f"--out {out}: cannot create the directory: {error.strerror}")
    results: list[CaseResult] = []
    started = time.monotonic()
    try:
        for index, case in enumerate(chosen):
            if not args.quiet:
                print(f"[{index + 1}/{len(chosen)}] {case.name}: {case.what} ...", file=sys.stderr,
                      flush=True)
            result = run_case(case, scenario_file, args.set, out / case.name)
            results.append(result)
            if not args.quiet:
                elapsed = time.monotonic() - started
                left = elapsed / (index + 1) * (len(chosen) - index - 1)
                verdict = "pass" if result.passed else "FAIL"
                print(f"    {verdict} ({elapsed:.0f} s elapsed, about {left:.0f} s left)",
                      file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print("teleop-scenario: interrupted; the cases run so far are reported", file=sys.stderr)
        _write_results(out, results)
        print(table(results))
        return EXIT_INTERRUPTED
    _write_results(out, results)
    print(table(results))
    failed = [r.case.name for r in results if not r.passed]
    which = f"; failed: {', '.join(failed)}" if failed else ""
    print(f"{len(results) - len(failed)} of {len(results)} passed{which}; runs in {out}")
    return EXIT_FAILED if failed else EXIT_PASSED


def _write_results(out: Path, results: Sequence[CaseResult]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    entries = [{"fault": r.case.name, "what": r.case.what, "passed": r.passed, "figures": r.figures,
                "failure": r.failure, "run": str(r.out),
                "checks": [{"name": c.name, "passed": c.passed, "detail": c.detail} for c in r.checks]}
               for r in results]
    (out / "faults.json").write_text(json.dumps(entries, indent=2) + "\n")


def add_faults_parser(verbs: argparse._SubParsersAction) -> None:
    """Register ``faults`` on the ``teleop-scenario`` parser.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command registry.
    """
    parser = verbs.add_parser(
        "faults", help="run the real-time fault suite and print a pass/fail table",
        description="Run each fault scenario on real processes (as run --mode realtime), judge its recording "
                    "(stable; safe state entered in time; recovery in time; nothing lost from the recording "
                    "before the fault; the fault visibly injected), print a table and write DIR/faults.json. "
                    "Exit 0 when every case passes, 1 when one fails.")
    parser.add_argument("file", metavar="FILE", nargs="?", default=str(DEFAULT_SCENARIO),
                        help="the scenario the faults are injected into (default: the bundled paper "
                             f"example); each case runs it for {FAULT_RUN_S:g} s")
    parser.add_argument("--quick", action="store_true",
                        help=f"only the CI subset: {', '.join(QUICK)}")
    parser.add_argument("--only", metavar="NAME", nargs="+", default=[],
                        help="only these cases (see --list)")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override a key of the scenario, as for run (repeatable)")
    parser.add_argument("--out", metavar="DIR", default="runs/faults",
                        help="where the runs and faults.json go (default: runs/faults)")
    parser.add_argument("--quiet", action="store_true", help="print only the table")
    parser.set_defaults(handler=command_faults)
