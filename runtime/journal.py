"""A station's journal: a file on its own host of every message it sent, so that no recording misses one.

Zenoh drops a control message that finds its transmission queue full (the right choice for the control
path: a late state is worth less than the next), and a recorder on a busy host can lose what reached it.
A recording that lacks what a station sent and used cannot answer what happened, so a station given
``--journal-dir DIR`` also appends every message it sends, as sent, to ``DIR/<station>-<epoch>.journal``
(one file per process: a restarted station starts a new one). The recorder given ``--journals DIR``
merges into its recording, when it stops, every message of its pair that the journals hold and it did not
receive, sent while it was recording (:mod:`scenarios.recording.journal_merge`), as robot systems merge
the logs kept on each host.

The tick thread only appends to a buffer in memory. The journal's own thread writes the buffer to the
file (one write) every :data:`WRITE_INTERVAL_S`, and the last of it when the journal closes: a write
that the kernel holds up (a busy disk) delays no tick, and the tick thread wakes no thread either (a
wake-up across cores costs some 50 µs on this project's VM). A killed station loses at most the last
0.1 s of its journal, and a file that ends mid-record is read up to its last whole record.

The format, little-endian: :data:`MAGIC`; a ``u32`` length and that many bytes of JSON, the
:class:`JournalHeader`; then records, each a :data:`RECORD` header (stream index ``u16``, payload length
``u32``, sequence number ``i64``, the host's ``CLOCK_MONOTONIC`` at sending in ns ``i64``) and the
payload. A record with the stream index :data:`DECLARE` names the next stream index: its payload is the
stream's name (under ``teleop/<pair>/``), in UTF-8.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import struct
import threading
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

MAGIC = b"TLPJRNL1"
#: A record's header: stream index, payload length, seq, CLOCK_MONOTONIC ns at sending.
RECORD = struct.Struct("<HIqq")
_LENGTH = struct.Struct("<I")
#: The stream index of a record that declares the next stream (its payload is the stream's name).
DECLARE = 0xFFFF
#: The file name's suffix, by which the recorder finds journals in a directory.
SUFFIX = ".journal"
#: How often the journal's thread writes what was appended: a killed station's journal lacks at most two
#: of these (the writer's wake-up and its write fit in the second).
WRITE_INTERVAL_S = 0.05
#: Where the kernel says which boot this is: two hosts, or two boots, have different ``CLOCK_MONOTONIC``s.
BOOT_ID = Path("/proc/sys/kernel/random/boot_id")


def boot_id() -> str:
    """The boot id of this host (empty where the kernel does not say): equal ids share ``CLOCK_MONOTONIC``."""
    try:
        return BOOT_ID.read_text().strip()
    except OSError:
        return ""


def journal_files(directories: Sequence[Path]) -> list[Path]:
    """The journals in some directories, in name order (a directory that does not exist has none).

    Parameters
    ----------
    directories : sequence of Path
        Where to look.

    Returns
    -------
    list of Path
        The ``*.journal`` files.
    """
    return sorted(path for directory in directories if directory.is_dir()
                  for path in directory.glob(f"*{SUFFIX}"))


@dataclass(frozen=True)
class JournalHeader:
    """Whose journal a file is, and how its send times become the recorder's.

    Attributes
    ----------
    pair : str
        The pair id.
    station : str
        ``"master"`` or ``"slave"``.
    epoch : str
        The station process's epoch: every message in the file carries it.
    host : str
        The host's name.
    boot_id : str
        The host's boot id: a recorder with the same one reads the send times on its own clock.
    wall_minus_monotonic_ns : int
        The host's wall clock minus the send times' clock (its ``CLOCK_MONOTONIC``) when the journal was
        opened: a recorder on another host puts the send times on its clock through the two wall clocks.
    """

    pair: str
    station: str
    epoch: str
    host: str
    boot_id: str
    wall_minus_monotonic_ns: int


class Journal:
    """The writer of a station's journal (see the module docstring).

    Parameters
    ----------
    directory : Path
        Where the file goes (created if absent).
    pair, station, epoch : str
        Whose it is.
    clock : callable
        The send times' clock: ``CLOCK_MONOTONIC`` (the default), which the recorder's is on the same
        host; a test's made-up run gives its own.

    Raises
    ------
    OSError
        When the file cannot be created.
    """

    def __init__(self, directory: Path, pair: str, station: str, epoch: str,
                 clock: Callable[[], int] = time.monotonic_ns) -> None:
        directory.mkdir(parents=True, exist_ok=True)
        self.path = directory / f"{station}-{epoch}{SUFFIX}"
        self._clock = clock
        header = JournalHeader(pair, station, epoch, socket.gethostname(), boot_id(),
                               time.time_ns() - clock())
        text = json.dumps(asdict(header)).encode()
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        # The emergency stop's acknowledgements are sent from zenoh's threads, beside the tick thread.
        self._lock = threading.Lock()
        self._buffer = bytearray(MAGIC + _LENGTH.pack(len(text)) + text)
        self._streams: dict[str, int] = {}
        #: Why the journal stopped taking messages (a failed write), or empty.
        self.problem = ""
        # One write at a time, so that the file keeps the order of the appends.
        self._write_lock = threading.Lock()
        self._closing = threading.Event()
        self._writer = threading.Thread(target=self._write_periodically, name=f"journal {station}",
                                        daemon=True)
        self._writer.start()

    @property
    def writer_id(self) -> int | None:
        """The writer thread's kernel id, for giving it a scheduling policy."""
        return self._writer.native_id

    def append(self, name: str, seq: int, payload: bytes) -> None:
        """Keep a message the station has just sent (it reaches the file at the next :meth:`flush`).

        Parameters
        ----------
        name : str
            Its stream, under ``teleop/<pair>/``.
        seq : int
            Its sequence number.
        payload : bytes
            What was sent.
        """
        sent_ns = self._clock()
        with self._lock:
            index = self._streams.get(name)
            if index is None:
                index = self._streams[name] = len(self._streams)
                encoded = name.encode()
                self._buffer += RECORD.pack(DECLARE, len(encoded), index, sent_ns)
                self._buffer += encoded
            self._buffer += RECORD.pack(index, len(payload), seq, sent_ns)
            self._buffer += payload

    def flush(self) -> None:
        """Write what was appended on the calling thread; a failed write ends the journal, not the station."""
        with self._write_lock:
            with self._lock:
                data, self._buffer = self._buffer, bytearray()
            if self._fd is None or not data:
                return
            try:
                view = memoryview(data)
                while view:
                    view = view[os.write(self._fd, view):]
            except OSError as error:
                self.problem = f"{self.path}: {error.strerror or error}; the journal ends here"
                self._release()

    def close(self) -> None:
        """Stop the journal's thread, write what is left and close the file (idempotent)."""
        self._closing.set()
        self._writer.join()
        self.flush()
        self._release()

    def _write_periodically(self) -> None:
        """The journal's thread: a write every WRITE_INTERVAL_S, until the journal closes or a write fails."""
        while self._fd is not None and not self._closing.wait(WRITE_INTERVAL_S):
            self.flush()

    def _release(self) -> None:
        """Close the file, once; later appends are dropped by :meth:`flush`."""
        if self._fd is not None:
            fd, self._fd = self._fd, None
            with contextlib.suppress(OSError):
                os.close(fd)


