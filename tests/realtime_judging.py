"""Judging a real-time run by what the machine's load cannot change.

On a busy machine (other jobs on the same two cores) a station's zenoh threads are now and then kept off
the CPU: its input then arrives late, tens of milliseconds at times, and after ``safety.watchdog_ms``
without input the station leaves ``running`` (the slave holds, the master fades the displayed force),
which is correct. The run's errors grow by amounts that depend only on the load. A real-time test
therefore judges three things separately:

1. the errors, only at the ticks at which both stations were running, away from every stretch out of
   running: from ``watchdog_ms`` plus a slack before it (the input was already stale then) to a period T
   plus a slack after it (the slave's memory is refreshed at the end of the next phase 1);
2. inside those ticks, the one thing load changes is how late the inputs arrive. On an idle machine
   (:class:`OtherLoad`: other processes used under a tenth of the CPU while the test ran) a test keeps
   its fixed allowance for that (a loopback latency and a tick); on a busy one it takes the age that
   the stations measured themselves (every Status, 10 Hz, carries the p99 one-way latency of the inputs
   accepted since the previous one, and the loop's lateness), so that a station that shows stale data
   although its inputs arrived in time is still caught. What load changes by nature and no station
   measures (how late a starved recorder last flushed, whether zenoh dropped a sample for a starved
   subscriber) is judged on an idle machine only;
3. each stretch out of running, checked for being the safe state done right: the slave left running
   only after ``watchdog_ms`` without a master state (its feedback echoes the master state it held),
   held its position and flagged its feedback invalid throughout; the master faded the displayed force
   monotonically to zero over ``fade_ms``; both came back to running by themselves.

The data are the messages the stations published, from a recording or a test's own collector. All the
times are the stations' ``CLOCK_MONOTONIC`` stamps (the stations of these tests share one host and run
without a clock offset), not receive times, which a loaded machine delays.
"""

from __future__ import annotations

import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from common.config import Scenario
from common.messages import MasterState, SlaveFeedback, SlaveTruth, Status
from common.safety import RUNNING, SHUTDOWN
from scenarios.recording.reader import RecordingScan, read_recording
from scenarios.report.trace import Trace

STATIONS = ("master", "slave")
#: Added to the margins around a stretch out of running, and to the fade's end (the station reads its
#: clock at the start of a tick and stamps its messages a little later).
SLACK_NS = 10_000_000


@dataclass(frozen=True)
class Stretch:
    """A stretch of one station's process (``epoch``) out of running: [start_ns, end_ns), end None if open."""

    station: str
    epoch: str
    state: str
    why: str
    start_ns: int
    end_ns: int | None

    def describe(self, origin_ns: int) -> str:
        end = "never back" if self.end_ns is None else f"for {(self.end_ns - self.start_ns) / 1e6:.1f} ms"
        return f"{self.station} {self.state} at {(self.start_ns - origin_ns) / 1e9:.3f} s {end} ({self.why})"


@dataclass
class Messages:
    """What the stations published during a run (each list in order of the sender's stamp)."""

    master_states: list[MasterState] = field(default_factory=list)
    feedback: list[SlaveFeedback] = field(default_factory=list)
    truth: list[SlaveTruth] = field(default_factory=list)
    statuses: dict[str, list[Status]] = field(default_factory=lambda: {s: [] for s in STATIONS})

    @classmethod
    def of(cls, messages: Iterable[object]) -> Messages:
        found = cls()
        for message in messages:
            if isinstance(message, MasterState):
                found.master_states.append(message)
            elif isinstance(message, SlaveFeedback):
                found.feedback.append(message)
            elif isinstance(message, SlaveTruth):
                found.truth.append(message)
            elif isinstance(message, Status) and message.station in STATIONS:
                found.statuses[message.station].append(message)
        for items in (found.master_states, found.feedback, found.truth, *found.statuses.values()):
            items.sort(key=lambda m: m.mono_ns)
        return found

    @classmethod
    def from_recording(cls, path: Path) -> Messages:
        """The station streams of a recording (its link decisions and clock pings are left out)."""
        return cls.of(recorded.message for recorded in RecordingScan(path))

    def origin_ns(self) -> int:
        return self.master_states[0].mono_ns if self.master_states else 0

    def end_ns(self) -> int:
        """The run's end: the last message of the station that stopped first (the other leaves running)."""
        last = [items[-1].mono_ns for items in (self.master_states, self.feedback) if items]
        return min(last) if last else 0


