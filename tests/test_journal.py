"""The stations' journals: what a station sent is kept on its host and merged into the recording.

A recording that misses a message the network dropped cannot answer what happened; the journal makes it
complete. These tests hold the journal's file to what was appended (whole, cut off, damaged, a failed
disk), and the merge to its rule: exactly the messages the recorder did not receive, sent while it
recorded, of its pair, at their send times; ``teleop-record --journals`` does it as a process, and
``salvage --journals`` does it for a killed recorder's file.
"""

from __future__ import annotations

import errno
import json
import os
import select
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections import Counter
from pathlib import Path
from types import SimpleNamespace
from typing import cast

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader

from common.messages import MASTER_STATE, SLAVE_FEEDBACK, MasterState, SlaveFeedback, Time, envelope, key
from common.wire import encode
from runtime import journal as journal_module
from runtime.journal import RECORD, Journal, JournalError, index_records, journal_files, read_header
from runtime.station import Station
from runtime.transport import free_loopback_port
from scenarios.realtime import RealtimeRun
from scenarios.recording.commands import realtime_run_summary
from scenarios.recording.journal_merge import Received, SeqRanges, merge_journals
from scenarios.recording.reader import RecordingError, RecordingScan
from scenarios.recording.recorder import Recorder
from scenarios.recording.salvage import SALVAGED_NAME, salvage
from scenarios.recording.schemas import METADATA_JOURNALS, METADATA_SALVAGE
from scenarios.recording.sink import McapSink
from scenarios.recording.timeline import ReceiptTimeline
from tests.conftest import PAPER, paper

EPOCH = "00c0ffee"


def state(seq: int, epoch: str = EPOCH) -> MasterState:
    """A master state whose fields say which it is (position = seq mm)."""
    return MasterState(**envelope(seq, 1_000 * seq, 2_000 * seq, epoch), position_m=seq * 1e-3,
                       velocity_m_per_s=0.0, operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0,
                       tick=seq)


def feedback(seq: int, epoch: str = EPOCH) -> SlaveFeedback:
    """A slave feedback message whose held estimate says which it is."""
    return SlaveFeedback(**envelope(seq, 1_000 * seq, 2_000 * seq, epoch), held_estimate_N=float(seq),
                         display_force_N=0.0, phase=1, cycle=0, slave_position_m=0.0, master_seq=-1,
                         master_mono=Time.from_ns(0))


def test_a_journal_holds_every_message_appended_in_order(tmp_path: Path) -> None:
    journal = Journal(tmp_path, "pair-a", "master", EPOCH)
    sent = []
    for seq in range(50):
        for name, message in ((MASTER_STATE, state(seq)), (SLAVE_FEEDBACK, feedback(seq))):
            payload = encode(message)
            journal.append(name, message.seq, payload)
            sent.append((name, seq, payload))
        if seq % 7 == 0:
            journal.flush()
    journal.close()
    journal.close()  # idempotent
    assert journal.path == tmp_path / f"master-{EPOCH}.journal"
    assert journal_files([tmp_path, tmp_path / "absent"]) == [journal.path]
    data = journal.path.read_bytes()
    header, start = read_header(data, journal.path)
    assert (header.pair, header.station, header.epoch) == ("pair-a", "master", EPOCH)
    # The wall clock minus CLOCK_MONOTONIC, measured at the journal's start, is within a second of now's.
    assert abs(header.wall_minus_monotonic_ns - (time.time_ns() - time.monotonic_ns())) < 1e9
    index = index_records(data, start)
    got = [(index.streams[s], q, data[o:o + n]) for s, q, o, n in
           zip(index.stream, index.seq, index.offset, index.length, strict=True)]
    assert got == sent
    assert (index.sent_ns[1:] >= index.sent_ns[:-1]).all()