class JournalError(ValueError):
    """A file that is not a journal (or whose header is damaged)."""


def read_header(data: bytes | memoryview, path: Path) -> tuple[JournalHeader, int]:
    """The header of a journal's bytes, and where its records start.

    Parameters
    ----------
    data : bytes or memoryview
        The file's contents.
    path : Path
        The file, for the error.

    Returns
    -------
    tuple of (JournalHeader, int)
        The header and the offset of the first record.

    Raises
    ------
    JournalError
        When the bytes do not start with a journal's header.
    """
    if bytes(data[:len(MAGIC)]) != MAGIC:
        raise JournalError(f"{path}: not a journal (it does not start with {MAGIC.decode()})")
    start = len(MAGIC) + _LENGTH.size
    if len(data) < start:
        raise JournalError(f"{path}: the journal's header is cut off")
    (length,) = _LENGTH.unpack_from(data, len(MAGIC))
    try:
        fields = json.loads(bytes(data[start:start + length]))
        header = JournalHeader(**fields)
    except (ValueError, TypeError) as error:
        raise JournalError(f"{path}: the journal's header is damaged: {error}") from None
    return header, start + length


@dataclass(frozen=True)
class JournalIndex:
    """Where each message of a journal is, without its payload.

    Attributes
    ----------
    streams : list of str
        The streams, by index.
    stream, seq, sent_ns, offset, length : numpy.ndarray
        Per message, in the order it was sent: its stream's index, its sequence number, when it was sent
        (the host's ``CLOCK_MONOTONIC``, ns), and where its payload is in the file's bytes.
    """

    streams: list[str]
    stream: np.ndarray
    seq: np.ndarray
    sent_ns: np.ndarray
    offset: np.ndarray
    length: np.ndarray


def index_records(data: bytes | memoryview, start: int) -> JournalIndex:
    """Index the messages of a journal's bytes from ``start``, through its last whole record.

    Parameters
    ----------
    data : bytes or memoryview
        The file's contents.
    start : int
        Where the records start (from :func:`read_header`).

    Returns
    -------
    JournalIndex
        Every whole message's place; a record of a stream never declared ends the index (the file is
        damaged from there).
    """
    streams: list[str] = []
    columns = [array("q") for _ in range(5)]
    stream_column, seq_column, sent_column, offset_column, length_column = columns
    unpack, size = RECORD.unpack_from, RECORD.size
    offset, end = start, len(data)
    while offset + size <= end:
        index, length, seq, sent_ns = unpack(data, offset)
        body = offset + size
        if body + length > end:
            break
        if index == DECLARE:
            streams.append(bytes(data[body:body + length]).decode(errors="replace"))
        elif index < len(streams):
            stream_column.append(index)
            seq_column.append(seq)
            sent_column.append(sent_ns)
            offset_column.append(body)
            length_column.append(length)
        else:
            break
        offset = body + length
    return JournalIndex(streams, *(np.frombuffer(column, dtype=np.int64) for column in columns))