def stretches(messages: Messages) -> list[Stretch]:
    """Every stretch out of running after a station's process first ran, from the Status transitions.

    A transition is listed as ``"<stamp> <old> -> <new>: <why>"`` (runtime.station.Station.set_state) in
    the station's Status messages for a while after it happened; each is taken once. A process that stops
    publishing while out of running (it was killed) has its stretch end with its last Status.
    """
    found: list[Stretch] = []
    for station, statuses in messages.statuses.items():
        by_epoch: dict[str, dict[str, tuple[int, str, str, str]]] = defaultdict(dict)
        last_status_ns: dict[str, int] = {}
        for status in statuses:
            last_status_ns[status.epoch] = status.mono_ns
            for entry in status.transitions:
                stamp, _, rest = entry.partition(" ")
                change, _, why = rest.partition(": ")
                old, arrow, new = change.partition(" -> ")
                if arrow and stamp.lstrip("-").isdigit():
                    by_epoch[status.epoch][entry] = (int(stamp), old, new, why)
        for epoch, entries in by_epoch.items():
            ran, start = False, None
            for stamp, _, new, why in sorted(entries.values()):
                if new == RUNNING:
                    if start is not None:
                        found.append(Stretch(station, epoch, *start, stamp))
                    ran, start = True, None
                elif ran and start is None:
                    start = (new, why, stamp)
            if start is not None:
                ended = last_status_ns[epoch] if epoch != statuses[-1].epoch else None
                found.append(Stretch(station, epoch, *start, ended))
    return sorted(found, key=lambda s: s.start_ns)


def outside_stretches(times_ns: np.ndarray, found: Sequence[Stretch], scenario: Scenario) -> np.ndarray:
    """Which instants lie away from every stretch out of running (see the module docstring)."""
    before_ns = round(scenario.safety.watchdog_ms * 1e6) + SLACK_NS
    after_ns = round(scenario.controller.period_s * 1e9) + SLACK_NS
    keep = np.ones(times_ns.size, dtype=bool)
    for stretch in found:
        end = math.inf if stretch.end_ns is None else stretch.end_ns + after_ns
        keep &= ~((times_ns >= stretch.start_ns - before_ns) & (times_ns <= end))
    return keep


def before_first_stretch(times_ns: np.ndarray, found: Sequence[Stretch], scenario: Scenario,
                         end_ns: int) -> np.ndarray:
    """Which instants come before the first stretch out of running that starts before ``end_ns``.

    After a hold of the slave (or a fade of the master) a run's trajectory is no longer the one it would
    have had: what depends on it can be compared with another run only until then.
    """
    starts = [s.start_ns for s in found if s.start_ns < end_ns]
    if not starts:
        return np.ones(times_ns.size, dtype=bool)
    return times_ns < min(starts) - round(scenario.safety.watchdog_ms * 1e6) - SLACK_NS


def input_age_s(times_ns: np.ndarray, statuses: Sequence[Status], tick_s: float) -> np.ndarray:
    """How old a station's newest input was at each instant (to its p99), as the station measured it.

    For the Status window (since the previous Status) that holds the instant: the p99 one-way latency of
    the inputs accepted in it, plus a tick (an input waits for the next tick) and the loop's largest
    lateness. NaN where a window has no latency figure (no input accepted in it, or the clocks not yet
    synchronised).
    """
    stamps = np.array([s.mono_ns for s in statuses], dtype=np.int64)
    figures = np.array([s.latency_p99_ms / 1e3 + tick_s + s.lateness_max_us / 1e6 for s in statuses])
    window = np.searchsorted(stamps, times_ns, side="left")
    age = np.full(times_ns.size, math.nan)
    inside = window < stamps.size
    age[inside] = figures[window[inside]]
    return age


