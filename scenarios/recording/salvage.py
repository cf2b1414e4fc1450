"""Salvage: a cut-off recording (a killed recorder) rewritten as a valid MCAP file.

Given the stations' journals (``--journals DIR``), the salvaged file also gets what the killed recorder
never wrote: every message of its pair that a journal holds, sent from the recorder's start on, that the
cut-off file lacks (:mod:`scenarios.recording.journal_merge`). A killed recorder loses the open chunk and
everything sent after its death; the stations' journals hold both.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO

import msgspec
from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.records import Message as McapMessage

from common.messages import Message
from runtime.journal import journal_files
from scenarios.recording.journal_merge import MergeReport, Received, merge_journals
from scenarios.recording.mcap_file import NO_SPAN_LIMIT_NS, McapFile
from scenarios.recording.reader import LinearWalk, RecordingError, open_mcap
from scenarios.recording.schemas import (
    MESSAGE_TYPES,
    METADATA_RUN,
    METADATA_SALVAGE,
    SEQUENCE_MODULUS,
    JsonForm,
)
from scenarios.recording.sink import CHUNK_SIZE_BYTES, ChannelTable
from scenarios.recording.timeline import WALL_MINUS_MONOTONIC, ReceiptTimeline
from scenarios.whole_file import partial_path

#: Messages handed to the writer at a time.
_BATCH = 256


#: The file, beside a real-time run's cut-off recording, that holds it salvaged with the stations' journals
#: (the runner's summary, and the fault suite's kill of the recorder, write it there).
SALVAGED_NAME = "salvaged.mcap"


def salvaged_path(recording: Path) -> Path:
    """Where a real-time run's cut-off recording is salvaged: :data:`SALVAGED_NAME` beside it.

    Parameters
    ----------
    recording : Path
        The run's recording.

    Returns
    -------
    Path
        The salvaged file's path.
    """
    return recording.with_name(SALVAGED_NAME)


@dataclass
class Salvaged:
    """What a salvage wrote."""

    #: Messages copied from the cut-off recording.
    messages: int
    #: What the journals gave back, when they were given.
    merged: MergeReport | None = None


class _Envelope(msgspec.Struct):
    """The fields of a recorded message that say which message it is."""

    epoch: str
    seq: int


def salvage(src: Path | str, dst: Path | str, journals: Sequence[Path] = ()) -> Salvaged:
    """Rewrite every readable record of a (cut-off) recording as a valid MCAP file.

    Schemas, channels, metadata, attachments and every message of the complete chunks are copied in
    file order, with their log and publish times and sequence numbers, and a ``salvage`` metadata
    record says where they came from. With ``journals``, the messages of the recording's pair that the
    journals in those directories hold and the file lacks follow, and a ``journals`` metadata record
    says what they gave back. ``dst`` is written next to itself and renamed into place, so it is never
    left half-written.

    Parameters
    ----------
    src : Path or str
        The recording to read (complete or not).
    dst : Path or str
        The file to write; must not be ``src``.
    journals : sequence of Path
        Directories of the stations' journals (a real-time run's ``OUT/logs``); none by default.

    Returns
    -------
    Salvaged
        The number of messages copied, and what the journals gave back.

    Raises
    ------
    RecordingError
        When ``src`` cannot be read or is not MCAP, a directory of ``journals`` is not one, ``src`` is not
        a real-time recording of a pair when ``journals`` are given, or ``dst`` is ``src`` or cannot be
        written.
    """
    if not os.fspath(dst):
        # Path("") is ".", which would be reported as a directory the user never named.
        raise RecordingError("OUT.mcap: the path is empty; give the file to write")
    if os.fspath(dst).endswith(os.sep):
        raise RecordingError(f"{dst}: names a directory (it ends with {os.sep}); give the file to write")
    src, dst = Path(src), Path(dst)
    for directory in journals:
        if not directory.is_dir():
            raise RecordingError(f"{directory}: no such directory (of the stations' journals)")
    if dst.is_dir():
        raise RecordingError(f"{dst}: cannot write: it is a directory; give the file to write")
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise RecordingError(f"{dst}: the output must not be the recording being salvaged")
    partial = partial_path(dst)
    # Checked here, as the errors of open() would name the temporary file rather than the user's.
    if partial.is_dir():
        raise RecordingError(f"{dst}: cannot write: {partial}, where it is written first, is a directory")
    if partial.exists() and src.exists() and os.path.samefile(src, partial):
        # Opening the temporary file for writing would empty the recording being read.
        raise RecordingError(f"{dst}: cannot write: {partial}, where it is written first, is the recording "
                             "being salvaged")
    stream = open_mcap(src)

    def discard_partial() -> None:
        # The error being handled is the one to report; a failed clean-up (the file was never created,
        # its directory is not one) must not replace it.
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)

    try:
        with stream, open(partial, "wb") as out:
            salvaged = _copy(LinearWalk(stream), out, src, journals)
        os.replace(partial, dst)
    except OSError as error:
        discard_partial()
        reason = error.strerror or str(error)
        if isinstance(error, FileNotFoundError) and not dst.parent.exists():
            reason = f"no directory {dst.parent}"
        # Named by the user's path: the temporary file next to it is an implementation detail.
        raise RecordingError(f"{dst}: cannot write: {reason}") from None
    except BaseException:  # KeyboardInterrupt included: no temporary file is left behind
        discard_partial()
        raise
    return salvaged


def _copy(walk: LinearWalk, out: IO[bytes], src: Path, journals: Sequence[Path]) -> Salvaged:
    """Write every record of the walk into a new file, then what the journals add, then the metadata.

    Schemas and channels are numbered anew as they come; a message whose channel never came is left out.
    The records keep their order in the file: the messages gathered for a batch are written before any
    other record. With journals, each copied message of a known stream is noted by (topic, epoch, seq).
    """
    file: McapFile | None = None
    schema_ids: dict[int, int] = {0: 0}  # 0: a channel without a schema
    schema_names: dict[int, str] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}  # of the copied channels whose messages are noted, by their new id
    batch: list[tuple[int, int, int, int, bytes]] = []
    messages = 0
    table: ChannelTable | None = None
    run: dict[str, str] = {}
    received = Received(0)
    envelope = msgspec.json.Decoder(_Envelope)
    first_log_ns = 2**64  # the earliest log time copied
    for record in walk.records():
        if isinstance(record, Header):
            file = McapFile(out, f"{record.library}; salvaged by sensorless-teleop",
                            chunk_span_ns=NO_SPAN_LIMIT_NS, chunk_size_bytes=CHUNK_SIZE_BYTES,
                            profile=record.profile)
            table = ChannelTable(file)
            continue
        if file is None or table is None:  # a valid file starts with its header; the walk yields it first
            raise RecordingError(f"{src}: no MCAP header")
        if isinstance(record, McapMessage):
            channel = channel_ids.get(record.channel_id)
            if channel is not None:
                batch.append((channel, record.sequence, record.log_time, record.publish_time, record.data))
                first_log_ns = min(first_log_ns, record.log_time)
                topic = topics.get(channel)
                if topic is not None and journals:
                    _note(received, topic, envelope, record.data)
            if len(batch) >= _BATCH:
                messages += _write(file, batch)
            continue
        messages += _write(file, batch)
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = file.register_schema(record.name, record.encoding, record.data)
                schema_names[schema_ids[record.id]] = record.name
        elif isinstance(record, Channel):
            if record.id not in channel_ids and record.schema_id in schema_ids:
                schema_id = schema_ids[record.schema_id]
                channel = channel_ids[record.id] = file.register_channel(
                    record.topic, record.message_encoding, schema_id, dict(record.metadata))
                kind = MESSAGE_TYPES.get(schema_names.get(schema_id, ""))
                if kind is not None:
                    table.adopt(record.topic, kind, schema_id, channel)
                    topics[channel] = record.topic
        elif isinstance(record, Metadata):
            if record.name == METADATA_RUN:
                run = dict(record.metadata)
            file.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            file.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                record.data)
    if file is None or table is None:
        raise RecordingError(f"{src}: {walk.problem or 'no MCAP header'}")
    messages += _write(file, batch)
    merged = _merge(file, table, run, received, first_log_ns, journals, src) if journals else None
    file.add_metadata(METADATA_SALVAGE, {
        "source": str(src),
        "source_complete": str(walk.complete).lower(),
        "problem": walk.problem or ("" if walk.complete else "the file ends before its footer"),
        "messages": str(messages),
    })
    file.finish()
    return Salvaged(messages, merged)


def _note(received: Received, topic: str, envelope: msgspec.json.Decoder, data: bytes) -> None:
    """Note a copied message as received (one that does not decode is not one the journals could hold)."""
    try:
        found = envelope.decode(data)
    except msgspec.DecodeError:
        return
    received.seqs[topic, found.epoch].add(found.seq)


def _merge(file: McapFile, table: ChannelTable, run: dict[str, str], received: Received, first_log_ns: int,
           journals: Sequence[Path], src: Path) -> MergeReport:
    """Write what the journals hold and the file lacks, sent from the recorder's start on.

    Or from the file's earliest log time, if that is earlier: a message as late as one the recording
    holds belongs to its run, whatever the start its writer noted.
    """
    try:
        pair = run["pair"]
        wall_minus_mono_ns, started_wall_ns = int(run[WALL_MINUS_MONOTONIC]), int(run["started_wall_ns"])
    except (KeyError, ValueError):
        pair = ""
    if not pair:  # an offline recording has an empty one
        raise RecordingError(f"{src}: not a real-time recording of a pair (its '{METADATA_RUN}' metadata "
                             "lacks the pair and the recorder's clocks), so no journal can be matched to it")
    # On the recorder's CLOCK_MONOTONIC; it was killed, so the window has no end.
    received.start_ns = min(started_wall_ns, first_log_ns) - wall_minus_mono_ns
    writer = _RecoveredWriter(file, table, wall_minus_mono_ns)
    return merge_journals(journal_files(journals), pair, received, wall_minus_mono_ns, writer)


class _RecoveredWriter:
    """The merge's writer into the salvaged file: the recorder's log times, on the copied channels."""

    def __init__(self, file: McapFile, table: ChannelTable, wall_minus_mono_ns: int) -> None:
        self._file, self._table = file, table
        self._timeline = ReceiptTimeline(wall_minus_mono_ns)
        self._encode = JsonForm().encode

    def write_many(self, messages: Iterable[tuple[str, Message, int]]) -> None:
        """Write recovered messages, each at its send time on the recorder's clock."""
        log_time, publish_time = self._timeline.log_time_ns, self._timeline.publish_time_ns
        self._file.add_messages([(self._table.channel(topic, type(message)), message.seq % SEQUENCE_MODULUS,
                                  log_time(at_ns), publish_time(topic, message), self._encode(message))
                                 for topic, message, at_ns in messages])

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record after the messages so far."""
        self._file.finish_chunk()
        self._file.add_metadata(name, data)


def _write(file: McapFile, batch: list[tuple[int, int, int, int, bytes]]) -> int:
    """Hand the batch to the file and empty it; how many messages it held."""
    if batch:
        file.add_messages(batch)
    count = len(batch)
    batch.clear()
    return count
