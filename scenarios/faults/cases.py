"""The fault cases: what each injects, when, and how it shows that it happened.

Link faults are scenario overrides that the link emulator applies (``outages`` and ``schedule``, from
:data:`LINK_FAULT_AT_S` of link time); the runner's faults are timed actions
(:class:`scenarios.realtime.TimedAction`, from :data:`PROCESS_FAULT_AT_S` after the master was started);
a clock step is a signal to a station started with ``--clock-step-ms``. ``--quick`` runs the subset
:data:`QUICK` that CI runs.
"""

from __future__ import annotations

import signal
from collections.abc import Callable
from dataclasses import dataclass, field

from scenarios.faults.evidence import STATIONS, Evidence
from scenarios.realtime import RealtimeRun, TimedAction

#: Length of every fault run (operation), seconds.
FAULT_RUN_S = 6.0
#: Where the faults start: link time (from the first master state the emulator sees) for link faults,
#: seconds after the master process was started for the runner's (the stations meet about 1 s in).
LINK_FAULT_AT_S = 2.5
PROCESS_FAULT_AT_S = 3.0
#: How long a killed station stays dead before it is restarted.
DEAD_S = 0.5
#: A stretch out of ``running`` that no fault explains must be shorter than this: the machine's own
#: stalls of 10 to 170 ms trip the 50 ms watchdog now and then, and the stations ride through them.
STALL_S = 0.5
#: How long a restarted station may take to be back in ``running``: starting Python, importing numpy
#: and scipy and opening a zenoh session take about a second here, more on a loaded machine.
RESTART_RECOVERY_S = 5.0


def _both(setting: str) -> tuple[str, ...]:
    return tuple(f"link.{d}.{setting}" for d in ("master_to_slave", "slave_to_master"))


def _window(length_s: float) -> tuple[float, float]:
    return LINK_FAULT_AT_S, LINK_FAULT_AT_S + length_s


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