def safe_state_problems(messages: Messages, found: Sequence[Stretch], scenario: Scenario,
                        expected_states: frozenset[str] = frozenset({"safe", "fading"})) -> list[str]:
    """What was wrong with the stretches out of running (empty when each was the safe state done right)."""
    problems: list[str] = []
    origin = messages.origin_ns()
    watchdog_ns = round(scenario.safety.watchdog_ms * 1e6)
    fade_ns = round(scenario.safety.fade_ms * 1e6)
    k1 = scenario.controller.K1
    damping = scenario.safety.hold_damping(k1, scenario.controller.mass_range_kg[1])
    feedback_ns = np.array([f.mono_ns for f in messages.feedback], dtype=np.int64)
    truth_ns = np.array([t.mono_ns for t in messages.truth], dtype=np.int64)
    states_ns = np.array([m.mono_ns for m in messages.master_states], dtype=np.int64)
    for stretch in found:
        where = stretch.describe(origin)
        if stretch.state not in expected_states:
            problems.append(f"{where}: not a safe state")
            continue
        end_ns = stretch.end_ns if stretch.end_ns is not None else np.iinfo(np.int64).max
        if stretch.station == "slave":
            during = slice(np.searchsorted(feedback_ns, stretch.start_ns),
                           np.searchsorted(feedback_ns, end_ns))
            sent = messages.feedback[during]
            if not sent:
                continue
            # The slave holds its newest master state while it waits: the first feedback of the stretch
            # names it, and it must be watchdog_ms old (its arrival was no earlier than its stamp), unless
            # that state was the run's last, which ends the run at once.
            held_for = sent[0].mono_ns - sent[0].master_mono_ns
            if sent[0].master_seq >= 0 and held_for < watchdog_ns and not stretch.why.startswith(SHUTDOWN):
                problems.append(f"{where}: left running {held_for / 1e6:.1f} ms after the master state it "
                                f"held was sent (watchdog {scenario.safety.watchdog_ms:g} ms)")
            if any(f.valid for f in sent):
                problems.append(f"{where}: feedback flagged valid while out of running")
            truth = messages.truth[np.searchsorted(truth_ns, stretch.start_ns):
                                   np.searchsorted(truth_ns, end_ns)]
            if truth:
                # A spring K1 with damping D holds it: F_E deflects it by |F_E| / K1, and the velocity it
                # had carries it at most m v0 / D further (D is critical for the heaviest load).
                x0, v0 = truth[0].slave_position_m, abs(truth[0].slave_velocity_m_per_s)
                force = max(abs(t.environment_force_N) for t in truth)
                bound = force / k1 + scenario.plant.slave_mass_kg * v0 / damping + 2e-4
                moved = max(abs(t.slave_position_m - x0) for t in truth)
                if moved > bound:
                    problems.append(f"{where}: moved {moved * 1e3:.2f} mm while holding "
                                    f"(bound {bound * 1e3:.2f} mm)")
        else:
            first = np.searchsorted(states_ns, stretch.start_ns)
            if first == 0:
                continue
            fading = messages.master_states[first:np.searchsorted(states_ns, end_ns)]
            start_N = messages.master_states[first - 1].feedback_force_N
            applied = np.array([m.feedback_force_N for m in fading])
            if applied.size and (np.any(np.diff(np.abs(applied)) > 0) or np.any(applied * start_N < 0)
                                 or np.any(np.abs(applied) > abs(start_N))):
                problems.append(f"{where}: the displayed force did not fade monotonically from "
                                f"{start_N:.4f} N to zero")
            late = np.array([m.mono_ns for m in fading]) >= stretch.start_ns + fade_ns + SLACK_NS
            if np.any(applied[late] != 0.0):
                problems.append(f"{where}: a force displayed {scenario.safety.fade_ms:g} ms into the fade")
            if stretch.why.startswith("feedback flagged invalid") and not any(
                    s.station == "slave" and s.start_ns <= stretch.start_ns for s in found):
                problems.append(f"{where}: but the slave never flagged its feedback invalid before")
        # Both come back by themselves, except at the end of the run (when the first station stops).
        if stretch.end_ns is None and stretch.start_ns < messages.end_ns():
            problems.append(f"{where}: did not come back to running")
    return problems


#: The share of the machine's CPU that other processes may take while a run is still "an idle machine":
#: a few system daemons, not another job.
IDLE_OTHER_SHARE = 0.10


