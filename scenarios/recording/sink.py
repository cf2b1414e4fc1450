"""Where a runtime sends every message it publishes or the link decides about, and the MCAP file sink.

The offline runtime and the recorder process call ``write`` once per message per key (or ``write_many``
for a batch); :class:`McapSink` writes them to a recording, and the in-memory
:class:`scenarios.report.trace.TraceBuilder` turns them into a trace: both are a :class:`MessageSink`.
"""

from __future__ import annotations

import platform
import threading
import time
from collections import Counter
from collections.abc import Iterable
from importlib import metadata as package_metadata
from pathlib import Path
from typing import IO, Protocol

import msgspec

from common.config import Scenario
from common.messages import Message, key, pair_streams
from scenarios.recording.mcap_file import McapFile
from scenarios.recording.schemas import (
    MESSAGE_ENCODING,
    METADATA_RUN,
    METADATA_SCENARIO,
    METADATA_VERSIONS,
    SCHEMA_ENCODING,
    SEQUENCE_MODULUS,
    JsonForm,
    json_schema,
)
from scenarios.recording.timeline import Timeline, VirtualTimeline

#: A chunk is closed at most this long after its first message, in log time and in wall time.
FLUSH_INTERVAL_NS = 100_000_000
#: How often a writer that may sit idle must call :meth:`McapSink.flush_if_due`.
FLUSH_POLL_NS = 10_000_000
#: A chunk that grows past this many bytes is closed early.
CHUNK_SIZE_BYTES = 1 << 20