def test_a_cut_off_or_damaged_journal_is_read_to_its_last_whole_record(tmp_path: Path) -> None:
    journal = Journal(tmp_path, "p", "slave", EPOCH)
    for seq in range(10):
        journal.append(SLAVE_FEEDBACK, seq, encode(feedback(seq)))
    journal.close()
    data = journal.path.read_bytes()
    _, start = read_header(data, journal.path)
    whole = index_records(data, start)
    # A station killed mid-write leaves half a record: the index ends before it.
    assert list(index_records(data[:-3], start).seq) == list(range(9))
    assert list(index_records(data[:int(whole.offset[5]) + 1], start).seq) == list(range(5))
    # A record of a stream that was never declared: the file is damaged from there.
    damaged = bytearray(data)
    at = int(whole.offset[4]) - RECORD.size
    damaged[at:at + 2] = (7).to_bytes(2, "little")
    assert list(index_records(bytes(damaged), start).seq) == list(range(4))
    with pytest.raises(JournalError, match="not a journal"):
        read_header(b"MCAP" + data, journal.path)
    with pytest.raises(JournalError, match="damaged"):
        read_header(data[:start - 5], journal.path)


def test_the_journal_writes_on_its_own_thread(tmp_path: Path, monkeypatch) -> None:
    # The station appends from its tick thread, which must never wait for the disk.
    journal = Journal(tmp_path, "p", "master", EPOCH)
    inode = journal.path.stat().st_ino
    writers: list[str] = []
    write = os.write

    def noted(fd: int, data: bytes) -> int:
        if os.fstat(fd).st_ino == inode:
            writers.append(threading.current_thread().name)
        return write(fd, data)

    monkeypatch.setattr(journal_module.os, "write", noted)
    journal.append(MASTER_STATE, 0, encode(state(0)))
    deadline = time.monotonic() + 10
    while not writers and time.monotonic() < deadline:
        time.sleep(0.001)
    assert writers == ["journal master"]
    data = journal.path.read_bytes()
    assert list(index_records(data, read_header(data, journal.path)[1]).seq) == [0]
    journal.close()
    assert not any(thread.name == "journal master" for thread in threading.enumerate())


def _disk_full(fd: int, data: object) -> int:
    """os.write on a full disk."""
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_a_failed_write_ends_the_journal_and_not_the_station(tmp_path: Path, monkeypatch) -> None:
    journal = Journal(tmp_path, "p", "master", EPOCH)
    journal.append(MASTER_STATE, 0, encode(state(0)))
    journal.flush()
    monkeypatch.setattr(journal_module.os, "write", _disk_full)
    journal.append(MASTER_STATE, 1, encode(state(1)))
    journal.flush()  # does not raise
    assert "No space left on device" in journal.problem
    journal.append(MASTER_STATE, 2, encode(state(2)))
    journal.flush()
    journal.close()
    monkeypatch.undo()
    data = journal.path.read_bytes()
    assert list(index_records(data, read_header(data, journal.path)[1]).seq) == [0]


def test_a_station_whose_journal_ended_says_so_once_and_goes_on(tmp_path: Path, monkeypatch) -> None:
    logged: list[str] = []
    journal = Journal(tmp_path, "p", "master", EPOCH)
    station = SimpleNamespace(journal=journal, log=lambda text, warning=False: logged.append(text))
    monkeypatch.setattr(journal_module.os, "write", _disk_full)
    journal.append(MASTER_STATE, 0, encode(state(0)))
    journal.flush()  # as the journal's thread does, every WRITE_INTERVAL_S
    for _ in range(3):  # the next Statuses
        Station._tend_journal(cast(Station, station))
    assert station.journal is None and len(logged) == 1 and "No space left on device" in logged[0]
    assert not any(thread.name == "journal master" for thread in threading.enumerate())


def _journal(directory: Path, pair: str, epoch: str, seqs: range) -> Journal:
    journal = Journal(directory, pair, "master", epoch)
    for seq in seqs:
        journal.append(MASTER_STATE, seq, encode(state(seq, epoch)))
    journal.close()
    return journal


