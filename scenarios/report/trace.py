"""A run's signals on the tick grid, assembled from its message stream.

The summary and the report are computed from a :class:`Trace` only, and a trace is built only from the
messages a run published (:class:`TraceBuilder` is a :class:`scenarios.recording.sink.MessageSink`). A
report made later from a recording of the same messages is therefore the same as the one the run wrote.

The grid is the master's: for each master tick k, the last state the master published with that tick
(the master as it truly was at t_k). A master that was restarted (a new epoch, its ticks from 0 again)
ran the scenario twice: the trace is the longest run's (the last of equals), and says how many runs of
at least :data:`MIN_RUN_STATES` states there were; a stray or forged state of another epoch is no run.

The slave's signals are taken at the same instant on the common monotonic clock: positions, velocities
and F_E interpolated linearly between the slave's samples, the held estimate and the phase as they last
were (they are piecewise constant). The estimate error is taken from one slave sample, as the slave had
it at its own tick. In the offline runtime both stations sample the same instants, so this is exact; in
real time on one host both use the same clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.messages import LinkDecision, MasterState, Message, SlaveTruth, Status
from common.safety import RUNNING, WAITING, StateChange, parse_entry

DIRECTIONS = ("master_to_slave", "slave_to_master")
#: The fewest master states of one epoch that count as a run of the master (0.1 s at 1 kHz).
MIN_RUN_STATES = 100


@dataclass(frozen=True)
class LinkRecord:
    """What one direction of the link did over the run."""

    sent_ns: np.ndarray
    latency_ns: np.ndarray  # of the messages delivered by the end of the run
    dropped: int
    in_flight: int  # sent, not dropped, but due after the run ended

    @property
    def sent(self) -> int:
        """Messages sent."""
        return int(self.sent_ns.size)

    @property
    def delivered(self) -> int:
        """Messages delivered."""
        return int(self.latency_ns.size)


@dataclass(frozen=True)
class Stretch:
    """A stretch a station spent out of ``running``, on the trace's time axis."""

    start_s: float
    end_s: float
    #: Each state it went through (``safe``, ``fading``, ``estop``) and how long it was in it.
    states_s: dict[str, float]


@dataclass(frozen=True)
class StationRecord:
    """What one station's Status messages say of its run: its state changes and its rejected inputs."""

    #: (time on the trace's axis, the change), in order; the first ones may precede the run.
    changes: tuple[tuple[float, StateChange], ...] = ()
    #: Inputs refused, by reason, summed over the station's processes (each one's newest Status).
    rejected: dict[str, int] = field(default_factory=dict)

    def stretches(self, end_s: float) -> list[Stretch]:
        """The stretches out of ``running`` between the station's first ``running`` and ``end_s``.

        The start-up (before the station first ran) and what follows ``end_s`` (the master's last state:
        the end of the run, when the stations shut down) are left out; a stretch still open at ``end_s``
        ends there.

        Parameters
        ----------
        end_s : float
            The end of the run on the trace's axis.

        Returns
        -------
        list of Stretch
            In order.
        """
        stretches: list[Stretch] = []
        since, states = 0.0, {}
        # A station that started running (offline, where the stations meet at t = 0) ran from the start.
        state = self.changes[0][1].before if self.changes else WAITING
        ran, state_since = state == RUNNING, 0.0
        for at_s, change in self.changes:
            at_s = min(at_s, end_s)
            if ran and state != RUNNING:
                states[state] = states.get(state, 0.0) + at_s - state_since
            if change.after == RUNNING:
                if ran and state != RUNNING:
                    stretches.append(Stretch(since, at_s, states))
                ran, states = True, {}
            elif ran and state == RUNNING:
                since = at_s
            state, state_since = change.after, at_s
            if at_s >= end_s:
                break
        if ran and state != RUNNING:
            states[state] = states.get(state, 0.0) + max(end_s - state_since, 0.0)
            stretches.append(Stretch(since, end_s, states))
        return [s for s in stretches if s.end_s > s.start_s or s.states_s]

    def entries(self, state: str, end_s: float) -> int:
        """How often the station entered ``state`` between its first ``running`` and ``end_s``.

        Parameters
        ----------
        state : str
            E.g. ``safe``.
        end_s : float
            The end of the run on the trace's axis.

        Returns
        -------
        int
            The count.
        """
        ran, count = bool(self.changes) and self.changes[0][1].before == RUNNING, 0
        for at_s, change in self.changes:
            if at_s >= end_s:
                break
            count += ran and change.after == state
            ran = ran or change.after == RUNNING
        return count