class MessageSink(Protocol):
    """A consumer of the message stream of one run."""

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Take one message seen on ``key`` at ``log_time_ns`` (receive time, on the writer's clock)."""
        ...

    def close(self) -> None:
        """Finish: flush and release whatever the sink holds."""
        ...


class ChannelTable:
    """The channels of a recording being written: one per topic and message type, with its type's schema.

    Parameters
    ----------
    file : McapFile
        The file they are registered in.
    """

    def __init__(self, file: McapFile) -> None:
        self._file = file
        self._schemas: dict[type[Message], int] = {}
        self._channels: dict[tuple[str, type[Message]], int] = {}

    def adopt(self, topic: str, kind: type[Message], schema_id: int, channel_id: int) -> None:
        """Take a channel already in the file (one copied from another recording) as ``topic``'s for ``kind``.

        Parameters
        ----------
        topic : str
            Its topic.
        kind : type
            The message type of its schema.
        schema_id, channel_id : int
            Their ids in the file.
        """
        self._schemas.setdefault(kind, schema_id)
        self._channels.setdefault((topic, kind), channel_id)

    def channel(self, topic: str, kind: type[Message]) -> int:
        """The channel of ``topic`` for messages of ``kind``, registered (with its schema) on first use.

        Parameters
        ----------
        topic : str
            The key.
        kind : type
            The message type.

        Returns
        -------
        int
            The channel id.
        """
        channel_id = self._channels.get((topic, kind))
        if channel_id is None:
            schema_id = self._schemas.get(kind)
            if schema_id is None:
                data = msgspec.json.encode(json_schema(kind))
                schema_id = self._schemas[kind] = self._file.register_schema(
                    kind.__name__, SCHEMA_ENCODING, data)
            channel_id = self._channels[topic, kind] = self._file.register_channel(
                topic, MESSAGE_ENCODING, schema_id)
        return channel_id


def versions() -> dict[str, str]:
    """The versions of Python and of the packages a recording depends on.

    Returns
    -------
    dict
        Name to version; ``"unknown"`` for a package whose metadata cannot be found.
    """
    found = {"python": platform.python_version()}
    for name, distribution in (("numpy", "numpy"), ("zenoh", "eclipse-zenoh"), ("msgspec", "msgspec"),
                               ("mcap", "mcap"), ("zstandard", "zstandard"), ("foxglove-sdk", "foxglove-sdk"),
                               ("sensorless-teleop", "sensorless-teleop")):
        try:
            found[name] = package_metadata.version(distribution)
        except package_metadata.PackageNotFoundError:
            found[name] = "unknown"
    return found



class McapSink:
    """Writes every message of a run to one MCAP file (a :class:`MessageSink`).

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
        The pair id, stored in the ``run`` metadata record; with one, a channel is declared for every
        stream of the pair (:func:`common.messages.pair_streams`) before the first message, so that every
        recording of the pair has the same channels whatever its run publishes.
    timeline : Timeline, optional
        How receive times and messages become Unix log and publish times (default: offline's, from
        now); its convention goes into the ``run`` metadata record.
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
        timeline: Timeline | None = None,
        flush_interval_ns: int = FLUSH_INTERVAL_NS,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
    ) -> None:
        self.path = Path(path)
        self.timeline = timeline if timeline is not None else VirtualTimeline()
        self._lock = threading.Lock()
        self._stream: IO[bytes] | None = open(self.path, "wb")  # noqa: SIM115 (held until close())
        self._file = McapFile(self._stream, f"sensorless-teleop {versions()['sensorless-teleop']}",
                               chunk_span_ns=flush_interval_ns, chunk_size_bytes=chunk_size_bytes)
        self._file.add_metadata(METADATA_SCENARIO, {
            "name": scenario.name,
            "scenario_json": msgspec.json.encode(scenario).decode(),
        })
        self._file.add_metadata(METADATA_RUN, {
            "mode": mode,
            "pair": pair,
            "started_wall_ns": str(time.time_ns()),
            **self.timeline.describe(),
            "sequence": "the message's seq modulo 2**32; the exact seq is in the message",
            "non_finite": "a float field that is not finite is left out and named in the message's "
                          "non_finite object, with \"nan\", \"inf\" or \"-inf\"",
        })
        self._file.add_metadata(METADATA_VERSIONS, versions())
        self._encode = JsonForm().encode
        self._table = ChannelTable(self._file)
        self._channels: dict[str, tuple[type[Message], int]] = {}
        # The wall-clock rule closes a chunk one poll early, so that a poll every FLUSH_POLL_NS keeps
        # every message within flush_interval_ns of the disk.
        self._wall_interval_ns = max(flush_interval_ns - FLUSH_POLL_NS, 0)
        # When (CLOCK_MONOTONIC) the open chunk's oldest message was received: the wall-clock rule's origin.
        self._chunk_received_ns = 0
        if pair:
            for name, kind in pair_streams().items():
                self._channel(key(pair, name), kind)
        self._file.flush()

    def _channel(self, topic: str, kind: type[Message]) -> int:
        """Register the channel of a key (and its type's schema) on first use."""
        channel_id = self._table.channel(topic, kind)
        self._channels[topic] = (kind, channel_id)
        return channel_id

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Record one message.

        Parameters
        ----------
        key : str
            The key it was seen on: its channel's topic.
        message : Message
            The message; its ``seq`` is the sequence number, the timeline gives its publish time.
        log_time_ns : int
            When it was received, as the timeline takes it.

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
            log_time, publish_time = self.timeline.log_time_ns, self.timeline.publish_time_ns
            now = time.monotonic_ns()
            if file.chunk_open and now - self._chunk_received_ns >= self._wall_interval_ns:
                file.flush()
            rows = []
            for topic, message, log_time_ns in messages:
                entry = channels.get(topic)
                kind = type(message)
                channel_id = (entry[1] if entry is not None and entry[0] is kind
                              else self._channel(topic, kind))
                rows.append((channel_id, message.seq % SEQUENCE_MODULUS, log_time(log_time_ns),
                             publish_time(topic, message), encode(message)))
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

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a metadata record after the messages so far (their open chunk is closed first).

        Parameters
        ----------
        name : str
            The record's name.
        data : dict
            Its entries.

        Raises
        ------
        ValueError
            When the sink is closed.
        """
        with self._lock:
            if self._stream is None:
                raise ValueError(f"{self.path}: the recording is closed")
            self._file.finish_chunk()
            self._file.add_metadata(name, data)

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

