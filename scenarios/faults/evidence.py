"""What a real-time recording shows about a fault: state changes, gaps, link decisions, bounds.

One pass over a recording (:class:`scenarios.recording.reader.RecordingScan`) collects what the fault suite
(:mod:`scenarios.faults`) judges by, all on the recorder's clock (its ``CLOCK_MONOTONIC`` receive times,
recovered from the Unix log times through the recording's ``wall_minus_monotonic_ns``; the clock the
runner's events and the link emulator's decisions are on too):

- every station state change, from the ``transitions`` of the stations' Status messages. A station
  stamps a change with its own clock, which a fault may have stepped; it is moved onto the recorder's
  clock through the Status message that first listed it (``log_time - (mono_ns - stamp)``);
- the sequence numbers of every station stream, per sender epoch, with their receive times, for the
  gaps and repeats in what was recorded;
- the link emulator's decisions on the two control streams. The emulator subscribes to them beside the
  recorder, so a control message missing from the recording that the emulator did not see either never
  left its sender (zenoh drops a message that finds its transmission queue full); one that the emulator
  saw was lost by the recorder. A recorder given the stations' journals has merged both kinds back into
  the recording; how many is in its ``journals`` metadata record;
- the largest position of either robot, and whether any was not finite.
"""

from __future__ import annotations

import math
from array import array
from collections import defaultdict
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common.messages import (
    LINK_PREFIX,
    MASTER_STATE,
    SLAVE_FEEDBACK,
    LinkDecision,
    MasterState,
    SlaveTruth,
    Status,
)
from common.safety import parse_entry
from scenarios.recording.journal_merge import recovered_count
from scenarios.recording.reader import RecordingScan
from scenarios.recording.schemas import METADATA_RUN
from scenarios.recording.timeline import WALL_MINUS_MONOTONIC

STATIONS = ("master", "slave")
_INT64_MAX = 2**63 - 1
#: The state of a station that is operating normally; every other state after it is an excursion.
RUNNING = "running"
#: The control streams the link emulator decides on, and the direction of each.
CONTROL_DIRECTIONS = {MASTER_STATE: "master_to_slave", SLAVE_FEEDBACK: "slave_to_master"}
#: How far outside an epoch's first and last receive times the emulator's receipt of one of its messages
#: is looked for: the two subscribers receive a message within a millisecond of each other, and a
#: restarted sender's new epoch begins far more than this after its old one ended.
ATTRIBUTION_MARGIN_NS = 100_000_000
#: How many runs of absent sequence numbers a stream's description places in time.
HOLES_SHOWN = 3


@dataclass(frozen=True)
class Transition:
    """One state change of a station's process (its ``epoch``), on the recorder's clock."""

    at_ns: int
    old: str
    new: str
    why: str
    epoch: str


@dataclass(frozen=True)
class Excursion:
    """A stretch out of ``running``: from ``start_ns`` to ``end_ns`` (None: never back).

    ``state`` is the last state other than ``waiting`` that the stretch went through.
    """

    station: str
    state: str
    start_ns: int
    end_ns: int | None

    def length_ns(self, until_ns: int) -> int:
        """How long it lasted (until ``until_ns`` if it never ended)."""
        return (until_ns if self.end_ns is None else self.end_ns) - self.start_ns


@dataclass(frozen=True)
class Delivery:
    """One copy of a control message through the link: sent and delivered (-1: dropped) on CLOCK_MONOTONIC.

    ``seq`` is the message's sequence number, ``decision_seq`` the decision's own.
    """

    seq: int
    decision_seq: int
    sent_ns: int
    delivered_ns: int
    reason: str
    duplicate: bool


@dataclass(frozen=True)
class Gaps:
    """What is missing or repeated among the station streams recorded before some instant.

    ``missing`` counts the messages the recording lacks although they reached the network;
    ``sender_dropped`` those of the control streams that neither the recorder nor the link emulator
    received (see the module docstring). ``where`` describes each stream with a problem.
    """

    missing: int
    sender_dropped: int
    repeated: int
    where: list[str]