@dataclass(frozen=True)
class Trace:
    """Signals sampled at the master's tick boundaries t_k = k / rate_hz, for the ticks ``tick``.

    Offline every tick k = 0 ... N is present; a real-time recording may miss some (messages the
    recorder did not receive).
    """

    tick: np.ndarray
    time_s: np.ndarray
    master_position_m: np.ndarray
    master_velocity_m_per_s: np.ndarray
    operator_force_N: np.ndarray
    displayed_force_N: np.ndarray
    reference_m: np.ndarray
    slave_position_m: np.ndarray
    slave_velocity_m_per_s: np.ndarray
    environment_force_N: np.ndarray
    held_estimate_N: np.ndarray
    #: F̄ - F_E of one and the same slave sample: the estimate error at the slave's own tick.
    estimate_error_N: np.ndarray
    instantaneous_estimate_N: np.ndarray
    phase: np.ndarray
    links: dict[str, LinkRecord]
    #: How many runs of the master (epochs of at least MIN_RUN_STATES states) the messages came from.
    master_epochs: int = 1
    #: Each station's state changes and rejected inputs, from its Status messages.
    stations: dict[str, StationRecord] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.time_s.size)


#: The MasterState fields a trace takes, and the SlaveTruth ones.
MASTER_FIELDS = ("position_m", "velocity_m_per_s", "operator_force_N", "feedback_force_N", "reference_m")
_INTERPOLATED = ("slave_position_m", "slave_velocity_m_per_s", "environment_force_N",
                 "instantaneous_estimate_N")
_HELD = ("held_estimate_N", "phase")
TRUTH_FIELDS = (*_INTERPOLATED, *_HELD)


def assemble_trace(
    master_ns: np.ndarray,
    master_tick: np.ndarray,
    master: dict[str, np.ndarray],
    truth_ns: np.ndarray,
    truth: dict[str, np.ndarray],
    *,
    links: dict[str, LinkRecord],
    master_epochs: int = 1,
    stations: dict[str, StationRecord] | None = None,
) -> Trace:
    """Join the master's samples and the slave's truth on the master's instants.

    Parameters
    ----------
    master_ns, master_tick : ndarray
        The master's sample instants (increasing, inside the truth's span) and their ticks.
    master : dict of str to ndarray
        The :data:`MASTER_FIELDS` at those instants.
    truth_ns : ndarray
        The slave's sample instants, increasing.
    truth : dict of str to ndarray
        The :data:`TRUTH_FIELDS` at those instants.
    links : dict of str to LinkRecord
        What each direction of the link did.
    master_epochs : int
        How many runs of the master the samples came from.
    stations : dict of str to StationRecord, optional
        Each station's state changes and rejected inputs.

    Returns
    -------
    Trace
        The trace; the slave's signals interpolated (or held) at the master's instants.
    """
    if np.array_equal(truth_ns, master_ns):  # offline: both stations sampled the same instants
        def interpolated(name: str) -> np.ndarray:
            return truth[name]

        def held(name: str) -> np.ndarray:
            return truth[name]
    else:
        before, after, weight = _bracket(truth_ns, master_ns)
        between = weight > 0

        def interpolated(name: str) -> np.ndarray:
            # At a sample's own instant the sample itself: weight 0 times a following infinity is NaN.
            start = truth[name][before]
            with np.errstate(invalid="ignore"):
                return np.where(between, start + weight * (truth[name][after] - start), start)

        def held(name: str) -> np.ndarray:
            return truth[name][before]

    return Trace(
        tick=master_tick,
        time_s=(master_ns - (master_ns[0] if master_ns.size else 0)).astype(float) / 1e9,
        master_position_m=master["position_m"],
        master_velocity_m_per_s=master["velocity_m_per_s"],
        operator_force_N=master["operator_force_N"],
        displayed_force_N=master["feedback_force_N"],
        reference_m=master["reference_m"],
        slave_position_m=interpolated("slave_position_m"),
        slave_velocity_m_per_s=interpolated("slave_velocity_m_per_s"),
        environment_force_N=interpolated("environment_force_N"),
        held_estimate_N=held("held_estimate_N"),
        estimate_error_N=held("held_estimate_N") - held("environment_force_N"),
        instantaneous_estimate_N=interpolated("instantaneous_estimate_N"),
        phase=held("phase"),
        links=links,
        master_epochs=master_epochs,
        stations=stations or {},
    )


