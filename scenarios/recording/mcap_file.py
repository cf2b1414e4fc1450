"""An MCAP file writer: records laid out as :class:`mcap.writer.Writer` lays them out, messages cheaply.

``Writer.add_message`` costs several microseconds a message (a record object, index and statistics
updates and several small writes each time); here a message is one ``struct.pack`` appended to the open
chunk, in a loop over a batch, and everything else is derived once per chunk from its message indexes.
On a run's messages it writes about twice as many messages a second as the library's writer, zstd
compression included (``benchmarks/bench_mcap_writer.py``); :mod:`scenarios.recording.sink` and
:mod:`scenarios.recording.salvage` both write with it.
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter
from collections.abc import Iterable
from typing import IO, Any

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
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

#: MCAP's channel ids are uint16, and the writer numbers channels from 1.
MAX_CHANNELS = 2**16 - 1
#: What every MCAP file starts and ends with.
MAGIC = b"\x89MCAP0\r\n"
#: Timestamps are uint64 in MCAP.
_U64_MAX = 2**64 - 1
#: A Message record up to its data: opcode, record length, channel id, sequence, log and publish time.
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")
_OPCODE_MESSAGE = int(Opcode.MESSAGE)
#: A Message record's length counts its fields after the opcode and length: 22 bytes, then the data.
_MESSAGE_FIXED_BYTES = _MESSAGE_HEADER.size - 9
#: A chunk span no two uint64 log times are apart by: chunks are then closed by size only.
NO_SPAN_LIMIT_NS = 2**64


def _u64(value: int) -> int:
    """Clamp a timestamp into MCAP's uint64 (a hostile or offset clock must not crash the writer)."""
    return value if 0 <= value <= _U64_MAX else min(max(value, 0), _U64_MAX)


def _record_bytes(record: McapRecord) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class McapFile:
    """An MCAP file being written (see the module docstring).

    The layout is the library's: the header and the metadata records, then zstd chunks (the
    schema and channel records registered since the last chunk, then messages), each followed by one
    message index record per channel, with any attachment between chunks; at the end, the data end
    record, the summary (schemas, channels, statistics, chunk indexes, attachment indexes, metadata
    indexes, summary offsets) and the footer. Records other than messages and message indexes are
    built by ``mcap.records``. A chunk closed by either of the rules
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
    profile : str
        The header's profile field.
    """

    def __init__(self, stream: IO[bytes], library: str, chunk_span_ns: int, chunk_size_bytes: int,
                 profile: str = "") -> None:
        self._stream = stream
        self._span_ns = chunk_span_ns
        self._size_bytes = chunk_size_bytes
        self._compressor = zstandard.ZstdCompressor()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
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
        stream.write(MAGIC)
        stream.write(_record_bytes(Header(profile=profile, library=library)))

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

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        """Write an attachment record, straight to the stream (attachments are never in a chunk)."""
        offset = self._stream.tell()
        record = _record_bytes(Attachment(create_time=create_time, log_time=log_time, name=name,
                                          media_type=media_type, data=data))
        self._stream.write(record)
        self._attachment_indexes.append(AttachmentIndex(
            offset=offset, length=len(record), create_time=create_time, log_time=log_time,
            data_size=len(data), name=name, media_type=media_type))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema record to the open chunk; its id."""
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._records += _record_bytes(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        """Add a channel record to the open chunk; its id (ValueError past MCAP's 65535 channels)."""
        if len(self._channels) >= MAX_CHANNELS:
            raise ValueError(f"cannot record {topic}: MCAP allows at most {MAX_CHANNELS} channels")
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          metadata=metadata or {}, schema_id=schema_id)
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
            channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes), chunk_count=self._chunk_count,
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts=dict(self._message_counts))
        groups: list[tuple[Opcode, list[Any] | bytearray]] = [
            (Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self._chunk_index_records),
            (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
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
        self._stream.write(MAGIC)

