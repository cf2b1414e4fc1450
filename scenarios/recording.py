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

import math
import os
import platform
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib import metadata as package_metadata
from pathlib import Path
from typing import IO, Any

import msgspec
import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Metadata, Schema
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
_MAGIC = b"\x89MCAP0\r\n"
#: Timestamps are uint64 in MCAP.
_U64_MAX = 2**64 - 1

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


class McapSink:
    """Writes every message of a run to one MCAP file (a :class:`scenarios.sink.MessageSink`).

    Thread-safe: a receiving thread may call :meth:`write` while another calls :meth:`flush_if_due`.
    The header and the metadata are handed to the operating system before the constructor returns
    (flushed, not fsynced: a killed process loses none of it, a power cut may). Every chunk is closed
    at most :data:`FLUSH_INTERVAL_NS` after its first message, in log time (checked at each write) and
    in wall time (checked at each write and by :meth:`flush_if_due`, which a writer that may receive
    nothing for a while must call every :data:`FLUSH_POLL_NS`).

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
        self._writer = Writer(self._stream, chunk_size=chunk_size_bytes, compression=CompressionType.ZSTD)
        self._writer.start(library=f"sensorless-teleop {versions()['sensorless-teleop']}")
        self._writer.add_metadata(METADATA_SCENARIO, {
            "name": scenario.name,
            "scenario_json": msgspec.json.encode(scenario).decode(),
        })
        self._writer.add_metadata(METADATA_RUN, {
            "mode": mode,
            "pair": pair,
            "started_wall_ns": str(time.time_ns()),
            "log_time": "receive time in ns (offline: virtual time from 0; realtime: the recorder's "
                        "CLOCK_MONOTONIC)",
            "publish_time": "the sender's mono_ns",
            "sequence": "the message's seq modulo 2**32; the exact seq is in the message",
        })
        self._writer.add_metadata(METADATA_VERSIONS, versions())
        self._writer.flush()
        self._encoder = msgspec.json.Encoder()
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[str, tuple[type[Message], int]] = {}
        self._typed_channels: dict[tuple[str, type[Message]], int] = {}
        self._interval_ns = flush_interval_ns
        # The wall-clock rule closes a chunk one poll early, so that a poll every FLUSH_POLL_NS keeps
        # every message within flush_interval_ns of the disk.
        self._wall_interval_ns = max(flush_interval_ns - FLUSH_POLL_NS, 0)
        self._chunk_messages = 0
        self._chunk_start_log_ns = 0
        self._last_flush_wall_ns = time.monotonic_ns()
        self.counts: Counter[str] = Counter()
        self.chunks_flushed = 0

    def _channel(self, key: str, kind: type[Message]) -> int:
        """Register the channel of a key (and its type's schema) on first use."""
        channel_id = self._typed_channels.get((key, kind))
        if channel_id is None:
            schema_id = self._schemas.get(kind)
            if schema_id is None:
                data = msgspec.json.encode(json_schema(kind))
                schema_id = self._schemas[kind] = self._writer.register_schema(
                    kind.__name__, SCHEMA_ENCODING, data)
            channel_id = self._writer.register_channel(key, MESSAGE_ENCODING, schema_id)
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
            When the sink is closed.
        """
        with self._lock:
            if self._stream is None:
                raise ValueError(f"{self.path}: the recording is closed")
            entry = self._channels.get(key)
            kind = type(message)
            channel_id = entry[1] if entry is not None and entry[0] is kind else self._channel(key, kind)
            if self._chunk_messages and (
                    log_time_ns - self._chunk_start_log_ns >= self._interval_ns
                    or time.monotonic_ns() - self._last_flush_wall_ns >= self._wall_interval_ns):
                self._flush_locked()
            if not self._chunk_messages:
                self._chunk_start_log_ns = log_time_ns
            else:
                self._chunk_start_log_ns = min(self._chunk_start_log_ns, log_time_ns)
            self._writer.add_message(channel_id, _u64(log_time_ns), self._encoder.encode(message),
                                     _u64(message.mono_ns), message.seq % SEQUENCE_MODULUS)
            self._chunk_messages += 1
            self.counts[key] += 1

    def _flush_locked(self) -> None:
        if self._chunk_messages:
            self.chunks_flushed += 1
        self._writer.flush()
        self._chunk_messages = 0
        self._last_flush_wall_ns = time.monotonic_ns()

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the operating system."""
        with self._lock:
            if self._stream is not None:
                self._flush_locked()

    def flush_if_due(self) -> bool:
        """Close the open chunk if it has waited long enough (call every :data:`FLUSH_POLL_NS`).

        Returns
        -------
        bool
            Whether a chunk was closed.
        """
        with self._lock:
            if (self._stream is None or not self._chunk_messages
                    or time.monotonic_ns() - self._last_flush_wall_ns < self._wall_interval_ns):
                return False
            self._flush_locked()
            return True

    @property
    def messages_written(self) -> int:
        """How many messages were written."""
        return sum(self.counts.values())

    def close(self) -> None:
        """Write the last chunk, the indexes and the footer, and close the file (idempotent)."""
        with self._lock:
            if self._stream is None:
                return
            stream, self._stream = self._stream, None
            self.chunks_flushed += 1 if self._chunk_messages else 0
            try:
                self._writer.finish()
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
    """Open a file for reading, checking that it starts like an MCAP file."""
    try:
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
    src, dst = Path(src), Path(dst)
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise RecordingError(f"{dst}: the output must not be the recording being salvaged")
    stream = _open_mcap(src)
    partial = dst.with_name(dst.name + ".partial")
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
        partial.unlink(missing_ok=True)
        raise RecordingError(f"{error.filename or dst}: cannot write: {error.strerror or error}") from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return messages
