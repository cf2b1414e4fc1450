"""The stations' journals merged into a recording: the messages that never reached the recorder.

A station given ``--journal-dir`` keeps every message it sends in a journal (:mod:`runtime.journal`). A
recorder given ``--journals DIR`` notes the (stream, epoch, seq) of every message it records (as ranges
of sequence numbers: a stream received in order costs one range however long it runs), and when
it stops, before it finishes the file, it writes from the journals of its pair every message that it did
not receive and that was sent while it was recording (from its start to its stop: a journal of an
earlier run in the same directory adds nothing, nor does what a station sent before the recorder
started). So the recording holds everything that was sent, whatever the network dropped.

A recovered message's log time is its send time: on the recorder's ``CLOCK_MONOTONIC`` when the journal
was kept on the recorder's host (the same boot id), otherwise through the two hosts' wall clocks, which
is as good as their synchronisation. The recording's ``journals`` metadata record says which files were
read and how many messages each stream got back, so that a reader can tell a complete network from a
complete record.
"""

from __future__ import annotations

import bisect
import json
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from common.messages import Message, stream_type
from common.wire import WireDecoder
from runtime.journal import JournalError, boot_id, index_records, read_header
from scenarios.recording.schemas import METADATA_JOURNALS

#: Messages written to the sink at a time (each batch is a few chunks).
BATCH = 10_000


class SeqRanges:
    """A set of sequence numbers, kept as sorted, disjoint, inclusive ranges.

    A recorder notes every message it records, millions in a long run: a stream that arrives in order
    extends its last range, in constant time and memory, and only a gap or a late message adds one.
    """

    __slots__ = ("_ends", "_starts")

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._ends: list[int] = []

    @property
    def ranges(self) -> int:
        """How many ranges the set is."""
        return len(self._starts)

    def add(self, seq: int) -> None:
        """Add one sequence number.

        Parameters
        ----------
        seq : int
            It may be in the set already, or anywhere before or after the rest.
        """
        starts, ends = self._starts, self._ends
        if ends and seq == ends[-1] + 1:
            ends[-1] = seq
            return
        at = bisect.bisect_right(starts, seq) - 1  # the last range that starts at or before seq
        if at >= 0 and seq <= ends[at]:
            return
        extends_left = at >= 0 and ends[at] + 1 == seq
        extends_right = at + 1 < len(starts) and starts[at + 1] - 1 == seq
        if extends_left and extends_right:
            ends[at] = ends.pop(at + 1)
            del starts[at + 1]
        elif extends_left:
            ends[at] = seq
        elif extends_right:
            starts[at + 1] = seq
        else:
            starts.insert(at + 1, seq)
            ends.insert(at + 1, seq)

    def contains(self, seqs: np.ndarray) -> np.ndarray:
        """Which of some sequence numbers are in the set.

        Parameters
        ----------
        seqs : numpy.ndarray
            Integers, in any order.

        Returns
        -------
        numpy.ndarray
            A boolean mask of ``seqs``' shape.
        """
        if not self._starts:
            return np.zeros(seqs.shape, dtype=np.bool_)
        starts, ends = np.array(self._starts, dtype=np.int64), np.array(self._ends, dtype=np.int64)
        at = np.searchsorted(starts, seqs, side="right") - 1
        return (at >= 0) & (seqs <= ends[np.maximum(at, 0)])


@dataclass
class Received:
    """The sequence numbers a recorder received, by (key, epoch), and the window it recorded in."""

    start_ns: int
    stop_ns: int | None = None
    seqs: defaultdict[tuple[str, str], SeqRanges] = field(default_factory=lambda: defaultdict(SeqRanges))

    def note(self, key: str, message: Message) -> None:
        """Note one recorded message."""
        self.seqs[key, message.epoch].add(message.seq)


