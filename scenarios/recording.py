"""The MCAP recording of a run (DESIGN 3.5): writing it, reading it back (cut off or not), salvaging it.

A recording that was cut off (a killed recorder) is read through its last complete chunk, and
:func:`salvage` rewrites it as a valid file.

Layout of a recording:

- one channel per key (topic = the Zenoh key, e.g. ``teleop/<pair>/master/state``), message encoding
  ``json``, with a ``jsonschema`` schema generated from the message's msgspec Struct (schema name = the
  Struct's name, e.g. ``MasterState``; the top level is ``"type": "object"`` as Foxglove requires);
- ``log_time`` = when the message was received (offline: the virtual time from 0; the recorder process:
  its ``CLOCK_MONOTONIC``), ``publish_time`` = the sender's ``mono_ns``, ``sequence`` = the message's
  ``seq`` modulo 2**32;
- metadata records ``scenario`` (``name``, and ``scenario_json``: the validated Scenario struct as JSON,
  which decodes back into :class:`common.config.Scenario`), ``run`` (``mode``, ``pair``, the time base of
  each timestamp) and ``versions`` (python, numpy, zenoh, msgspec, mcap, zstandard, this package), all
  written, and flushed, before the first message;
- zstd-compressed chunks, each closed at most :data:`FLUSH_INTERVAL_NS` (100 ms) after its first
  message, in log time and in wall time, so that a killed writer loses at most that much.

**Sequence numbers.** MCAP's ``sequence`` field is an unsigned 32-bit integer; a message's ``seq`` is not
bounded (the stations count from 0 per stream and epoch, which passes 2**32 after 49 days at 1 kHz). The
field holds ``seq mod 2**32``, as a wrapping 32-bit publisher counter would, and the exact value is always
in the message itself (its ``seq`` field), which is what :func:`read_recording` uses.

**Non-finite numbers.** JSON has no NaN or infinity; msgspec writes them as ``null``. The schemas
therefore allow ``null`` for every float field, and the reader turns ``null`` back into NaN.
"""

from __future__ import annotations

import contextlib
import math
import os
import platform
import stat
import struct
import threading
import time
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from importlib import metadata as package_metadata
from pathlib import Path
from typing import IO, Any

import msgspec
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from common.config import Scenario
from common.messages import (
    ClockPing,
    ClockPong,
    EmergencyStop,
    LinkDecision,
    MasterState,
    Message,
    SlaveFeedback,
    SlaveTruth,
    Status,
)
from scenarios.trace import Trace, TraceBuilder

#: Every message type a recording may hold, by schema name.
MESSAGE_TYPES: dict[str, type[Message]] = {
    kind.__name__: kind
    for kind in (MasterState, SlaveFeedback, SlaveTruth, LinkDecision, Status, EmergencyStop, ClockPing,
                 ClockPong)
}
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: A chunk is closed at most this long after its first message, in log time and in wall time.
FLUSH_INTERVAL_NS = 100_000_000
#: How often a writer that may sit idle must call :meth:`McapSink.flush_if_due`.
FLUSH_POLL_NS = 10_000_000
#: MCAP's sequence field is a uint32 (see the module docstring).
SEQUENCE_MODULUS = 2**32
#: A chunk that grows past this many bytes is closed early.
CHUNK_SIZE_BYTES = 1 << 20
#: MCAP's channel ids are uint16, and the writer numbers channels from 1.
MAX_CHANNELS = 2**16 - 1
_MAGIC = b"\x89MCAP0\r\n"
#: Timestamps are uint64 in MCAP.
_U64_MAX = 2**64 - 1
#: A Message record up to its data: opcode, record length, channel id, sequence, log and publish time.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_OPCODE_MESSAGE = int(Opcode.MESSAGE)
#: A Message record's length counts its fields after the opcode and length: 22 bytes, then the data.
_MESSAGE_FIXED_BYTES = _MESSAGE_HEADER.size - 9