def _merged(tmp_path: Path, received_seqs: list[int], start_ns: int, journals: list[Path],
            pair: str = "pair-a") -> tuple[dict[int, int], dict[str, str]]:
    """Record ``received_seqs`` as received, merge ``journals``; the recording's states (seq: log time)."""
    timeline = ReceiptTimeline()
    path = tmp_path / f"merged-{uuid.uuid4().hex[:6]}.mcap"
    sink = McapSink(path, paper(), mode="realtime", pair=pair, timeline=timeline)
    received = Received(start_ns)
    recorder = Recorder([sink], pair, received)
    topic = key(pair, MASTER_STATE)
    batch = [(topic, state(seq), start_ns + 10 + seq) for seq in received_seqs]
    sink.write_many(batch)
    for topic_name, message, _ in batch:
        received.note(topic_name, message)
    received.stop_ns = time.monotonic_ns()
    report = merge_journals(journals, pair, received, timeline.wall_minus_mono_ns, sink, recorder.decoder)
    sink.close()
    scan = RecordingScan(path)
    times: dict[int, int] = {}
    counts: Counter[int] = Counter()
    for recorded in scan:
        assert recorded.key == topic
        counts[recorded.message.seq] += 1
        times[recorded.message.seq] = recorded.log_time_ns - timeline.wall_minus_mono_ns
        assert recorded.message.position_m == pytest.approx(recorded.message.seq * 1e-3)
    assert set(counts.values()) <= {1}, "a message was recorded twice"
    assert sum(report.recovered.values()) == len(times) - len(received_seqs)
    return times, scan.metadata[METADATA_JOURNALS]


def test_the_merge_adds_exactly_what_the_recorder_did_not_receive_at_its_send_time(tmp_path: Path) -> None:
    start_ns = time.monotonic_ns()
    journal = _journal(tmp_path / "logs", "pair-a", EPOCH, range(100))
    received = [seq for seq in range(100) if seq % 3]  # a third lost on the way
    times, metadata = _merged(tmp_path, received, start_ns, journal_files([tmp_path / "logs"]))
    assert sorted(times) == list(range(100))
    data = journal.path.read_bytes()
    index = index_records(data, read_header(data, journal.path)[1])
    for seq in range(0, 100, 3):  # a recovered message is logged when its station sent it
        assert times[seq] == index.sent_ns[seq]
    assert json.loads(metadata["recovered"]) == {MASTER_STATE: 34}
    assert json.loads(metadata["files"]) == [journal.path.name] and json.loads(metadata["problems"]) == []


def test_the_merge_takes_only_its_pair_its_window_and_whole_messages(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    early = _journal(logs, "pair-a", "0000aaaa", range(5))  # sent before the recorder started
    start_ns = time.monotonic_ns()
    _journal(logs, "pair-b", "0000bbbb", range(5))  # another pair's
    ours = _journal(logs, "pair-a", EPOCH, range(20))
    (logs / "stray.journal").write_bytes(b"not a journal at all")
    # The station was killed in the middle of writing its last record.
    ours.path.write_bytes(ours.path.read_bytes()[:-4])
    times, metadata = _merged(tmp_path, [], start_ns, journal_files([logs]))
    assert sorted(times) == list(range(19))
    assert sorted(json.loads(metadata["files"])) == sorted([early.path.name, ours.path.name])
    assert any("stray.journal" in problem and "not a journal" in problem
               for problem in json.loads(metadata["problems"]))


def test_a_journal_from_another_host_is_placed_through_the_wall_clocks(tmp_path: Path) -> None:
    start_ns = time.monotonic_ns()
    journal = _journal(tmp_path, "pair-a", EPOCH, range(3))
    data = bytearray(journal.path.read_bytes())
    header, start = read_header(bytes(data), journal.path)
    # The same journal, as another host would have written it: another boot, its wall clock 50 ms behind
    # ours at the same instant, and its CLOCK_MONOTONIC 7 s behind ours.
    ours = time.time_ns() - time.monotonic_ns()
    foreign = {**header.__dict__, "boot_id": "another-boot",
               "wall_minus_monotonic_ns": ours + 7_000_000_000 - 50_000_000}
    text = json.dumps(foreign).encode()
    index = index_records(bytes(data), start)
    records = bytearray()
    for seq, sent, offset, length in zip(index.seq, index.sent_ns, index.offset, index.length, strict=True):
        payload = bytes(data[offset:offset + length])
        records += RECORD.pack(0, len(payload), int(seq), int(sent) - 7_000_000_000) + payload
    declaration = RECORD.pack(0xFFFF, len(MASTER_STATE), 0, 0) + MASTER_STATE.encode()
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "master-other.journal").write_bytes(
        journal_module.MAGIC + len(text).to_bytes(4, "little") + text + declaration + records)
    times, _ = _merged(tmp_path, [], start_ns - 1_000_000_000, journal_files([moved]))
    # On our clock: its send time, 50 ms earlier for its wall clock's lag (to within how well two readings
    # of our own two clocks agree: each is read twice, here and by the recorder's timeline).
    assert sorted(times) == [0, 1, 2]
    for seq in range(3):
        assert abs(times[seq] - (int(index.sent_ns[seq]) - 50_000_000)) < 1_000_000