class RecordingWriter(Protocol):
    """Where the merge writes: the recorder's open recording, or a salvaged one being written."""

    def write_many(self, messages: Iterable[tuple[str, Message, int]]) -> None:
        """Record (key, message, log time on the recorder's ``CLOCK_MONOTONIC``), in order."""
        ...

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record after the messages so far."""
        ...


@dataclass
class MergeReport:
    """What a merge read and recovered."""

    files: list[str] = field(default_factory=list)
    recovered: Counter[str] = field(default_factory=Counter)
    #: Journals that could not be read, or held a message that does not decode, with the reason.
    problems: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        """How many messages were recovered, over the streams."""
        return sum(self.recovered.values())

    def describe(self) -> str:
        """One line: how many journals were read and how many messages each stream got back."""
        streams = ", ".join(f"{stream} {count}" for stream, count in sorted(self.recovered.items()))
        return (f"recovered from {len(self.files)} journals: {self.total} messages"
                + (f" ({streams})" if streams else ""))


def _stream_decoders(prefix: str) -> Callable[[str], WireDecoder[Message] | str]:
    """Each key's decoder by its stream's type (made on first use), or why the key has none."""
    decoders: dict[str, WireDecoder[Message] | str] = {}

    def decoder(key: str) -> WireDecoder[Message] | str:
        if key not in decoders:
            kind = stream_type(key[len(prefix):]) if key.startswith(prefix) else None
            decoders[key] = ("not a stream of the pair" if kind is None
                             else WireDecoder(kind, require_finite=False))
        return decoders[key]

    return decoder


def recovered_count(metadata: dict[str, dict[str, str]]) -> int:
    """How many messages a recording got back from the journals, from its metadata records (0 if none).

    Parameters
    ----------
    metadata : dict
        The recording's metadata records by name.

    Returns
    -------
    int
        The sum of the ``journals`` record's counts; 0 without one, or with one that is not ours.
    """
    try:
        return sum(int(count) for count in json.loads(metadata[METADATA_JOURNALS]["recovered"]).values())
    except (KeyError, ValueError, TypeError, AttributeError):
        return 0


def merge_journals(
    paths: Sequence[Path],
    pair: str,
    received: Received,
    recorder_wall_minus_mono_ns: int,
    sink: RecordingWriter,
    decoder: Callable[[str], WireDecoder[Message] | str] | None = None,
) -> MergeReport:
    """Write into ``sink`` every message of ``pair``'s journals that the recorder did not receive.

    Parameters
    ----------
    paths : sequence of Path
        The journals (see :func:`runtime.journal.journal_files`); those of another pair are passed over.
    pair : str
        The recorder's pair.
    received : Received
        What it recorded, and when it started and stopped (on its ``CLOCK_MONOTONIC``).
    recorder_wall_minus_mono_ns : int
        The recorder's wall clock minus its ``CLOCK_MONOTONIC``.
    sink : RecordingWriter
        The recording being written (an open :class:`scenarios.recording.sink.McapSink`).
    decoder : callable, optional
        The recorder's decoder of a key, or why the key is not recorded; by default, the decoder of the
        key's stream (:func:`common.messages.stream_type`).

    Returns
    -------
    MergeReport
        What was read and recovered; the same goes into the recording's ``journals`` metadata.
    """
    report = MergeReport()
    here = boot_id()
    prefix = f"teleop/{pair}/"
    decoder = decoder or _stream_decoders(prefix)
    stop_ns = received.stop_ns if received.stop_ns is not None else np.iinfo(np.int64).max
    for path in paths:
        try:
            data = path.read_bytes()
            header, start = read_header(data, path)
        except (OSError, JournalError) as error:
            report.problems.append(str(error) if isinstance(error, JournalError)
                                   else f"{path}: {error.strerror or error}")
            continue
        if header.pair != pair:
            continue
        report.files.append(path.name)
        shift_ns = 0 if here and header.boot_id == here else (
            int(header.wall_minus_monotonic_ns) - recorder_wall_minus_mono_ns)
        index = index_records(data, start)
        at_ns = index.sent_ns + shift_ns
        wanted = (at_ns >= received.start_ns) & (at_ns <= stop_ns)
        for number, stream in enumerate(index.streams):
            seqs = received.seqs.get((prefix + stream, header.epoch))
            if seqs is not None:
                of_stream = index.stream == number
                wanted[of_stream] &= ~seqs.contains(index.seq[of_stream])
        batch: list[tuple[str, Message, int]] = []
        refused: Counter[str] = Counter()
        for row in np.flatnonzero(wanted):
            stream = index.streams[index.stream[row]]
            key = prefix + stream
            decode = decoder(key)
            offset, length = int(index.offset[row]), int(index.length[row])
            message = decode if isinstance(decode, str) else decode.decode(data[offset:offset + length])
            if isinstance(message, str) or message.epoch != header.epoch:
                refused[f"{stream}: {message if isinstance(message, str) else 'another epoch'}"] += 1
                continue
            batch.append((key, message, int(at_ns[row])))
            report.recovered[stream] += 1
            if len(batch) >= BATCH:
                sink.write_many(batch)
                batch = []
        if batch:
            sink.write_many(batch)
        report.problems.extend(f"{path}: {count} messages of {reason} not recorded"
                               for reason, count in sorted(refused.items()))
    sink.add_metadata(METADATA_JOURNALS, {
        "files": json.dumps(report.files),
        "recovered": json.dumps(dict(sorted(report.recovered.items()))),
        "problems": json.dumps(report.problems),
        "log_time": "of a recovered message: its send time on the station's host, on the recorder's "
                    "CLOCK_MONOTONIC where that host is the recorder's, otherwise through the hosts' wall "
                    "clocks (it was never received)",
    })
    return report