def tree_cpu_s() -> float:
    """CPU time of this process and every descendant, live or reaped (Linux /proc)."""
    own = os.times()
    total = own.user + own.system + own.children_user + own.children_system
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    ticks = os.sysconf("SC_CLK_TCK")
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            fields = Path(entry.path, "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue  # gone meanwhile
        parents[int(entry.name)] = int(fields[1])
        # utime, stime, cutime, cstime: a live descendant's own time and that of its reaped children.
        times[int(entry.name)] = sum(int(f) for f in fields[11:15]) / ticks
    me = os.getpid()
    for pid in times:
        ancestor = parents.get(pid)
        while ancestor not in (None, 0, 1, me):
            ancestor = parents.get(ancestor)
        if ancestor == me:
            total += times[pid]
    return total


def _machine_cpu_s() -> float:
    """CPU time the whole machine spent running processes (user, nice, system), all cores."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]
    user, nice, system = (int(f) for f in fields[:3])
    return (user + nice + system) / os.sysconf("SC_CLK_TCK")


class OtherLoad:
    """How much of the machine processes other than this test's used, from now on.

    The criteria that load changes by nature (how late a recorder's last flush is, whether a sender
    dropped a message for a starved subscriber, how long a restart takes) are judged on an idle machine
    only; a test reports them otherwise.
    """

    def __init__(self) -> None:
        self._start = (time.monotonic(), _machine_cpu_s(), tree_cpu_s())

    def share(self) -> float:
        """The other processes' CPU time since the start, as a share of all the cores' time."""
        wall0, machine0, tree0 = self._start
        wall = time.monotonic() - wall0
        other = (_machine_cpu_s() - machine0) - (tree_cpu_s() - tree0)
        return max(0.0, other) / (wall * (os.cpu_count() or 1)) if wall > 0 else 0.0

    def idle(self) -> bool:
        """Whether the machine was otherwise idle."""
        return self.share() < IDLE_OTHER_SHARE


def tick_times_ns(messages: Messages, ticks: np.ndarray) -> np.ndarray:
    """When each tick was on the master's clock: the stamp of its last master state (see MasterState.tick)."""
    tick_ns = {m.tick: m.mono_ns for m in messages.master_states}
    return np.array([tick_ns[k] for k in ticks.tolist()], dtype=np.int64)


def sine_slope_N_per_s(scenario: Scenario) -> float:
    """The largest |dF_E/dt| of a sine environment: what a display that many seconds late errs by, per s."""
    environment = scenario.environment
    return abs(environment.amplitude_N) * 2 * math.pi * environment.frequency_hz


def _rms(values: np.ndarray) -> float:
    """The root mean square (NaN of nothing)."""
    return float(np.sqrt(np.mean(np.square(values)))) if values.size else math.nan


@dataclass(frozen=True)
class AgainstOffline:
    """A real-time run's errors beside its offline run's at the same ticks, where load cannot change them.

    Each pair is (real time, offline), root mean square over the ticks judged.
    """

    tracking_m: tuple[float, float]  # x_m - x_s, until the first stretch out of running
    tracking_ticks: int
    estimate_N: tuple[float, float]  # the estimate's error, away from every stretch out of running
    displayed_N: tuple[float, float]  # displayed - F_E, there too, where the master measured the age
    displayed_ticks: int
    allowance_N: float  # |dF_E/dt| x the feedback's age: as the master measured it, at least 2 ms
    problems: list[str]  # what the stretches out of running did wrong (safe_state_problems)
    report: str


def against_offline(path: Path, offline: Trace) -> AgainstOffline:
    """Judge a real-time run of a sine environment against the offline run of its scenario.

    After a hold of the slave (or a fade of the master) the two trajectories part for seconds, so the
    tracking is compared only until the first stretch out of running. The held estimate is judged at the
    slave's own tick: load changes it only while the slave holds (its memory is frozen then). The
    displayed force is the held estimate as old as the feedback it came in: |dF_E/dt| x that age more
    error at most. The feedback is a loopback latency and a tick old on an idle machine, about 2 ms, and
    as old as the master measured (input_age_s) when it arrived later: on a busy machine, or one that a
    test's own processes keep busy, which an idle check of the other processes does not see. So the
    allowance is that age, at least 2 ms.

    Parameters
    ----------
    path : Path
        The real-time run's recording.
    offline : Trace
        The offline run of the same scenario.

    Returns
    -------
    AgainstOffline
        The errors of both and what the stretches out of running did wrong.
    """
    recording = read_recording(path)
    scenario, realtime = recording.scenario, recording.trace
    messages = Messages.from_recording(path)
    found = stretches(messages)
    times_ns = tick_times_ns(messages, realtime.tick)
    judged = (realtime.tick < scenario.ticks) & outside_stretches(times_ns, found, scenario)
    age_s = input_age_s(times_ns, messages.statuses["master"], scenario.tick_s)
    displayed = judged & np.isfinite(age_s)
    until = judged & before_first_stretch(times_ns, found, scenario, messages.end_ns())
    where = {k: i for i, k in enumerate(offline.tick.tolist())}

    def both(mask: np.ndarray, signal: Callable[[Trace], np.ndarray]) -> tuple[float, float]:
        same = [where[k] for k in realtime.tick[mask].tolist()]
        return _rms(signal(realtime)[mask]), _rms(signal(offline)[same])

    age = _rms(age_s[displayed])
    origin = messages.origin_ns()
    return AgainstOffline(
        tracking_m=both(until, lambda t: t.master_position_m - t.slave_position_m),
        tracking_ticks=int(until.sum()),
        estimate_N=both(judged, lambda t: t.estimate_error_N),
        displayed_N=both(displayed, lambda t: t.displayed_force_N - t.environment_force_N),
        displayed_ticks=int(displayed.sum()), allowance_N=sine_slope_N_per_s(scenario) * max(2e-3, age),
        problems=safe_state_problems(messages, found, scenario),
        report=f"judged {judged.sum()} of {scenario.ticks} ticks, the tracking at {until.sum()}, the "
               f"displayed force at {displayed.sum()}; rms age {age * 1e3:.2f} ms; out of running: "
               f"{[s.describe(origin) for s in found]}")