@dataclass
class Evidence:
    """What one recording shows (see the module docstring)."""

    path: Path
    truncated: bool = False
    problem: str = ""
    messages: int = 0
    transitions: dict[str, list[Transition]] = field(default_factory=lambda: {s: [] for s in STATIONS})
    #: Sequence numbers and receive times, in file order, by (stream, epoch).
    received: dict[tuple[str, str], tuple[array[int], array[int]]] = field(
        default_factory=lambda: defaultdict(lambda: (array("q"), array("q"))))
    #: Control-stream decisions by direction.
    deliveries: dict[str, list[Delivery]] = field(default_factory=lambda: defaultdict(list))
    #: Decisions of every stream by reason ("" for a normal delivery), duplicates under "duplicate".
    decision_counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    #: The newest Status of each station (by receive time).
    last_status: dict[str, Status] = field(default_factory=dict)
    #: Rejections summed over each station's epochs (each epoch's newest Status).
    rejected: dict[str, dict[str, int]] = field(default_factory=dict)
    deadline_misses: dict[str, int] = field(default_factory=dict)
    ticks: dict[str, int] = field(default_factory=dict)
    max_abs_position_m: float = 0.0
    finite: bool = True
    first_ns: int | None = None
    last_ns: int = 0
    #: When the master published its last state (the run's end, for the stations).
    master_last_ns: int = 0
    #: Messages the recorder did not receive and took from the stations' journals when it stopped.
    recovered_from_journals: int = 0

    def excursions(self, station: str) -> list[Excursion]:
        """The station's stretches out of ``running`` after it first ran, in order.

        A SIGKILL leaves no state change: a killed station's stretch is not among these (the fault suite
        judges it by its restarted process's first change to ``running``), and the ``waiting`` its new
        process starts in does not open one. A stretch its process was in when it died ends with the last
        message heard from that process.
        """
        stretches: list[Excursion] = []
        start, worst, ran = None, "", False
        epoch: str | None = None
        heard = self.epochs_heard(station)
        for change in self.transitions[station]:
            if change.epoch != epoch:
                if start is not None and epoch is not None:
                    died_ns = heard.get(epoch, (start, start))[1]
                    stretches.append(Excursion(station, worst, start, max(start, died_ns)))
                    start = None
                epoch = change.epoch
            if change.new == RUNNING:
                if start is not None:
                    stretches.append(Excursion(station, worst, start, change.at_ns))
                start, ran = None, True
            elif ran and start is None:
                start, worst = change.at_ns, change.new
            elif start is not None and change.new != "waiting":
                worst = change.new
        if start is not None:
            stretches.append(Excursion(station, worst, start, None))
        return stretches

    def epochs_heard(self, station: str) -> dict[str, tuple[int, int]]:
        """When the recorder first and last received a message of each of a station's processes.

        Returns
        -------
        dict
            ``{epoch: (first_ns, last_ns)}`` over all the station's streams.
        """
        prefix = f"{station}/"
        heard: dict[str, tuple[int, int]] = {}
        for (stream, epoch), (_, times) in self.received.items():
            if not stream.startswith(prefix) or not len(times):
                continue
            received_ns = np.frombuffer(times, dtype=np.int64)
            first, last = int(received_ns.min()), int(received_ns.max())
            if epoch in heard:
                first, last = min(first, heard[epoch][0]), max(last, heard[epoch][1])
            heard[epoch] = (first, last)
        return heard

    def gaps(self, before_ns: int) -> Gaps:
        """Missing and repeated messages among those received before ``before_ns``.

        For every station stream and epoch, the sequence numbers from the first to the last received
        before ``before_ns`` must each be there exactly once. A control message that is not there counts
        as dropped by its sender when the link emulator's decisions show that it did not receive it
        either, and those decisions are themselves complete around the epoch.

        Returns
        -------
        Gaps
            The counts, and a description of each stream with a problem.
        """
        missing = dropped = repeated = 0
        where: list[str] = []
        for (stream, epoch), (seqs, times) in sorted(self.received.items()):
            received_ns = np.frombuffer(times, dtype=np.int64)
            before = received_ns < before_ns
            seen = np.frombuffer(seqs, dtype=np.int64)[before]
            if not seen.size:
                continue
            distinct = np.unique(seen)
            absent = np.setdiff1d(np.arange(int(distinct[0]), int(distinct[-1]) + 1), distinct)
            twice = int(seen.size) - int(distinct.size)
            unsent = 0
            if absent.size and stream in CONTROL_DIRECTIONS:
                during = received_ns[before]
                unsent = self._unseen_by_link(CONTROL_DIRECTIONS[stream], absent,
                                              int(during.min()) - ATTRIBUTION_MARGIN_NS,
                                              int(during.max()) + ATTRIBUTION_MARGIN_NS)
            lost = int(absent.size) - unsent
            missing, dropped, repeated = missing + lost, dropped + unsent, repeated + twice
            if lost or twice or unsent:
                where.append(f"{stream} (epoch {epoch}): {lost} missing, {twice} repeated, "
                             f"{unsent} dropped by the sender, of {int(distinct[-1] - distinct[0]) + 1}"
                             + self._holes(seen, received_ns[before], absent))
        return Gaps(missing, dropped, repeated, where)

    def _holes(self, seen: np.ndarray, received_ns: np.ndarray, absent: np.ndarray) -> str:
        """Where the first :data:`HOLES_SHOWN` runs of ``absent`` sequence numbers lie.

        Each run is placed by the receive time of the message just before it, in seconds from the
        recording's first message, so that it can be found in the file and set beside the run's events.
        """
        if not absent.size:
            return ""
        breaks = np.flatnonzero(np.diff(absent) != 1) + 1
        runs = np.split(absent, breaks)
        origin_ns = self.first_ns or 0
        shown = []
        for run in runs[:HOLES_SHOWN]:
            previous = received_ns[seen == run[0] - 1]
            at = f" after {(int(previous.min()) - origin_ns) / 1e9:.3f} s" if previous.size else ""
            span = f"seq {int(run[0])}" if run.size == 1 else f"seqs {int(run[0])}-{int(run[-1])}"
            shown.append(span + at)
        more = f" and {len(runs) - HOLES_SHOWN} more" if len(runs) > HOLES_SHOWN else ""
        return f" ({', '.join(shown)}{more})"

    def _unseen_by_link(self, direction: str, absent: np.ndarray, from_ns: int, to_ns: int) -> int:
        """How many of the ``absent`` sequence numbers the link emulator did not receive either.

        Zero, so that every absent message counts against the recording, when the emulator's own
        decisions between ``from_ns`` and ``to_ns`` have a gap: what it saw is then not known.
        """
        near = [d for d in self.deliveries[direction] if from_ns <= d.sent_ns <= to_ns]
        if not near:
            return 0
        decisions = np.unique(np.fromiter((d.decision_seq for d in near), dtype=np.int64, count=len(near)))
        if int(decisions[-1] - decisions[0]) + 1 != decisions.size:
            return 0
        seen_by_link = np.fromiter((d.seq for d in near), dtype=np.int64, count=len(near))
        return int(np.isin(absent, seen_by_link, invert=True).sum())

    def last_delivered_ns(self, direction: str, sent_before_ns: int) -> int | None:
        """When the last control message sent before ``sent_before_ns`` in a direction reached its station."""
        times = [d.delivered_ns for d in self.deliveries[direction]
                 if d.sent_ns < sent_before_ns and d.delivered_ns >= 0]
        return max(times) if times else None

    def link_origin_ns(self) -> int | None:
        """The link emulator's time origin: when it saw the first master state (its link time 0).

        That is the emulator's first decision on the master's states; None when the recording lacks it
        (a later decision would place every link fault late by as much).
        """
        sent = [d.sent_ns for d in self.deliveries["master_to_slave"] if d.decision_seq == 0]
        return min(sent) if sent else None


