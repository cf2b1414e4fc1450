"""The MCAP recording: schemas, completeness, report = run, cut-off files, salvage, the recorder.

A recording must hold every message the runtime delivered to it, exactly once, with its sequence number;
every channel's schema must be a valid JSON Schema with an object at the top (Foxglove) and every message
must validate against it; ``report`` on a recording must reproduce what ``run`` wrote; a file cut off at
any byte must still be read through its complete chunks, and ``salvage`` must turn it into a file the
standard seeking reader opens. The file is written without ``mcap.writer.Writer``, so its records, indexes,
statistics and CRCs are checked against the MCAP specification byte by byte, and both standard readers
must read it with every CRC checked. The recorder must record what it queued, in arrival order, and count
what it refuses by key and reason.
"""

from __future__ import annotations

import itertools
import json
import math
import select
import signal
import struct
import subprocess
import sys
import threading
import time
import uuid
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from io import BytesIO
from pathlib import Path
from types import SimpleNamespace

import jsonschema
import msgspec
import pytest
import zenoh
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, SeekingReader, make_reader
from mcap.records import Chunk, ChunkIndex, Footer, MessageIndex, Statistics, SummaryOffset
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from common.messages import (
    MAX_SAFE_INTEGER,
    SCHEMA_VERSION,
    ClockPing,
    ClockPong,
    EmergencyStop,
    EmergencyStopAck,
    LinkDecision,
    MasterState,
    Message,
    Rejections,
    Status,
    Time,
    envelope,
    pair_streams,
)
from common.wire import MALFORMED, WRONG_VERSION, encode
from runtime.transport import close_session, free_loopback_port
from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.recording import recorder as recorder_module
from scenarios.recording.reader import RecordingScan, read_recording
from scenarios.recording.recorder import TOO_MANY_KEYS, UNKNOWN_KEY, Recorder
from scenarios.recording.salvage import salvage
from scenarios.recording.schemas import MESSAGE_TYPES, SEQUENCE_MODULUS, JsonForm, json_schema
from scenarios.recording.sink import McapSink
from scenarios.recording.timeline import WALL_MINUS_MONOTONIC, ReceiptTimeline, VirtualTimeline
from scenarios.report.summary import summarize
from tests.conftest import PAPER, SCENARIOS, paper
from tests.realtime_judging import OtherLoad
from tests.stations import Processes, station_args

#: The recording's JSON form of a message, as McapSink writes it.
JSON_FORM = JsonForm()
IMPAIRED = ("link.master_to_slave.delay_ms=3", "link.master_to_slave.loss=0.05",
            "link.slave_to_master.delay_ms=2", "link.slave_to_master.duplicate=0.05")


class ListSink:
    """Keeps what the runtime wrote, in order."""

    def __init__(self) -> None:
        self.written: list[tuple[str, Message, int]] = []

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        self.written.append((key, message, log_time_ns))

    def close(self) -> None:
        pass


#: An offline recording's start, on the wall clock: 2023-11-14T22:13:20Z.
START_NS = 1_700_000_000 * 10**9


def record_offline(path: Path, *overrides: str) -> ListSink:
    """Run a scenario offline into ``path``, started at START_NS; what was written, for comparison."""
    scenario = paper(*overrides)
    written = ListSink()
    with McapSink(path, scenario, mode="offline", pair="offline", timeline=VirtualTimeline(START_NS)) as sink:
        run_offline(scenario, sinks=[sink, written], pair="offline")
    return written


def raw_messages(path: Path) -> list[tuple[str, int, int, int, bytes]]:
    """(topic, log time, publish time, sequence, payload) of every message, with the standard reader."""
    with path.open("rb") as stream:
        reader = make_reader(stream)
        assert reader.get_summary() is not None, "the standard reader found no summary"
        return [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in reader.iter_messages(log_time_order=False)]


def complete_chunk_messages(path: Path, cut: int) -> int:
    """How many messages lie in the chunks that end at or before byte ``cut`` of a finished file."""
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
        total = 0
        for index in summary.chunk_indexes:
            if index.chunk_start_offset + index.chunk_length <= cut:
                stream.seek(index.chunk_start_offset + 9)  # opcode and record length
                chunk = Chunk.read(ReadDataStream(stream))
                total += sum(1 for r in breakup_chunk(chunk) if type(r).__name__ == "Message")
        return total


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory) -> tuple[Path, ListSink]:
    path = tmp_path_factory.mktemp("short") / "recording.mcap"
    return path, record_offline(path, "duration_s=1", *IMPAIRED)


# -- schemas ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", list(MESSAGE_TYPES.values()), ids=list(MESSAGE_TYPES))
def test_every_schema_is_a_valid_json_schema_with_an_object_at_the_top(kind) -> None:
    schema = json_schema(kind)
    jsonschema.Draft202012Validator.check_schema(schema)
    assert schema["type"] == "object" and "$ref" not in schema
    assert schema["title"] == kind.__name__
    assert set(schema["required"]) >= {"seq", "mono", "wall"}