@dataclass
class TraceBuilder:
    """Collects master states, slave truth and link decisions, joined on the tick (sequence) number."""

    #: Per master epoch, in the order they first appeared, its states by tick.
    _master: dict[int, dict[int, MasterState]] = field(default_factory=dict)
    _truth: list[SlaveTruth] = field(default_factory=list)
    _decisions: dict[str, list[LinkDecision]] = field(default_factory=lambda: {d: [] for d in DIRECTIONS})
    #: Per station, its state changes (by process epoch and entry, since every Status repeats the last
    #: few) and the newest Status of each of its processes.
    _changes: dict[str, dict[tuple[int, str], tuple[int, StateChange]]] = field(default_factory=dict)
    _status: dict[str, dict[int, Status]] = field(default_factory=dict)

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Take one message (see :class:`scenarios.recording.sink.MessageSink`).

        Parameters
        ----------
        key : str
            The key it was seen on: link decisions count only on ``link/<direction>`` (the control
            streams), not on ``link/<direction>/<stream>``.
        message : Message
            The message.
        log_time_ns : int
            When it was seen.
        """
        if isinstance(message, MasterState):
            self._master.setdefault(message.epoch, {})[message.tick] = message
        elif isinstance(message, SlaveTruth):
            self._truth.append(message)
        elif isinstance(message, LinkDecision) and key.endswith(f"link/{message.direction}"):
            self._decisions.setdefault(message.direction, []).append(message)
        elif isinstance(message, Status):
            # The newest by seq: messages merged from the stations' journals come after the rest.
            newest = self._status.setdefault(message.station, {})
            if message.epoch not in newest or newest[message.epoch].seq < message.seq:
                newest[message.epoch] = message
            changes = self._changes.setdefault(message.station, {})
            for entry in message.transitions:
                parsed = parse_entry(entry)
                if parsed is not None:
                    changes.setdefault((message.epoch, entry), parsed)

    def close(self) -> None:
        """Nothing to release."""

    def trace(self) -> Trace:
        """Assemble the trace from the ticks for which both stations' samples are present.

        Returns
        -------
        Trace
            The joined signals, in tick order.
        """
        truth = sorted(self._truth, key=lambda m: m.mono_ns)
        truth_ns = np.array([m.mono_ns for m in truth], dtype=np.int64)
        runs = list(self._master.values())
        # The longest run, the last of equals (max keeps the first maximum: search from the end).
        chosen = max(reversed(runs), key=len) if runs else {}
        master = [chosen[k] for k in sorted(chosen)]
        master = [m for m in master if truth and truth_ns[0] <= m.mono_ns <= truth_ns[-1]]
        master_ns = np.array([m.mono_ns for m in master], dtype=np.int64)

        def column(rows: list, name: str) -> np.ndarray:
            return np.array([getattr(r, name) for r in rows], dtype=float)

        end_ns = master[-1].mono_ns if master else 0
        links = {}
        for direction, all_decisions in self._decisions.items():
            # What was sent after the master's last tick is not part of the run (in real time the
            # slave outlives the master by a moment).
            decisions = [d for d in all_decisions if d.sent_ns <= end_ns]
            kept = [d for d in decisions if not d.dropped]
            delivered = [d for d in kept if d.delivered_ns <= end_ns]
            links[direction] = LinkRecord(
                sent_ns=np.array([d.sent_ns for d in decisions], dtype=np.int64),
                latency_ns=np.array([d.delivered_ns - d.sent_ns for d in delivered], dtype=np.int64),
                dropped=len(decisions) - len(kept),
                in_flight=len(kept) - len(delivered),
            )
        return assemble_trace(
            master_ns, np.array([m.tick for m in master], dtype=np.int64),
            {name: column(master, name) for name in MASTER_FIELDS},
            truth_ns, {name: column(truth, name) for name in TRUTH_FIELDS},
            links=links, master_epochs=max(1, sum(len(run) >= MIN_RUN_STATES for run in runs)),
            stations=self._stations(int(master_ns[0]) if master else 0),
        )

    def _stations(self, origin_ns: int) -> dict[str, StationRecord]:
        """Each station's changes on the trace's axis (seconds from ``origin_ns``) and its rejections."""
        records = {}
        for station, newest in self._status.items():
            changes = sorted(self._changes.get(station, {}).values(), key=lambda item: item[0])
            rejected: dict[str, int] = {}
            for status in newest.values():
                for reason, count in status.rejected.items():
                    rejected[reason] = rejected.get(reason, 0) + count
            records[station] = StationRecord(
                tuple(((at_ns - origin_ns) / 1e9, change) for at_ns, change in changes), rejected)
        return records


def _bracket(samples_ns: np.ndarray, at_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each instant, the sample at or before it, the one after, and the fraction of the way between."""
    if samples_ns.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, np.zeros(0)
    last = samples_ns.size - 1
    before = np.clip(np.searchsorted(samples_ns, at_ns, side="right") - 1, 0, last)
    after = np.minimum(before + 1, last)
    span = (samples_ns[after] - samples_ns[before]).astype(float)
    offset = (at_ns - samples_ns[before]).astype(float)
    weight = np.divide(offset, span, out=np.zeros_like(span), where=span > 0)
    return before, after, weight
