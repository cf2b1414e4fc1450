"""Salvage: a cut-off recording (a killed recorder) rewritten as a valid MCAP file."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import IO

from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.records import Message as McapMessage

from scenarios.recording.mcap_file import NO_SPAN_LIMIT_NS, McapFile
from scenarios.recording.reader import LinearWalk, RecordingError, open_mcap
from scenarios.recording.schemas import METADATA_SALVAGE
from scenarios.recording.sink import CHUNK_SIZE_BYTES

#: Messages handed to the writer at a time.
_BATCH = 256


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
    stream = open_mcap(src)

    def discard_partial() -> None:
        # The error being handled is the one to report; a failed clean-up (the file was never created,
        # its directory is not one) must not replace it.
        with contextlib.suppress(OSError):
            partial.unlink(missing_ok=True)

    try:
        with stream, open(partial, "wb") as out:
            messages = _copy(LinearWalk(stream), out, src)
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


def _copy(walk: LinearWalk, out: IO[bytes], src: Path) -> int:
    """Write every record of the walk into a new file, then the ``salvage`` metadata; the messages written.

    Schemas and channels are numbered anew as they come; a message whose channel never came is left out.
    The records keep their order in the file: the messages gathered for a batch are written before any
    other record.
    """
    file: McapFile | None = None
    schema_ids: dict[int, int] = {0: 0}  # 0: a channel without a schema
    channel_ids: dict[int, int] = {}
    batch: list[tuple[int, int, int, int, bytes]] = []
    messages = 0
    for record in walk.records():
        if isinstance(record, Header):
            file = McapFile(out, f"{record.library}; salvaged by sensorless-teleop",
                            chunk_span_ns=NO_SPAN_LIMIT_NS, chunk_size_bytes=CHUNK_SIZE_BYTES,
                            profile=record.profile)
            continue
        if file is None:  # a valid file starts with its header; the walk yields it first
            raise RecordingError(f"{src}: no MCAP header")
        if isinstance(record, McapMessage):
            channel = channel_ids.get(record.channel_id)
            if channel is not None:
                batch.append((channel, record.sequence, record.log_time, record.publish_time, record.data))
            if len(batch) >= _BATCH:
                messages += _write(file, batch)
            continue
        messages += _write(file, batch)
        if isinstance(record, Schema):
            if record.id not in schema_ids:
                schema_ids[record.id] = file.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in channel_ids and record.schema_id in schema_ids:
                channel_ids[record.id] = file.register_channel(record.topic, record.message_encoding,
                                                               schema_ids[record.schema_id],
                                                               dict(record.metadata))
        elif isinstance(record, Metadata):
            file.add_metadata(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            file.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                record.data)
    if file is None:
        raise RecordingError(f"{src}: {walk.problem or 'no MCAP header'}")
    messages += _write(file, batch)
    file.add_metadata(METADATA_SALVAGE, {
        "source": str(src),
        "source_complete": str(walk.complete).lower(),
        "problem": walk.problem or ("" if walk.complete else "the file ends before its footer"),
        "messages": str(messages),
    })
    file.finish()
    return messages


def _write(file: McapFile, batch: list[tuple[int, int, int, int, bytes]]) -> int:
    """Hand the batch to the file and empty it; how many messages it held."""
    if batch:
        file.add_messages(batch)
    count = len(batch)
    batch.clear()
    return count