def test_every_channel_schema_is_valid_and_every_message_validates(short_recording) -> None:
    path, _ = short_recording
    checked = Counter()
    with path.open("rb") as stream:
        reader = make_reader(stream)
        validators = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
            if channel.id not in validators:
                document = json.loads(schema.data)
                assert document["type"] == "object"
                jsonschema.Draft202012Validator.check_schema(document)
                validators[channel.id] = jsonschema.Draft202012Validator(document)
            validators[channel.id].validate(json.loads(message.data))
            checked[channel.topic] += 1
    assert set(checked) == {f"teleop/offline/{name}" for name in (
        "master/state", "slave/feedback", "slave/truth", "master/status", "slave/status",
        "link/master_to_slave", "link/slave_to_master")}


def test_realtime_message_types_and_non_finite_numbers_validate_and_read_back(tmp_path) -> None:
    path = tmp_path / "types.mcap"
    stamp = envelope(3, 5, 7, "c0ffee")
    messages = {
        "teleop/p/master/status": Status(
            **stamp, station="master", state="waiting", sched_fifo=False, ticks=1, deadline_misses=0,
            lateness_p50_us=1.0, lateness_p99_us=2.0, lateness_max_us=-math.inf, lateness_histogram=[1, 2],
            accepted=0, rejected=Rejections(malformed=1), latency_p50_ms=math.nan, latency_p99_ms=math.inf,
            clock_offset=Time.from_ns(-1), round_trip=Time(0, 0), peer_epoch="0", transitions=["a -> b"]),
        "teleop/p/estop": EmergencyStop(**stamp, engaged=True, reason="test"),
        "teleop/p/slave/estop": EmergencyStopAck(**stamp, station="slave", state="estop", engaged=True,
                                                 command_epoch="abc", command_seq=0),
        "teleop/p/master/clock/ping": ClockPing(**stamp, origin="master"),
        "teleop/p/slave/clock/pong": ClockPong(**stamp, origin="master", ping_mono=Time(0, 1),
                                               received_mono=Time(0, 2)),
        "teleop/p/link/master_to_slave/master/status": LinkDecision(
            **stamp, direction="master_to_slave", message_seq=3, sent=Time(0, 5), delivered=Time.from_ns(-1),
            dropped=True),
    }
    with McapSink(path, paper(), mode="realtime", pair="p") as sink:
        for key, message in messages.items():
            sink.write(key, message, 11)
    with path.open("rb") as stream:
        for schema, _, message in make_reader(stream).iter_messages():
            jsonschema.validate(json.loads(message.data), json.loads(schema.data),
                                cls=jsonschema.Draft202012Validator)
    back = {r.key: r.message for r in RecordingScan(path)}
    status = back.pop("teleop/p/master/status")
    # Left out of the JSON and named in non_finite, each comes back as it was.
    assert math.isnan(status.latency_p50_ms)
    assert (status.latency_p99_ms, status.lateness_max_us) == (math.inf, -math.inf)
    assert status.rejected == Rejections(malformed=1) and status.lateness_histogram == [1, 2]
    assert status.clock_offset_ns == -1
    assert back == {k: v for k, v in messages.items() if k != "teleop/p/master/status"}


# -- completeness, metadata, sequence numbers ------------------------------------------------------


def test_every_message_written_is_in_the_file_exactly_once_with_its_sequence_number(short_recording) -> None:
    path, written = short_recording
    stored = raw_messages(path)
    assert len(stored) == len(written.written)
    # The file keeps the order of the writes, so the n-th stored message is the n-th written one.
    for (topic, log_time, publish_time, sequence, data), (key, message, log_ns) in zip(
            stored, written.written, strict=True):
        # Unix time: the run's start plus the virtual times.
        assert (topic, log_time, publish_time, sequence) == (
            key, START_NS + log_ns, START_NS + message.mono_ns, message.seq)
        # As the recording's JSON form has it (a NaN latency in a Status is named in non_finite).
        assert data == JSON_FORM.encode(message)
    assert max(Counter((t, s) for t, _, _, s, _ in stored).values()) == 1
    # The link really did something, so both its decision channels carry dropped and duplicated copies.
    decisions = [m for k, m, _ in written.written if isinstance(m, LinkDecision)]
    assert any(d.dropped for d in decisions) and any(d.duplicate for d in decisions)


def test_metadata_holds_the_scenario_the_mode_and_the_versions(short_recording) -> None:
    path, _ = short_recording
    recording = read_recording(path)
    assert recording.scenario == paper("duration_s=1", *IMPAIRED)
    assert (recording.mode, recording.pair, recording.truncated, recording.problem) == (
        "offline", "offline", False, "")
    assert set(recording.metadata["versions"]) >= {
        "python", "numpy", "zenoh", "msgspec", "mcap", "sensorless-teleop"}
    assert recording.metadata["scenario"]["name"] == "paper_example"