def _stream(key: str) -> str:
    """``teleop/<pair>/master/state`` -> ``master/state``."""
    parts = key.split("/", 2)
    return parts[2] if len(parts) == 3 else key


def gather(path: Path) -> Evidence:
    """Read a recording (complete or cut off) into :class:`Evidence`.

    Parameters
    ----------
    path : Path
        The recording.

    Returns
    -------
    Evidence
        What it shows.
    """
    evidence = Evidence(path)
    scan = RecordingScan(path)
    seen_changes: dict[str, set[str]] = {s: set() for s in STATIONS}
    newest_by_epoch: dict[tuple[str, str], Status] = {}
    last_status_ns: dict[str, int] = {}
    received_statuses: list[tuple[int, Status]] = []
    wall_minus_mono_ns: int | None = None
    for recorded in scan:
        if wall_minus_mono_ns is None:  # the metadata records come before the first message
            wall_minus_mono_ns = int(scan.metadata.get(METADATA_RUN, {}).get(WALL_MINUS_MONOTONIC, "0"))
        message, at = recorded.message, recorded.log_time_ns - wall_minus_mono_ns
        stream = _stream(recorded.key)
        evidence.messages += 1
        evidence.first_ns = at if evidence.first_ns is None else min(evidence.first_ns, at)
        evidence.last_ns = max(evidence.last_ns, at)
        if isinstance(message, LinkDecision):
            evidence.decision_counts[message.reason] += 1
            evidence.decision_counts["duplicate"] += message.duplicate
            if stream.count("/") == 1:  # link/<direction>: the control stream's decisions
                evidence.deliveries[message.direction].append(Delivery(
                    message.message_seq, message.seq, message.sent_ns, message.delivered_ns, message.reason,
                    message.duplicate))
            continue
        if stream.startswith(LINK_PREFIX):
            continue
        seqs, times = evidence.received[(stream, message.epoch)]
        seqs.append(max(min(message.seq, _INT64_MAX), -_INT64_MAX))  # a forged seq may not fit
        times.append(at)
        if isinstance(message, MasterState | SlaveTruth):
            position = message.position_m if isinstance(message, MasterState) else message.slave_position_m
            if not math.isfinite(position):
                evidence.finite = False
            else:
                evidence.max_abs_position_m = max(evidence.max_abs_position_m, abs(position))
            if stream == MASTER_STATE:
                evidence.master_last_ns = max(evidence.master_last_ns, at)
        elif isinstance(message, Status) and message.station in STATIONS:
            received_statuses.append((at, message))
    # In the order received: the messages merged from the stations' journals come at the file's end, and
    # a state change is placed between the Status that first lists it and the one before.
    for at, message in sorted(received_statuses, key=lambda item: item[0]):
        station = message.station
        _take_status(evidence, message, at, last_status_ns.get(station), seen_changes[station])
        key = (station, message.epoch)
        if key not in newest_by_epoch or newest_by_epoch[key].seq < message.seq:
            newest_by_epoch[key] = message
        evidence.last_status[station], last_status_ns[station] = message, at
    evidence.truncated, evidence.problem = scan.truncated, scan.problem
    evidence.recovered_from_journals = recovered_count(scan.metadata)
    for station in STATIONS:
        evidence.transitions[station].sort(key=lambda t: t.at_ns)
        statuses = [s for (name, _), s in newest_by_epoch.items() if name == station]
        rejected: dict[str, int] = defaultdict(int)
        for status in statuses:
            for reason, count in status.rejected.items():
                rejected[reason] += count
        evidence.rejected[station] = dict(rejected)
        evidence.deadline_misses[station] = sum(s.deadline_misses for s in statuses)
        evidence.ticks[station] = sum(s.ticks for s in statuses)
    return evidence


