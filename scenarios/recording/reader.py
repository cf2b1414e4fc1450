"""Reading a recording back, complete or cut off: its metadata, its messages, the run's trace.

A file the standard seeking reader opens is read with it; one that it refuses (a cut-off file: no
footer, no summary) is read linearly through its last complete chunk.
"""

from __future__ import annotations

import os
import stat
import struct
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import msgspec
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk

from common.config import Scenario
from common.messages import Message
from scenarios.recording.mcap_file import MAGIC
from scenarios.recording.schemas import (
    MESSAGE_ENCODING,
    MESSAGE_TYPES,
    METADATA_RUN,
    METADATA_SALVAGE,
    METADATA_SCENARIO,
    JsonForm,
)
from scenarios.report.trace import Trace, TraceBuilder

#: What a damaged or cut-off file can raise while it is read: short reads end in ``EndOfFile`` or a short
#: ``struct.unpack``; a partly written chunk fails its CRC (``ValueError``) or zstd's decompression; the
#: seeking reader's seek to the footer fails on a file shorter than a footer (``OSError``).
_DAMAGE = (McapError, struct.error, ValueError, EOFError, OSError, zstandard.ZstdError)


class RecordingError(Exception):
    """A recording that cannot be read: the message names the file and the reason."""


@dataclass(frozen=True)
class RecordedMessage:
    """One message of a recording, decoded."""

    key: str
    message: Message
    log_time_ns: int
    publish_time_ns: int
    sequence: int


#: What msgspec raises for a payload it cannot decode (RecursionError: absurdly deep nesting).
_UNDECODABLE = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)


class _MessageDecoder:
    """JSON payloads back into message Structs, by schema name (or the schema's title)."""

    def __init__(self) -> None:
        self._form = JsonForm()

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Message | None:
        if schema is None or channel.message_encoding != MESSAGE_ENCODING:
            return None
        kind = MESSAGE_TYPES.get(schema.name)
        if kind is None:
            try:
                kind = MESSAGE_TYPES.get(msgspec.json.decode(schema.data).get("title", ""))
            except (*_UNDECODABLE, AttributeError):
                return None
            if kind is None:
                return None
        return self._form.decode(kind, data)