def test_sequence_numbers_wider_than_32_bits_wrap_in_the_mcap_field_and_stay_exact_in_the_message(
        tmp_path) -> None:
    path = tmp_path / "wide.mcap"
    # The largest seq a JSON client reads exactly is the largest a message may carry.
    seqs = [0, SEQUENCE_MODULUS - 1, SEQUENCE_MODULUS, SEQUENCE_MODULUS + 5, MAX_SAFE_INTEGER]
    with McapSink(path, paper(), mode="offline", timeline=VirtualTimeline(0)) as sink:
        for i, seq in enumerate(seqs):
            sink.write("teleop/p/master/state", MasterState(
                **envelope(seq, -5 if seq == seqs[-1] else i, 0), position_m=0.0, velocity_m_per_s=0.0,
                operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0), i)
    assert [s for _, _, _, s, _ in raw_messages(path)] == [s % SEQUENCE_MODULUS for s in seqs]
    assert [r.message.seq for r in RecordingScan(path)] == seqs
    assert raw_messages(path)[-1][2] == 0  # a negative publish time is clamped into MCAP's uint64


def test_chunks_close_every_100_ms_of_log_time_and_of_wall_time(tmp_path) -> None:
    path = tmp_path / "flush.mcap"
    state = MasterState(**envelope(0, 0, 0), position_m=0.0, velocity_m_per_s=0.0,
                        operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0)
    sink = McapSink(path, paper(), mode="offline")
    try:
        for tick in range(250):  # 250 ms of log time, written in far less wall time
            sink.write("teleop/p/master/state", msgspec.structs.replace(state, seq=tick), tick * 1_000_000)
        # Still open: a reader sees the two closed chunks (0-99 ms, 100-199 ms), not the open one.
        assert [r.message.seq for r in RecordingScan(path)] == list(range(200))
        time.sleep(0.1)
        assert sink.flush_if_due(), "an idle open chunk was not closed after 100 ms of wall time"
        assert len(list(RecordingScan(path))) == 250
    finally:
        sink.close()
    assert len(raw_messages(path)) == 250


# -- the file as the MCAP specification defines it -------------------------------------------------

MAGIC = b"\x89MCAP0\r\n"
#: A footer record: opcode, length, then summary_start, summary_offset_start (uint64) and summary_crc.
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4


def records_between(data: bytes, start: int, end: int) -> Iterator[tuple[int, int, bytes]]:
    """(offset, opcode, body) of every record from ``start`` to ``end``, which must end a record."""
    offset = start
    while offset < end:
        opcode, length = struct.unpack_from("<BQ", data, offset)
        yield offset, opcode, data[offset + 9:offset + 9 + length]
        offset += 9 + length
    assert offset == end, "a record runs past the end of its section"


def body_stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(BytesIO(body))