METADATA_SCENARIO = "scenario"
METADATA_RUN = "run"
METADATA_VERSIONS = "versions"
METADATA_SALVAGE = "salvage"

#: What a damaged or cut-off file can raise while it is read: short reads end in ``EndOfFile`` or a short
#: ``struct.unpack``; a partly written chunk fails its CRC (``ValueError``) or zstd's decompression; the
#: seeking reader's seek to the footer fails on a file shorter than a footer (``OSError``).
_DAMAGE = (McapError, struct.error, ValueError, EOFError, OSError, zstandard.ZstdError)


def json_schema(kind: type[Message]) -> dict[str, Any]:
    """The JSON schema of a message type, with the root definition at the top level.

    ``msgspec.json.schema`` returns ``{"$ref": "#/$defs/Name", "$defs": {...}}``; Foxglove needs
    ``"type": "object"`` at the top, so the root definition is inlined (other definitions, if any, stay
    under ``$defs``). Float fields also accept ``null``, which is how JSON carries NaN and infinity.

    Parameters
    ----------
    kind : type
        A message Struct.

    Returns
    -------
    dict
        A JSON Schema (draft 2020-12) whose top level is ``{"type": "object", ...}``.
    """
    generated = msgspec.json.schema(kind)
    definitions = dict(generated.get("$defs", {}))
    reference = generated.get("$ref", "")
    root = definitions.pop(reference.rsplit("/", 1)[-1]) if reference else generated
    schema: dict[str, Any] = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    if definitions:
        schema["$defs"] = definitions
    for struct_field in msgspec.structs.fields(kind):
        if struct_field.type is float:
            prop = schema["properties"][struct_field.encode_name]
            prop["type"] = ["number", "null"]
            prop["description"] = "null when the value was not finite (JSON has no NaN or infinity)"
    return schema


def versions() -> dict[str, str]:
    """The versions of Python and of the packages a recording depends on.

    Returns
    -------
    dict
        Name to version; ``"unknown"`` for a package whose metadata cannot be found.
    """
    found = {"python": platform.python_version()}
    for name, distribution in (("numpy", "numpy"), ("zenoh", "eclipse-zenoh"), ("msgspec", "msgspec"),
                               ("mcap", "mcap"), ("zstandard", "zstandard"),
                               ("sensorless-teleop", "sensorless-teleop")):
        try:
            found[name] = package_metadata.version(distribution)
        except package_metadata.PackageNotFoundError:
            found[name] = "unknown"
    return found