def _killed_recorder(tmp_path: Path, cut: Path) -> SimpleNamespace:
    """A recorder killed mid-chunk into ``cut``, the station's journal of 300 states, an earlier run's."""
    pair, logs = "pair-a", tmp_path / "logs"
    earlier = _journal(logs, pair, "0000aaaa", range(30))  # an earlier run's, before the recorder started
    time.sleep(0.002)
    timeline = ReceiptTimeline()
    recording = tmp_path / "whole.mcap"
    sink = McapSink(recording, paper(), mode="realtime", pair=pair, timeline=timeline, chunk_size_bytes=2_000)
    journal = _journal(logs, pair, EPOCH, range(300))  # what the station sent
    data = journal.path.read_bytes()
    sent_ns = index_records(data, read_header(data, journal.path)[1]).sent_ns
    topic = key(pair, MASTER_STATE)
    # The recorder got every message but each seventh, in batches of 20 (a chunk each), until it was
    # killed after the 200th: its file ends in the middle of a chunk.
    for first in range(0, 200, 20):
        sink.write_many([(topic, state(seq), int(sent_ns[seq]) + 5_000) for seq in range(first, first + 20)
                         if seq % 7])
    sink.close()
    with recording.open("rb") as file:
        chunks = make_reader(file).get_summary().chunk_indexes
    cut.write_bytes(recording.read_bytes()[:chunks[len(chunks) // 2].chunk_start_offset + 10])
    copied = {m.message.seq: m.log_time_ns for m in RecordingScan(cut)}
    assert 20 < len(copied) < 171 - 20
    return SimpleNamespace(logs=logs, earlier=earlier, journal=journal, timeline=timeline, sent_ns=sent_ns,
                           topic=topic, copied=copied)


def test_salvage_adds_what_a_killed_recorder_never_wrote_from_the_journals(tmp_path: Path) -> None:
    cut = tmp_path / "cut.mcap"
    killed = _killed_recorder(tmp_path, cut)
    logs, earlier, journal, timeline = killed.logs, killed.earlier, killed.journal, killed.timeline
    sent_ns, topic, copied = killed.sent_ns, killed.topic, killed.copied
    fixed = tmp_path / "fixed.mcap"
    result = salvage(cut, fixed, [logs])
    assert result.messages == len(copied)
    assert result.merged is not None and result.merged.recovered == {MASTER_STATE: 300 - len(copied)}
    assert sorted(result.merged.files) == sorted([earlier.path.name, journal.path.name])
    with fixed.open("rb") as file:
        reader = make_reader(file)
        rows = [(channel.topic, message.sequence, message.log_time) for _, channel, message
                in reader.iter_messages(log_time_order=False)]
        metadata = {record.name: record.metadata for record in reader.iter_metadata()}
    assert [seq for _, seq, _ in rows] == sorted(copied) + sorted(set(range(300)) - set(copied))
    assert {topic_name for topic_name, _, _ in rows} == {topic}
    for _, seq, log_time in rows:  # a copied message keeps its log time; a recovered one is its send time
        expected = copied[seq] if seq in copied else int(sent_ns[seq]) + timeline.wall_minus_mono_ns
        assert log_time == expected
    assert json.loads(metadata[METADATA_JOURNALS]["recovered"]) == {MASTER_STATE: 300 - len(copied)}
    assert metadata[METADATA_SALVAGE]["messages"] == str(len(copied))


def test_a_real_time_run_whose_recorder_died_is_summarised_from_its_salvage(tmp_path: Path) -> None:
    cut = tmp_path / "recording.mcap"
    killed = _killed_recorder(tmp_path, cut)
    recording, summary, note = realtime_run_summary(RealtimeRun(recording=cut, journals=killed.logs))
    assert recording.path == tmp_path / SALVAGED_NAME and recording.salvaged and not recording.truncated
    assert sorted(m.message.seq for m in RecordingScan(recording.path)) == list(range(300))
    assert f"{recording.path} holds its complete chunks and the {300 - len(killed.copied)} messages" in note
    assert summary["failure"] is None and not summary["interrupted"]
    # A salvage that cannot be written leaves the summary of the complete chunks, and says why.
    recording.path.unlink()
    recording.path.mkdir()
    recording, _, note = realtime_run_summary(RealtimeRun(recording=cut, journals=killed.logs))
    assert recording.path == cut and recording.truncated
    assert "the summary covers its complete chunks (salvaging it with the stations' journals" in note
    assert "failed" in note


def test_salvage_with_journals_needs_a_real_time_recording_of_a_pair(tmp_path: Path) -> None:
    offline = tmp_path / "offline.mcap"
    McapSink(offline, paper(), mode="offline").close()
    with pytest.raises(RecordingError, match=r"offline\.mcap: not a real-time recording of a pair"):
        salvage(offline, tmp_path / "fixed.mcap", [tmp_path])
    assert not (tmp_path / "fixed.mcap").exists()


def _ready(proc: subprocess.Popen) -> None:
    readable, _, _ = select.select([proc.stdout], [], [], 30)
    assert readable and proc.stdout.readline().strip() == "ready", proc.poll()


def test_teleop_record_merges_the_journals_of_its_pair_when_it_stops(tmp_path: Path) -> None:
    pair = f"test-{uuid.uuid4().hex[:8]}"
    logs, out = tmp_path / "logs", tmp_path / "recording.mcap"
    recorder = subprocess.Popen(
        [sys.executable, "-m", "scenarios.recording.recorder", "--pair", pair, "--config", str(PAPER),
         "--out", str(out), "--journals", str(logs), "-l", f"tcp/127.0.0.1:{free_loopback_port()}"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _ready(recorder)
        # Messages the recorder never received (nothing published them): only the journal has them.
        _journal(logs, pair, EPOCH, range(250))
        _journal(logs, "another-pair", "0000bbbb", range(7))
        recorder.send_signal(signal.SIGTERM)
        stdout, stderr = recorder.communicate(timeout=30)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    assert recorder.returncode == 0, stderr
    assert "recovered from 1 journals: 250 messages (master/state 250)" in stdout, stdout
    with out.open("rb") as file:
        seqs = sorted(message.sequence for _, channel, message in make_reader(file).iter_messages()
                      if channel.topic == key(pair, MASTER_STATE))
    assert seqs == list(range(250))


@given(st.lists(st.integers(min_value=-5, max_value=60), max_size=200))
def test_the_received_sequence_numbers_are_the_set_of_those_added(added: list[int]) -> None:
    ranges = SeqRanges()
    for seq in added:
        ranges.add(seq)
    probe = np.arange(-10, 70)
    assert ranges.contains(probe).tolist() == [int(seq) in set(added) for seq in probe]
    # Disjoint and not touching: as few ranges as the set has runs of consecutive numbers.
    runs = sum(1 for seq in set(added) if seq - 1 not in set(added))
    assert ranges.ranges == runs