def test_the_file_follows_the_mcap_specification_and_the_standard_readers_read_every_message(
        short_recording) -> None:
    path, written = short_recording
    data = path.read_bytes()
    assert data[:8] == data[-8:] == MAGIC
    footer_start = len(data) - 8 - FOOTER_BYTES
    footer = Footer.read(body_stream(data[footer_start + 9:-8]))
    # summary_crc: CRC32 of the summary and summary offset sections and the footer up to summary_crc.
    assert footer.summary_crc == zlib.crc32(data[footer.summary_start:footer_start + 9 + 16])

    # The data section: header, metadata, then chunks each followed by its message indexes, data end.
    data_records = list(records_between(data, 8, footer.summary_start))
    assert data_records[0][1] == Opcode.HEADER and data_records[-1][1] == Opcode.DATA_END
    assert [op for _, op, _ in data_records[1:4]] == [Opcode.METADATA] * 3
    chunks: list[ChunkIndex] = []
    in_file: list[tuple[int, int, int, int, bytes]] = []  # channel, log time, publish time, sequence, data
    for position, (offset, opcode, body) in enumerate(data_records):
        if opcode != Opcode.CHUNK:
            continue
        chunk = Chunk.read(body_stream(body))
        assert chunk.compression == "zstd"
        records = zstandard.decompress(chunk.data, chunk.uncompressed_size)
        assert len(records) == chunk.uncompressed_size and zlib.crc32(records) == chunk.uncompressed_crc
        messages = {at: McapMessage.read(body_stream(inner), len(inner))
                    for at, op, inner in records_between(records, 0, len(records)) if op == Opcode.MESSAGE}
        assert messages, "a chunk without messages"
        in_file += [(m.channel_id, m.log_time, m.publish_time, m.sequence, m.data) for m in messages.values()]
        assert chunk.message_start_time == min(m.log_time for m in messages.values())
        assert chunk.message_end_time == max(m.log_time for m in messages.values())
        # One message index per channel of the chunk: (log time, offset in the chunk) of each message.
        index_offsets = {}
        following = itertools.takewhile(lambda r: r[1] == Opcode.MESSAGE_INDEX, data_records[position + 1:])
        for index_offset, _, index_body in following:
            index = MessageIndex.read(body_stream(index_body))
            index_offsets[index.channel_id] = index_offset
            assert index.records == [(m.log_time, at) for at, m in messages.items()
                                     if m.channel_id == index.channel_id]
        assert set(index_offsets) == {m.channel_id for m in messages.values()}
        chunks.append(ChunkIndex(
            message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
            chunk_start_offset=offset, chunk_length=9 + len(body), message_index_offsets=index_offsets,
            message_index_length=data_records[position + 1 + len(index_offsets)][0] - offset - 9 - len(body),
            compression="zstd", compressed_size=len(chunk.data), uncompressed_size=len(records)))
    assert len(chunks) > 5  # 1 s of log time, a chunk per 100 ms

    # The summary: schemas, channels, statistics, chunk indexes, metadata indexes; then their offsets.
    summary = list(records_between(data, footer.summary_start, footer.summary_offset_start))
    groups: dict[int, list[tuple[int, bytes]]] = {}
    for offset, opcode, body in summary:
        groups.setdefault(opcode, []).append((offset, body))
    assert list(groups) == [Opcode.SCHEMA, Opcode.CHANNEL, Opcode.STATISTICS, Opcode.CHUNK_INDEX,
                            Opcode.METADATA_INDEX]
    assert [ChunkIndex.read(body_stream(body)) for _, body in groups[Opcode.CHUNK_INDEX]] == chunks
    for _, opcode, body in records_between(data, footer.summary_offset_start, footer_start):
        assert opcode == Opcode.SUMMARY_OFFSET
        group = SummaryOffset.read(body_stream(body))
        members = groups.get(group.group_opcode)
        if members is None:  # an empty group, as the mcap library writes one for absent attachments
            assert group.group_length == 0
            continue
        first, (last, last_body) = members[0][0], members[-1]
        assert (group.group_start, group.group_length) == (first, last + 9 + len(last_body) - first)
    statistics = Statistics.read(body_stream(groups[Opcode.STATISTICS][0][1]))
    keys = Counter(key for key, _, _ in written.written)
    assert (statistics.message_count, statistics.chunk_count, statistics.metadata_count,
            statistics.attachment_count) == (len(written.written), len(chunks), 3, 0)
    # A channel for every stream of the pair, whether or not the run published on it.
    assert statistics.channel_count == len(pair_streams()) == len(groups[Opcode.CHANNEL])
    assert statistics.schema_count == len(set(pair_streams().values()))
    assert statistics.message_start_time == START_NS + min(log for _, _, log in written.written)
    assert statistics.message_end_time == START_NS + max(log for _, _, log in written.written)

    # The standard readers, with every CRC checked: the seeking one in log-time order, the other in
    # file order; both see each message written, with its times and sequence.
    expected = [(key, START_NS + log, START_NS + m.mono_ns, m.seq % SEQUENCE_MODULUS, JSON_FORM.encode(m))
                for key, m, log in written.written]
    with path.open("rb") as stream:
        reader = SeekingReader(stream, validate_crcs=True)
        by_time = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                   for _, c, m in reader.iter_messages(log_time_order=True)]
        channels = reader.get_summary().channels
        assert statistics.channel_message_counts == {
            i: keys[c.topic] for i, c in channels.items() if keys[c.topic]}
        assert [r.name for r in reader.iter_metadata()] == ["scenario", "run", "versions"]
    assert [log for _, log, *_ in by_time] == sorted(log for _, log, *_ in by_time)
    assert Counter(by_time) == Counter(expected)
    assert [(channels[c].topic, *rest) for c, *rest in in_file] == expected
    with path.open("rb") as stream:
        linear = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                  for _, c, m in NonSeekingReader(stream, validate_crcs=True).iter_messages()]
    assert linear == expected


# -- report = run ----------------------------------------------------------------------------------


@pytest.mark.parametrize(("scenario", "overrides", "code"), [
    (PAPER, (), 0),
    (PAPER, ("duration_s=2", *IMPAIRED), 0),
    (SCENARIOS / "paper_continuous.toml", ("duration_s=2", "plant.master_mass_kg=0.1",
                                           "plant.slave_mass_kg=0.1", "controller.K2=10"), 1),
], ids=["paper", "impaired", "unstable"])
def test_report_on_a_recording_reproduces_the_summary_that_run_wrote(tmp_path, scenario, overrides,
                                                                      code) -> None:
    sets = [arg for text in overrides for arg in ("--set", text)]
    run = ["run", str(scenario), "--mode", "offline", "--out", str(tmp_path / "run"), "--quiet",
           "--no-report", *sets]
    assert main(run) == code
    recording = tmp_path / "run" / "recording.mcap"
    assert main(["report", str(recording), "--out", str(tmp_path / "report"), "--quiet"]) == code
    ran = json.loads((tmp_path / "run" / "summary.json").read_text())
    reported = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert reported == ran
    assert (tmp_path / "report" / "report.png").read_bytes().startswith(b"\x89PNG")