def _u64(value: int) -> int:
    """Clamp a timestamp into MCAP's uint64 (a hostile or offset clock must not crash the writer)."""
    return value if 0 <= value <= _U64_MAX else min(max(value, 0), _U64_MAX)


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class _McapFile:
    """An MCAP file as :class:`mcap.writer.Writer` lays one out, with a cheaper way in for messages.

    ``Writer.add_message`` costs several microseconds a message (a record object, index and statistics
    updates and several small writes each time); here a message is one ``struct.pack`` appended to the
    open chunk, in a loop over a batch, and everything else is derived once per chunk from its message
    indexes. The layout is the library's: the header and the metadata records, then zstd chunks (the
    schema and channel records registered since the last chunk, then messages), each followed by one
    message index record per channel; at the end, the data end record, the summary (schemas, channels,
    statistics, chunk indexes, metadata indexes, summary offsets) and the footer. Records other than
    messages and message indexes are built by ``mcap.records``. A chunk closed by either of the rules
    below, or by :meth:`flush`, is handed to the operating system at once.

    Parameters
    ----------
    stream : file object
        Where the file goes, opened for binary writing at its start.
    library : str
        The header's library field.
    chunk_span_ns : int
        A message this much log time after the open chunk's earliest closes the chunk first.
    chunk_size_bytes : int
        A chunk whose records grow past this size is closed after the batch.
    """

    def __init__(self, stream: IO[bytes], library: str, chunk_span_ns: int, chunk_size_bytes: int) -> None:
        self._stream = stream
        self._span_ns = chunk_span_ns
        self._size_bytes = chunk_size_bytes
        self._compressor = zstandard.ZstdCompressor()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        # The chunk indexes go to the summary at the end. Kept as the records' bytes: as objects they
        # cost some 2 kB a chunk, 10 MB in a 10 minute recording at 10 chunks a second.
        self._chunk_index_records = bytearray()
        self._chunk_count = 0
        self._start_time: int | None = None
        self._end_time = 0
        self._message_counts: Counter[int] = Counter()  # of the chunks written, per channel id
        # The open chunk: its records, per channel its index entries as flat (log time, offset) pairs
        # (empty while it holds no message), and its earliest log time.
        self._records = bytearray()
        self._message_indexes: dict[int, list[int]] = {}
        self._chunk_start_time = 0
        stream.write(_MAGIC)
        stream.write(_record_bytes(Header(profile="", library=library)))

    @property
    def chunk_open(self) -> bool:
        """Whether a chunk holds messages not yet written."""
        return bool(self._message_indexes)

    @property
    def chunk_count(self) -> int:
        """How many chunks were written."""
        return self._chunk_count

    def messages_per_topic(self) -> Counter[str]:
        """How many messages were added, per channel topic (the open chunk's included)."""
        counts: Counter[str] = Counter()
        for channel_id, count in self._message_counts.items():
            counts[self._channels[channel_id - 1].topic] += count
        for channel_id, entries in self._message_indexes.items():
            counts[self._channels[channel_id - 1].topic] += len(entries) // 2
        return counts

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record, straight to the stream (the recording's are written before any chunk)."""
        offset = self._stream.tell()
        record = _record_bytes(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema record to the open chunk; its id."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._records += _record_bytes(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        """Add a channel record to the open chunk; its id (ValueError past MCAP's 65535 channels)."""
        if len(self._channels) >= MAX_CHANNELS:
            raise ValueError(f"cannot record {topic}: MCAP allows at most {MAX_CHANNELS} channels")
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          metadata={}, schema_id=schema_id)
        self._channels.append(channel)
        self._records += _record_bytes(channel)
        return channel.id

    def add_messages(self, messages: Iterable[tuple[int, int, int, int, bytes]]) -> None:
        """Append message records to the open chunk, closing chunks by log-time span and by size.

        Parameters
        ----------
        messages : iterable of (int, int, int, int, bytes)
            Channel id, sequence (uint32), log time and publish time (clamped here into uint64), and
            the data.
        """
        records, indexes, start = self._records, self._message_indexes, self._chunk_start_time
        for channel_id, sequence, log_time, publish_time, data in messages:
            if not indexes:
                start = log_time
            elif log_time - start >= self._span_ns:
                self.flush()  # empties records and indexes in place
                start = log_time
            elif log_time < start:
                start = log_time
            try:
                header = _MESSAGE_HEADER.pack(_OPCODE_MESSAGE, _MESSAGE_FIXED_BYTES + len(data), channel_id,
                                              sequence, log_time, publish_time)
            except struct.error:
                log_time, publish_time = _u64(log_time), _u64(publish_time)
                header = _MESSAGE_HEADER.pack(_OPCODE_MESSAGE, _MESSAGE_FIXED_BYTES + len(data), channel_id,
                                              sequence, log_time, publish_time)
            index = indexes.get(channel_id)
            if index is None:
                index = indexes[channel_id] = []
            index += (log_time, len(records))
            records += header
            records += data
        self._chunk_start_time = start
        if len(records) > self._size_bytes:
            self.flush()

    def finish_chunk(self) -> None:
        """Write the open chunk and its message indexes, if it holds a message."""
        if not self._message_indexes:
            return
        records = bytes(self._records)
        compressed = self._compressor.compress(records)
        # Every log time of the chunk is in its indexes, at the even positions.
        start = min(min(entries[::2]) for entries in self._message_indexes.values())
        end = max(max(entries[::2]) for entries in self._message_indexes.values())
        chunk_start = self._stream.tell()
        chunk = _record_bytes(Chunk(
            compression="zstd", data=compressed, message_start_time=start, message_end_time=end,
            uncompressed_crc=zlib.crc32(records), uncompressed_size=len(records)))
        indexes = bytearray()
        index_offsets: dict[int, int] = {}
        for channel_id, entries in self._message_indexes.items():
            index_offsets[channel_id] = chunk_start + len(chunk) + len(indexes)
            indexes += struct.pack(f"<BQHI{len(entries)}Q", Opcode.MESSAGE_INDEX, 6 + 8 * len(entries),
                                   channel_id, 8 * len(entries), *entries)
            self._message_counts[channel_id] += len(entries) // 2
        self._stream.write(chunk)
        self._stream.write(indexes)
        self._chunk_index_records += _record_bytes(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=len(chunk), message_index_offsets=index_offsets, message_index_length=len(indexes),
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(records)))
        self._chunk_count += 1
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._records.clear()
        self._message_indexes.clear()

    def flush(self) -> None:
        """Write the open chunk and hand everything to the operating system."""
        self.finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """Write the open chunk, the summary and the footer (the stream stays open)."""
        self.finish_chunk()
        self._stream.write(_record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._stream.tell()
        summary = bytearray()
        offsets: list[SummaryOffset] = []
        statistics = Statistics(
            message_count=sum(self._message_counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=self._chunk_count,
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts=dict(self._message_counts))
        groups: list[tuple[Opcode, list[Any] | bytearray]] = [
            (Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_index_records),
            (Opcode.METADATA_INDEX, self._metadata_indexes)]
        for opcode, records in groups:
            if records:
                group_start = len(summary)
                if isinstance(records, bytearray):
                    summary += records
                else:
                    for record in records:
                        summary += _record_bytes(record)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                             group_length=len(summary) - group_start))
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += _record_bytes(offset)
        # The footer's CRC covers the summary and the footer's fields up to summary_offset_start.
        footer_prefix = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        summary_crc = zlib.crc32(footer_prefix, zlib.crc32(summary))
        self._stream.write(summary)
        self._stream.write(_record_bytes(Footer(summary_start=summary_start,
                                                summary_offset_start=summary_offset_start,
                                                summary_crc=summary_crc)))
        self._stream.write(_MAGIC)


class McapSink:
    """Writes every message of a run to one MCAP file (a :class:`scenarios.sink.MessageSink`).

    Thread-safe: a receiving thread may call :meth:`write` while another calls :meth:`flush_if_due`.
    The header and the metadata are handed to the operating system before the constructor returns
    (flushed, not fsynced: a killed process loses none of it, a power cut may). Every chunk is closed
    at most :data:`FLUSH_INTERVAL_NS` after its first message, in log time (checked at each write) and
    in wall time (checked at each write and by :meth:`flush_if_due`, which a writer that may receive
    nothing for a while must call every :data:`FLUSH_POLL_NS`). A writer that queues messages before
    writing them says when the oldest was received (:meth:`write_many`), and the wall time counts from
    there.

    Parameters
    ----------
    path : Path or str
        The file to create (overwritten if it exists).
    scenario : Scenario
        The scenario, stored in the ``scenario`` metadata record.
    mode : str
        ``"offline"`` or ``"realtime"``, stored in the ``run`` metadata record.
    pair : str
        The pair id, stored in the ``run`` metadata record.
    flush_interval_ns : int
        The longest time a message may stay in an open chunk.
    chunk_size_bytes : int
        A chunk that grows past this size is closed early.

    Raises
    ------
    OSError
        When the file cannot be created.
    """

    def __init__(
        self,
        path: Path | str,
        scenario: Scenario,
        mode: str,
        pair: str = "",
        flush_interval_ns: int = FLUSH_INTERVAL_NS,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
    ) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._stream: IO[bytes] | None = open(self.path, "wb")  # noqa: SIM115 (held until close())
        self._file = _McapFile(self._stream, f"sensorless-teleop {versions()['sensorless-teleop']}",
                               chunk_span_ns=flush_interval_ns, chunk_size_bytes=chunk_size_bytes)
        self._file.add_metadata(METADATA_SCENARIO, {
            "name": scenario.name,
            "scenario_json": msgspec.json.encode(scenario).decode(),
        })
        self._file.add_metadata(METADATA_RUN, {
            "mode": mode,
            "pair": pair,
            "started_wall_ns": str(time.time_ns()),
            "log_time": "receive time in ns (offline: virtual time from 0; realtime: the recorder's "
                        "CLOCK_MONOTONIC)",
            "publish_time": "the sender's mono_ns",
            "sequence": "the message's seq modulo 2**32; the exact seq is in the message",
        })
        self._file.add_metadata(METADATA_VERSIONS, versions())
        self._file.flush()
        self._encode = msgspec.json.Encoder().encode
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, tuple[type[Message], int]] = {}
        self._typed_channels: dict[tuple[str, type[Message]], int] = {}
        # The wall-clock rule closes a chunk one poll early, so that a poll every FLUSH_POLL_NS keeps
        # every message within flush_interval_ns of the disk.
        self._wall_interval_ns = max(flush_interval_ns - FLUSH_POLL_NS, 0)
        # When (CLOCK_MONOTONIC) the open chunk's oldest message was received: the wall-clock rule's origin.
        self._chunk_received_ns = 0

    def _channel(self, key: str, kind: type[Message]) -> int:
        """Register the channel of a key (and its type's schema) on first use."""
        channel_id = self._typed_channels.get((key, kind))
        if channel_id is None:
            schema_id = self._schemas.get(kind)
            if schema_id is None:
                data = msgspec.json.encode(json_schema(kind))
                schema_id = self._schemas[kind] = self._file.register_schema(
                    kind.__name__, SCHEMA_ENCODING, data)
            channel_id = self._file.register_channel(key, MESSAGE_ENCODING, schema_id)
            self._typed_channels[(key, kind)] = channel_id
        self._channels[key] = (kind, channel_id)
        return channel_id

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Record one message.

        Parameters
        ----------
        key : str
            The key it was seen on: its channel's topic.
        message : Message
            The message; its ``mono_ns`` is the publish time and its ``seq`` the sequence number.
        log_time_ns : int
            When it was received.

        Raises
        ------
        ValueError
            When the sink is closed, or the key would be channel number 65536.
        """
        self.write_many(((key, message, log_time_ns),))

    def write_many(self, messages: Iterable[tuple[str, Message, int]],
                   received_ns: int | None = None) -> None:
        """Record messages in order, as :meth:`write` would one by one, at a fraction of the cost.

        Parameters
        ----------
        messages : iterable of (str, Message, int)
            Each message with its key and its log time, as for :meth:`write`.
        received_ns : int, optional
            When the oldest of them was received, on ``CLOCK_MONOTONIC`` (``time.monotonic_ns``): a
            chunk is closed at most :data:`FLUSH_INTERVAL_NS` after that. Default: now.

        Raises
        ------
        ValueError
            When the sink is closed, or a key would be channel number 65536 (then none of these
            messages is written).
        """
        with self._lock:
            if self._stream is None:
                raise ValueError(f"{self.path}: the recording is closed")
            file, channels, encode = self._file, self._channels, self._encode
            now = time.monotonic_ns()
            if file.chunk_open and now - self._chunk_received_ns >= self._wall_interval_ns:
                file.flush()
            rows = []
            for key, message, log_time_ns in messages:
                entry = channels.get(key)
                kind = type(message)
                channel_id = entry[1] if entry is not None and entry[0] is kind else self._channel(key, kind)
                rows.append((channel_id, message.seq % SEQUENCE_MODULUS, log_time_ns, message.mono_ns,
                             encode(message)))
            was_open, chunks = file.chunk_open, file.chunk_count
            file.add_messages(rows)
            received = now if received_ns is None else min(received_ns, now)
            if not was_open or file.chunk_count != chunks:
                # A chunk opened in this batch: it is as old as the batch's oldest message.
                self._chunk_received_ns = received
            else:
                # A writer's queue may be out of order: this batch may hold an older message.
                self._chunk_received_ns = min(self._chunk_received_ns, received)

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the operating system."""
        with self._lock:
            if self._stream is not None:
                self._file.flush()

    def flush_if_due(self) -> bool:
        """Close the open chunk if it has waited long enough (call every :data:`FLUSH_POLL_NS`).

        Returns
        -------
        bool
            Whether a chunk was closed.
        """
        with self._lock:
            if (self._stream is None or not self._file.chunk_open
                    or time.monotonic_ns() - self._chunk_received_ns < self._wall_interval_ns):
                return False
            self._file.flush()
            return True

    @property
    def counts(self) -> Counter[str]:
        """How many messages were written per key."""
        with self._lock:
            return self._file.messages_per_topic()

    @property
    def messages_written(self) -> int:
        """How many messages were written."""
        return sum(self.counts.values())

    @property
    def chunks_flushed(self) -> int:
        """How many chunks were written to the file."""
        with self._lock:
            return self._file.chunk_count

    def close(self) -> None:
        """Write the last chunk, the indexes and the footer, and close the file (idempotent)."""
        with self._lock:
            if self._stream is None:
                return
            stream, self._stream = self._stream, None
            try:
                self._file.finish()
            finally:
                stream.close()

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- reading ---------------------------------------------------------------------------------------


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
    """JSON payloads back into message Structs, by schema name; ``null`` floats become NaN."""

    def __init__(self) -> None:
        self._strict = {name: msgspec.json.Decoder(kind) for name, kind in MESSAGE_TYPES.items()}
        self._floats = {
            name: [f.encode_name for f in msgspec.structs.fields(kind) if f.type is float]
            for name, kind in MESSAGE_TYPES.items()
        }

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Message | None:
        if schema is None or channel.message_encoding != MESSAGE_ENCODING:
            return None
        name = schema.name
        decoder = self._strict.get(name)
        if decoder is None:
            try:
                name = msgspec.json.decode(schema.data).get("title", "")
            except (*_UNDECODABLE, AttributeError):
                return None
            decoder = self._strict.get(name)
            if decoder is None:
                return None
        try:
            return decoder.decode(data)
        except _UNDECODABLE:
            pass
        # The slow path, only for payloads with nulls (non-finite floats) or damage.
        try:
            fields = msgspec.json.decode(data)
            if not isinstance(fields, dict):
                return None
            for float_name in self._floats[name]:
                if fields.get(float_name, 0.0) is None:
                    fields[float_name] = math.nan
            return msgspec.convert(fields, MESSAGE_TYPES[name])
        except _UNDECODABLE:
            return None