def _take_status(evidence: Evidence, status: Status, at_ns: int, previous_ns: int | None,
                 seen: set[str]) -> None:
    """Collect the state changes a Status lists that no earlier one did.

    A change first listed by this Status happened after the station's previous Status (received at
    ``previous_ns``) and before this one: a clock that stepped in between would otherwise move it by
    the whole step. The changes are listed in the order they happened; the later ones are the more
    likely to be stamped on the clock this Status was, so an earlier change that would land after a later
    one (its stamp is from before a backward step) is moved back to it.
    """
    placed: list[Transition] = []
    for entry in status.transitions:
        if entry in seen:
            continue
        seen.add(entry)
        parsed = parse_entry(entry)
        if parsed is None:
            continue
        stamp, change = parsed
        old, new, why = change.before, change.after, change.why
        on_recorder_ns = min(at_ns - (status.mono_ns - stamp), at_ns)
        if previous_ns is not None:
            on_recorder_ns = max(on_recorder_ns, previous_ns)
        placed.append(Transition(on_recorder_ns, old, new, why, status.epoch))
    for i in range(len(placed) - 2, -1, -1):
        if placed[i].at_ns > placed[i + 1].at_ns:
            placed[i] = replace(placed[i], at_ns=placed[i + 1].at_ns)
    evidence.transitions[status.station].extend(placed)