def test_report_writes_next_to_the_recording_by_default(tmp_path) -> None:
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--quiet", "--no-report",
                 "--set", "duration_s=0.5"]) == 0
    (tmp_path / "summary.json").unlink()
    assert main(["report", str(tmp_path / "recording.mcap"), "--quiet", "--no-report"]) == 0
    assert (tmp_path / "summary.json").exists()


def test_summary_from_read_recording_matches_the_run(short_recording) -> None:
    path, _ = short_recording
    scenario = paper("duration_s=1", *IMPAIRED)
    recording = read_recording(path)
    assert summarize(recording.trace, recording.scenario, recording.mode) == summarize(
        run_offline(scenario).trace, scenario, "offline")


# -- cut-off files and salvage ---------------------------------------------------------------------


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.999])
def test_a_file_cut_anywhere_is_read_through_its_complete_chunks_and_salvaged(tmp_path, short_recording,
                                                                              fraction) -> None:
    path, _ = short_recording
    data = path.read_bytes()
    cut = int(len(data) * fraction)
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(data[:cut])
    with damaged.open("rb") as stream, pytest.raises(Exception):  # noqa: B017 (whatever it raises)
        make_reader(stream).get_summary()  # the premise: the standard reader refuses it
    recording = read_recording(damaged)
    expected = complete_chunk_messages(path, cut)
    assert recording.truncated and recording.problem
    assert recording.messages_read == expected > 0
    fixed = tmp_path / "fixed.mcap"
    assert salvage(damaged, fixed).messages == expected
    assert raw_messages(fixed) == raw_messages(path)[:expected]
    salvaged = read_recording(fixed)
    assert not salvaged.truncated and salvaged.salvaged and salvaged.messages_read == expected
    assert salvaged.scenario == recording.scenario and salvaged.mode == "offline"


def test_a_file_cut_right_after_its_header_salvages_to_a_valid_empty_one(tmp_path, short_recording) -> None:
    path, _ = short_recording
    data = path.read_bytes()
    # The magic, then the header record: opcode, length, content.
    header_end = len(MAGIC) + 9 + int.from_bytes(data[len(MAGIC) + 1:len(MAGIC) + 9], "little")
    cut = tmp_path / "header.mcap"
    cut.write_bytes(data[:header_end])
    fixed = tmp_path / "fixed.mcap"
    assert salvage(cut, fixed).messages == 0
    with fixed.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics is not None and summary.statistics.message_count == 0


def test_salvage_keeps_the_profile_channel_metadata_and_attachments_of_any_mcap_file(tmp_path) -> None:
    # Written by the mcap library, with what our recordings never hold; cut off after the attachment.
    source = tmp_path / "other.mcap"
    with source.open("wb") as stream:
        writer = Writer(stream, chunk_size=200, compression=CompressionType.ZSTD)
        writer.start(profile="ros2", library="another tool")
        schema = writer.register_schema("Text", "jsonschema", b'{"type": "object"}')
        channel = writer.register_channel("/chatter", "json", schema, {"qos": "reliable"})
        for i in range(20):
            writer.add_message(channel, 1_000 + i, b'{"i": %d}' % i, 500 + i, i)
        writer.add_attachment(7, 8, "calibration.yaml", "application/yaml", b"k: 1\n")
        for i in range(20, 40):
            writer.add_message(channel, 1_000 + i, b'{"i": %d}' % i, 500 + i, i)
        writer.finish()
    with source.open("rb") as stream:
        last_chunk = make_reader(stream).get_summary().chunk_indexes[-1].chunk_start_offset
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(source.read_bytes()[: last_chunk + 20])
    fixed = tmp_path / "fixed.mcap"
    copied = salvage(cut, fixed).messages
    assert 20 <= copied < 40
    with fixed.open("rb") as stream:
        reader = SeekingReader(stream, validate_crcs=True)
        assert reader.get_header().profile == "ros2"
        assert reader.get_header().library == "another tool; salvaged by sensorless-teleop"
        messages = [(c.topic, dict(c.metadata), m.log_time, m.publish_time, m.sequence, m.data)
                    for _, c, m in reader.iter_messages(log_time_order=False)]
        assert messages == [("/chatter", {"qos": "reliable"}, 1_000 + i, 500 + i, i, b'{"i": %d}' % i)
                            for i in range(copied)]
        [attachment] = list(reader.iter_attachments())
        assert (attachment.create_time, attachment.log_time, attachment.name, attachment.media_type,
                attachment.data) == (7, 8, "calibration.yaml", "application/yaml", b"k: 1\n")
        statistics = reader.get_summary().statistics
        assert (statistics.message_count, statistics.attachment_count) == (copied, 1)