def _describe_damage(error: BaseException) -> str:
    text = str(error) or type(error).__name__
    if isinstance(error, (EndOfFile, struct.error, EOFError)):
        return "the file ends in the middle of a record"
    return f"{type(error).__name__}: {text}"


def _open_mcap(path: Path) -> IO[bytes]:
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
    magic = stream.read(len(_MAGIC))
    stream.seek(0)
    if magic != _MAGIC:
        stream.close()
        reason = "the file is empty" if not magic else "not an MCAP file (no MCAP magic at its start)"
        raise RecordingError(f"{path}: {reason}")
    return stream


class _LinearWalk:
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
        stream = _open_mcap(self.path)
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
        walk = _LinearWalk(stream)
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
    salvaged: bool  # the file was rewritten by :func:`salvage`


def read_recording(path: Path | str) -> Recording:
    """Read a recording, complete or cut off, into the scenario and the run's trace.

    Parameters
    ----------
    path : Path or str
        An MCAP file written by :class:`McapSink` (or by :func:`salvage`).

    Returns
    -------
    Recording
        The scenario, the mode, the trace built from the messages (so that
        :func:`scenarios.summary.summarize` works on it), and whether the file was cut off.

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


# -- salvage ---------------------------------------------------------------------------------------


def salvage(src: Path | str, dst: Path | str) -> int:
    """Rewrite every readable record of a (cut-off) recording as a valid MCAP file.

    Schemas, channels, metadata, attachments and every message of the complete chunks are copied in
    file order, with their log and publish times and sequence numbers, and a ``salvage`` metadata
    record says where they came from. ``dst`` is written next to itself and renamed into place, so it
    is never left half-written.

    Parameters
    ----------
    src : Path or str
        The recording to read (complete or not).
    dst : Path or str
        The file to write; must not be ``src``.

    Returns
    -------
    int
        The number of messages written.

    Raises
    ------
    RecordingError
        When ``src`` cannot be read or is not MCAP, or ``dst`` is ``src`` or cannot be written.
    """
    if not os.fspath(dst):
        # Path("") is ".", which would be reported as a directory the user never named.
        raise RecordingError("OUT.mcap: the path is empty; give the file to write")
    if os.fspath(dst).endswith(os.sep):
        raise RecordingError(f"{dst}: names a directory (it ends with {os.sep}); give the file to write")
    src, dst = Path(src), Path(dst)
    if dst.is_dir():
        raise RecordingError(f"{dst}: cannot write: it is a directory; give the file to write")
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise RecordingError(f"{dst}: the output must not be the recording being salvaged")
    partial = dst.with_name(dst.name + ".partial")
    # Checked here, as the errors of open() would name the temporary file rather than the user's.
    if partial.is_dir():
        raise RecordingError(f"{dst}: cannot write: {partial}, where it is written first, is a directory")
    if partial.exists() and src.exists() and os.path.samefile(src, partial):
        # Opening the temporary file for writing would empty the recording being read.
        raise RecordingError(f"{dst}: cannot write: {partial}, where it is written first, is the recording "
                             "being salvaged")
    stream = _open_mcap(src)

    def discard_partial() -> None:
        # The error being handled is the one to report; a failed clean-up (the file was never created,
        # its directory is not one) must not replace it.
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)

    try:
        with stream, open(partial, "wb") as out:
            walk = _LinearWalk(stream)
            writer: Writer | None = None
            schema_ids: dict[int, int] = {0: 0}
            channel_ids: dict[int, int] = {}
            messages = 0
            for record in walk.records():
                if isinstance(record, Header):
                    writer = Writer(out, compression=CompressionType.ZSTD)
                    writer.start(profile=record.profile,
                                 library=f"{record.library}; salvaged by sensorless-teleop")
                    continue
                if writer is None:  # a valid file starts with its header; the walk yields it first
                    raise RecordingError(f"{src}: no MCAP header")
                if isinstance(record, McapMessage):
                    new_channel = channel_ids.get(record.channel_id)
                    if new_channel is not None:
                        writer.add_message(new_channel, record.log_time, record.data, record.publish_time,
                                           record.sequence)
                        messages += 1
                elif isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(record.name, record.encoding,
                                                                       record.data)
                elif isinstance(record, Channel):
                    if record.id not in channel_ids and record.schema_id in schema_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic, record.message_encoding, schema_ids[record.schema_id],
                            dict(record.metadata))
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                elif isinstance(record, Attachment):
                    writer.add_attachment(record.create_time, record.log_time, record.name,
                                          record.media_type, record.data)
            if writer is None:
                raise RecordingError(f"{src}: {walk.problem or 'no MCAP header'}")
            writer.add_metadata(METADATA_SALVAGE, {
                "source": str(src),
                "source_complete": str(walk.complete).lower(),
                "problem": walk.problem or ("" if walk.complete else "the file ends before its footer"),
                "messages": str(messages),
            })
            writer.finish()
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
    return messages