def _describe_damage(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    if isinstance(error, (EndOfFile, struct.error, EOFError)):
        return "the file ends in the middle of a record"
    return f"{type(error).__name__}: {text}"


def open_mcap(path: Path) -> IO[bytes]:
    """Open a file for reading, checking that it is a regular file that starts like an MCAP file.

    A pipe (``<(cat rec.mcap)``) or a FIFO is refused before it is opened: a recording is read with
    seeks, and opening a FIFO that nothing writes to would wait for ever.
    """
    try:
        mode = os.stat(path).st_mode
        if stat.S_ISDIR(mode):
            raise RecordingError(f"{path}: a directory, not a recording")
        if not stat.S_ISREG(mode):
            raise RecordingError(f"{path}: not a regular file (a recording is read with seeks: give the "
                                 "file itself, not a pipe or a device)")
        stream = open(path, "rb")  # noqa: SIM115 (the caller closes it)
    except OSError as error:
        raise RecordingError(f"{path}: cannot open: {error.strerror or error}") from None
    magic = stream.read(len(MAGIC))
    stream.seek(0)
    if magic != MAGIC:
        stream.close()
        reason = "the file is empty" if not magic else "not an MCAP file (no MCAP magic at its start)"
        raise RecordingError(f"{path}: {reason}")
    return stream


class LinearWalk:
    """Every record of an MCAP file in file order, through its last complete chunk.

    Used when the seeking reader refuses a file (a cut-off file has no footer or summary). It is what
    ``mcap.reader.NonSeekingReader`` does, over the same :class:`mcap.stream_reader.StreamReader`, but
    in one pass that also yields the metadata records, and with each chunk's CRC checked before any of
    its messages is yielded, so that a half-written last chunk is left out whole rather than half read.
    """

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream
        self.complete = False
        self.problem = ""

    def records(self) -> Iterator[Header | Metadata | Schema | Channel | McapMessage | Attachment]:
        """The records, in file order; afterwards ``complete`` and ``problem`` say how the walk ended."""
        reader = StreamReader(self._stream, emit_chunks=True)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    yield from breakup_chunk(record, validate_crc=True)  # type: ignore[misc]
                elif isinstance(record, (Header, Metadata, Schema, Channel, McapMessage, Attachment)):
                    yield record
                elif isinstance(record, Footer):
                    self.complete = True
        except _DAMAGE as error:
            self.problem = _describe_damage(error)


@dataclass
class RecordingScan:
    """One pass over a recording: the metadata, and the messages in file order.

    Iterate over it for the messages (:class:`RecordedMessage`); afterwards ``metadata``,
    ``truncated``, ``problem`` and ``undecodable`` describe what was found. A file the standard seeking
    reader opens is read with it; one that it refuses (a cut-off file: no footer, no summary) is read
    linearly through its last complete chunk, and ``truncated`` is then true.

    Parameters
    ----------
    path : Path
        The recording.
    """

    path: Path
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    problem: str = ""
    undecodable: int = 0

    def __iter__(self) -> Iterator[RecordedMessage]:
        decoder = _MessageDecoder()
        stream = open_mcap(self.path)
        with stream:
            seeking = self._seeking(stream)
            if seeking is not None:
                yield from self._from_seeking(seeking, decoder)
                return
            stream.seek(0)
            yield from self._from_linear(stream, decoder)

    def _seeking(self, stream: IO[bytes]) -> SeekingReader | None:
        """The standard seeking reader, if it accepts the file (it needs the footer and the summary)."""
        try:
            reader = SeekingReader(stream)
            summary = reader.get_summary()
        except _DAMAGE:
            return None
        if summary is None or not summary.chunk_indexes:
            return None
        return reader

    def _from_seeking(self, reader: SeekingReader, decoder: _MessageDecoder) -> Iterator[RecordedMessage]:
        try:
            for record in reader.iter_metadata():
                self.metadata[record.name] = dict(record.metadata)
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                decoded = decoder.decode(schema, channel, message.data)
                if decoded is None:
                    self.undecodable += 1
                    continue
                yield RecordedMessage(channel.topic, decoded, message.log_time, message.publish_time,
                                      message.sequence)
        except _DAMAGE as error:
            self.truncated, self.problem = True, _describe_damage(error)

    def _from_linear(self, stream: IO[bytes], decoder: _MessageDecoder) -> Iterator[RecordedMessage]:
        walk = LinearWalk(stream)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for record in walk.records():
            if isinstance(record, McapMessage):
                channel = channels.get(record.channel_id)
                decoded = None if channel is None else decoder.decode(
                    schemas.get(channel.schema_id), channel, record.data)
                if decoded is None or channel is None:
                    self.undecodable += 1
                    continue
                yield RecordedMessage(channel.topic, decoded, record.log_time, record.publish_time,
                                      record.sequence)
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
        self.truncated = not walk.complete
        self.problem = walk.problem or ("" if walk.complete else "the file ends before its footer")


@dataclass(frozen=True)
class Recording:
    """What :func:`read_recording` found in a recording."""

    path: Path
    scenario: Scenario
    mode: str
    pair: str
    metadata: dict[str, dict[str, str]]
    trace: Trace
    truncated: bool  # cut off (or damaged): only the complete chunks were read
    problem: str  # why reading stopped early; empty for a complete file
    messages_read: int
    messages_per_key: dict[str, int]
    undecodable: int  # messages of unknown schema or encoding, or whose payload would not decode
    salvaged: bool  # the file was rewritten by :func:`scenarios.recording.salvage.salvage`


def read_recording(path: Path | str) -> Recording:
    """Read a recording, complete or cut off, into the scenario and the run's trace.

    Parameters
    ----------
    path : Path or str
        An MCAP file written by :class:`scenarios.recording.sink.McapSink` (or salvaged).

    Returns
    -------
    Recording
        The scenario, the mode, the trace built from the messages (so that
        :func:`scenarios.report.summary.summarize` works on it), and whether the file was cut off.

    Raises
    ------
    RecordingError
        When the file is missing or unreadable, is not MCAP, or holds no valid scenario metadata.
    """
    path = Path(path)
    scan = RecordingScan(path)
    builder = TraceBuilder()
    counts: Counter[str] = Counter()
    for recorded in scan:
        builder.write(recorded.key, recorded.message, recorded.log_time_ns)
        counts[recorded.key] += 1
    scenario_record = scan.metadata.get(METADATA_SCENARIO)
    if scenario_record is None or "scenario_json" not in scenario_record:
        where = " (it was cut off before its metadata)" if scan.truncated else ""
        raise RecordingError(f"{path}: no '{METADATA_SCENARIO}' metadata record with the scenario{where}")
    try:
        scenario = msgspec.json.decode(scenario_record["scenario_json"], type=Scenario)
    except (msgspec.DecodeError, msgspec.ValidationError) as error:
        raise RecordingError(f"{path}: the scenario in its metadata is not valid: {error}") from None
    run = scan.metadata.get(METADATA_RUN, {})
    return Recording(
        path=path,
        scenario=scenario,
        mode=run.get("mode", "unknown"),
        pair=run.get("pair", ""),
        metadata=scan.metadata,
        trace=builder.trace(),
        truncated=scan.truncated,
        problem=scan.problem,
        messages_read=sum(counts.values()),
        messages_per_key=dict(counts),
        undecodable=scan.undecodable,
        salvaged=METADATA_SALVAGE in scan.metadata,
    )