def test_report_says_when_a_recording_was_cut_off(tmp_path, short_recording, capsys) -> None:
    path, _ = short_recording
    data = path.read_bytes()
    damaged = tmp_path / "cut.mcap"
    damaged.write_bytes(data[: len(data) * 2 // 3])
    assert main(["report", str(damaged), "--quiet", "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "cut off" in err and str(damaged) in err and "salvage" in err
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["completed"] is False and summary["interrupted"] is True
    assert main(["salvage", str(damaged), str(tmp_path / "fixed.mcap"), "--quiet"]) == 0
    assert main(["report", str(tmp_path / "fixed.mcap"), "--quiet", "--no-report"]) == 0
    err = capsys.readouterr().err
    assert "warning" not in err and "salvaged" in err


@pytest.mark.parametrize(("content", "reason"), [
    (None, "No such file"),
    (b"", "empty"),
    (b"not an mcap file at all", "not an MCAP file"),
    ("header", "cut off before its metadata"),
    ("metadata", "no master states"),
])
def test_bad_recordings_exit_2_naming_the_file_and_the_reason(tmp_path, short_recording, capsys, content,
                                                              reason) -> None:
    path = tmp_path / "bad.mcap"
    data = short_recording[0].read_bytes()
    with short_recording[0].open("rb") as stream:
        first_chunk = make_reader(stream).get_summary().chunk_indexes[0].chunk_start_offset
    if content == "header":
        path.write_bytes(data[:30])
    elif content == "metadata":
        path.write_bytes(data[:first_chunk + 20])
    elif content is not None:
        path.write_bytes(content)
    assert main(["report", str(path), "--no-report"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and reason in err and "Traceback" not in err
    if content in (None, b"", b"not an mcap file at all"):
        assert main(["salvage", str(path), str(tmp_path / "out.mcap")]) == 2
        assert str(path) in capsys.readouterr().err
        assert not (tmp_path / "out.mcap").exists()


# -- the recorder process --------------------------------------------------------------------------


def _wait_ready(proc, timeout_s: float = 30.0) -> None:
    readable, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if readable else ""
    assert line.strip() == "ready", f"the recorder did not start: {line!r} {proc.poll()}"


# Real-time processes with a bound on the time lost: run on their own, before the parallel part.
@pytest.mark.realtime
def test_recorder_killed_mid_run_leaves_a_file_that_report_reads_and_salvage_repairs(tmp_path) -> None:
    load = OtherLoad()
    pair = f"test-{uuid.uuid4().hex[:8]}"
    killed_port, stopped_port, slave_port, master_port = (free_loopback_port() for _ in range(4))
    killed_file, stopped_file = tmp_path / "killed.mcap", tmp_path / "stopped.mcap"
    # The control streams drop a sample when zenoh's queue is full, by design (DROP, express), and on a
    # loaded 2-vCPU machine the stations' zenoh threads are sometimes starved long enough for that. The
    # stations here block instead, so that any gap in the recording would be the recorder's.
    blocking = tmp_path / "blocking.json5"
    blocking.write_text('{qos: {publication: [{key_exprs: ["teleop/**"], '
                        'config: {congestion_control: "block"}}]}}')
    processes = Processes()
    try:
        recorders = {}
        for name, port, out in (("killed", killed_port, killed_file),
                                ("stopped", stopped_port, stopped_file)):
            recorders[name] = processes.start(
                name, "scenarios.recording.recorder", "--pair", pair, "--out", str(out),
                "--config", str(PAPER), "-l", f"tcp/127.0.0.1:{port}")
        for proc in recorders.values():
            _wait_ready(proc)
        zenoh_file = ("-c", str(blocking))
        processes.start("slave", "slave_station.station",
                        *station_args(PAPER, pair, slave_port, [killed_port, stopped_port], *zenoh_file))
        processes.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, killed_port, stopped_port],
                                      *zenoh_file))
        deadline = time.monotonic() + 30
        # Wait until messages flow (the stations take a second or two to start), then record 2 s.
        while time.monotonic() < deadline and killed_file.stat().st_size < 50_000:
            time.sleep(0.1)
        time.sleep(2.0)
        kill_ns = time.monotonic_ns()
        recorders["killed"].send_signal(signal.SIGKILL)
        recorders["killed"].wait(timeout=10)
        time.sleep(0.3)
        recorders["stopped"].send_signal(signal.SIGTERM)
        out, err = recorders["stopped"].communicate(timeout=30)
        assert recorders["stopped"].returncode == 0, err
    finally:
        processes.stop_all()
    assert f"teleop/{pair}/master/state:" in out and "recorded" in out

    partial = read_recording(killed_file)
    assert partial.truncated and partial.mode == "realtime" and partial.pair == pair
    assert partial.messages_per_key.get(f"teleop/{pair}/master/state", 0) > 1000, partial.messages_per_key
    code = main(["report", str(killed_file), "--out", str(tmp_path / "report"), "--quiet", "--no-report"])
    assert code == 0 and (tmp_path / "report" / "summary.json").exists()

    fixed = tmp_path / "salvaged.mcap"
    assert salvage(killed_file, fixed).messages == partial.messages_read
    states = [(t, log, s, json.loads(d)["seq"]) for t, log, _, s, d in raw_messages(fixed)
              if t == f"teleop/{pair}/master/state"]
    seqs = [seq for *_, seq in states]
    gaps = [(a, b) for a, b in itertools.pairwise(seqs) if b != a + 1]
    assert not gaps, f"master states are missing from the recording: {gaps[:5]}"
    assert all(sequence == seq for _, _, sequence, seq in states)
    # Chunks close every 100 ms; the slack is for the scheduling of an idle 2-vCPU machine (without the
    # flush rule, the whole run would be lost: 1 MiB is never reached). A recorder starved by other jobs
    # flushes late, by as much as it was kept off the CPU: the bound holds on an idle machine only.
    # The log times are Unix time, the recorder's CLOCK_MONOTONIC at receipt plus the difference it
    # measured at its start (in the run metadata); kill_ns is on CLOCK_MONOTONIC.
    wall_minus_mono_ns = int(partial.metadata["run"][WALL_MINUS_MONOTONIC])
    lost_ms = (kill_ns - (states[-1][1] - wall_minus_mono_ns)) / 1e6
    assert lost_ms >= 0
    assert lost_ms <= 200 or not load.idle(), \
        f"the killed recorder lost the last {lost_ms:.0f} ms (at most 100 ms + slack)"

    complete = read_recording(stopped_file)
    assert not complete.truncated
    assert complete.messages_read > partial.messages_read
    complete_states = [r.message.seq for r in RecordingScan(stopped_file)
                       if r.key == f"teleop/{pair}/master/state"]
    assert complete_states == list(range(complete_states[0], complete_states[0] + len(complete_states)))


# Zenoh's close stands in for one that hangs; the recorder given SIGTERM must still finish its file.
_HANGING_CLOSE = """
import sys, threading
import runtime.transport
from scenarios.recording import recorder
runtime.transport._close_quietly = lambda session: threading.Event().wait()
recorder.CLOSE_TIMEOUT_S = 1.0
sys.exit(recorder.main(sys.argv[1:]))
"""


def test_a_recorder_whose_session_will_not_close_still_finishes_its_file_and_exits(tmp_path) -> None:
    out = tmp_path / "hung.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _HANGING_CLOSE, "--pair", f"t-{uuid.uuid4().hex[:8]}", "--out", str(out),
         "--config", str(PAPER), "-l", f"tcp/127.0.0.1:{free_loopback_port()}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_ready(proc)
        proc.send_signal(signal.SIGTERM)
        stdout, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 0, err
    assert "did not close the session within 1 s; exiting without it" in err, err
    assert "recorded 0 messages" in stdout
    assert not read_recording(out).truncated  # the file was finished before the close was tried


_FAILING_FINISH = """
import errno, sys
from scenarios.recording import recorder, sink
closed = sink.McapSink.close
def close(self):
    closed(self)
    raise OSError(errno.ENOSPC, "No space left on device")
sink.McapSink.close = close
sys.exit(recorder.main(sys.argv[1:]))
"""


def test_a_recorder_whose_file_cannot_be_finished_still_closes_its_session_and_exits(tmp_path) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", _FAILING_FINISH, "--pair", f"t-{uuid.uuid4().hex[:8]}", "--out",
         str(tmp_path / "full.mcap"), "--config", str(PAPER), "-l", f"tcp/127.0.0.1:{free_loopback_port()}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_ready(proc)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)  # an open session would keep the process from exiting
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == 1 and "No space left on device" in err, err
    assert "did not close the session" not in err, err


def test_closing_a_session_waits_at_most_its_timeout() -> None:
    class Session:
        def __init__(self, close: Callable[[], None]) -> None:
            self.close = close

    released = threading.Event()
    started = time.monotonic()
    assert not close_session(Session(released.wait), timeout_s=0.2)
    assert 0.2 <= time.monotonic() - started < 5.0
    released.set()

    def refuse() -> None:
        raise zenoh.ZError("already closed")

    assert close_session(Session(lambda: None)) and close_session(Session(refuse))


def _sample(key: str, payload: bytes) -> SimpleNamespace:
    """What the recorder reads of a zenoh sample: its key and its payload."""
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


STATE = MasterState(**envelope(0, 0, 0), position_m=0.0, velocity_m_per_s=0.0, operator_force_N=0.0,
                    feedback_force_N=0.0, reference_m=0.0)


def test_the_recorder_queues_samples_then_records_the_valid_ones_in_arrival_order(tmp_path) -> None:
    path = tmp_path / "recorder.mcap"
    status = Status(
        **envelope(7, 70, 0), station="master", state="waiting", sched_fifo=False, ticks=0,
        deadline_misses=0, lateness_p50_us=0.0, lateness_p99_us=0.0, lateness_max_us=0.0,
        lateness_histogram=[], accepted=0, rejected=Rejections(), latency_p50_ms=math.nan,
        latency_p99_ms=math.inf, clock_offset=Time(0, 0), round_trip=Time(0, 0), peer_epoch="0",
        transitions=[])
    state_key = "teleop/p/master/state"
    samples = [
        (state_key, encode(msgspec.structs.replace(STATE, seq=1, wall=Time(0, 10)))),
        (state_key, b"\xc1 not MessagePack"),
        (state_key, encode(msgspec.structs.replace(STATE, seq=2, schema_version=SCHEMA_VERSION + 1))),
        ("teleop/p/master/status", encode(status)),  # non-finite numbers are data: recorded
        ("teleop/p/no/such/stream", encode(STATE)),
        ("teleop/other/master/state", encode(STATE)),
        (state_key, encode(msgspec.structs.replace(STATE, seq=3, wall=Time(0, 30)))),
    ]
    timeline = ReceiptTimeline(wall_minus_mono_ns=START_NS)
    sink = McapSink(path, paper(), mode="realtime", pair="p", timeline=timeline)
    recorder = Recorder([sink], "p")
    before_ns = time.monotonic_ns()
    for key, payload in samples:
        recorder.on_sample(_sample(key, payload))
    after_ns = time.monotonic_ns()
    assert sink.messages_written == 0  # the callback only queues
    assert recorder.drain() == len(samples) and recorder.drain() == 0
    recorder.stop()
    recorder.on_sample(_sample(state_key, encode(msgspec.structs.replace(STATE, seq=4))))
    assert recorder.drain() == 0  # nothing is queued once stopping
    sink.close()
    back = list(RecordingScan(path))
    # Published at the sender's wall clock; received at the recorder's, in Unix time.
    assert [(r.key, r.message.seq, r.publish_time_ns, r.sequence) for r in back] == [
        (state_key, 1, 10, 1), ("teleop/p/master/status", 7, 0, 7), (state_key, 3, 30, 3)]
    log_times = [r.log_time_ns - START_NS for r in back]
    assert before_ns <= log_times[0] < log_times[1] < log_times[2] <= after_ns  # the arrival times
    assert math.isnan(back[1].message.latency_p50_ms) and back[1].message.latency_p99_ms == math.inf
    assert recorder.skipped == {
        state_key: {MALFORMED: 1, WRONG_VERSION: 1},
        "teleop/p/no/such/stream": {UNKNOWN_KEY: 1},
        "teleop/other/master/state": {UNKNOWN_KEY: 1},
    }


def test_the_recorder_counts_keys_past_the_channel_limit_instead_of_failing(tmp_path, monkeypatch) -> None:
    # MCAP numbers channels with a uint16; a peer inventing link/... keys must not stop the recording.
    # Room for the pair's own streams, which the recording declares up front, and two more.
    monkeypatch.setattr(recorder_module, "MAX_CHANNELS", len(pair_streams()) + 2)
    decision = LinkDecision(**envelope(0, 0, 0), direction="master_to_slave", message_seq=0,
                            sent=Time(0, 0), delivered=Time(0, 0), dropped=False)
    keys = [f"teleop/p/link/invented/{i}" for i in range(4)]
    with McapSink(tmp_path / "keys.mcap", paper(), mode="realtime", pair="p") as sink:
        recorder = Recorder([sink], "p")
        for key in keys * 2:
            recorder.on_sample(_sample(key, encode(decision)))
        recorder.drain()
    assert sink.counts == {keys[0]: 2, keys[1]: 2}
    assert recorder.skipped == {keys[2]: {TOO_MANY_KEYS: 2}, keys[3]: {TOO_MANY_KEYS: 2}}


def test_a_chunk_closes_100_ms_after_its_oldest_message_arrived_however_long_it_was_queued(tmp_path) -> None:
    path = tmp_path / "queued.mcap"
    timeline = ReceiptTimeline()
    with McapSink(path, paper(), mode="realtime", pair="p", timeline=timeline) as sink:
        arrived_ns = time.monotonic_ns() - 95_000_000  # queued for 95 ms before the writer got to it
        sink.write_many([("teleop/p/master/state", STATE, arrived_ns)], received_ns=arrived_ns)
        # Due at once: the next poll (FLUSH_POLL_NS later) would be past 100 ms since the arrival.
        assert sink.flush_if_due()
        assert [r.log_time_ns for r in RecordingScan(path)] == [arrived_ns + timeline.wall_minus_mono_ns]


def test_a_writer_that_falls_behind_loses_what_exceeds_the_queue_and_counts_it(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(recorder_module, "MAX_QUEUED", 5)
    sink = McapSink(tmp_path / "behind.mcap", paper(), mode="realtime", pair="p")
    recorder = Recorder([sink], "p")
    for seq in range(8):  # the writer does not drain meanwhile
        recorder.on_sample(_sample("teleop/p/master/state", encode(msgspec.structs.replace(STATE, seq=seq))))
    assert recorder.overflowed == 3 and recorder.drain() == 5
    sink.close()
    assert sorted(r.message.seq for r in RecordingScan(tmp_path / "behind.mcap")) == [0, 1, 2, 3, 4]
