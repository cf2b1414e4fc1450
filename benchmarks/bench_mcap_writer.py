"""Messages per second of the two MCAP writers, on the same messages of a run, in the same run.

The messages are those of an offline run of the paper example (``--set duration_s=2``: master states,
feedback, ground truth and link decisions, some 10,000), encoded to JSON once, as
:class:`scenarios.recording.sink.McapSink` encodes them. Each writer gets the same schemas, channels and
messages in the same order, one message per call, and closes its zstd chunks at the same size (1 MiB, no
time rule, as :mod:`scenarios.recording.salvage` writes):

- :class:`scenarios.recording.mcap_file.McapFile`, the hand-written writer of the recordings and salvage,
  also in batches of :data:`BATCH` (what the recorder's main thread hands it every 10 ms);
- :class:`mcap.writer.Writer`, the ``mcap`` library's.

After each is timed, its file is read back with the library's seeking reader, every CRC checked, and
must hold every message. Prints the median of ``--repeats`` runs of each, and the ratio.

Run: ``.venv/bin/python -m benchmarks.bench_mcap_writer [--repeats 9]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import IO

import msgspec
from mcap.reader import SeekingReader
from mcap.writer import CompressionType, Writer

from common.messages import Message
from common.scenario_file import load_scenario
from scenarios.offline import run_offline
from scenarios.recording.mcap_file import NO_SPAN_LIMIT_NS, McapFile
from scenarios.recording.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, SEQUENCE_MODULUS, json_schema
from scenarios.recording.sink import CHUNK_SIZE_BYTES

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
LIBRARY = "bench_mcap_writer"
#: About what the recorder takes from its queue at each drain (every 10 ms at 3 kHz).
BATCH = 30

#: A schema (name, data), a channel (topic, schema index), a message (channel index, sequence, log time,
#: publish time, data).
Schema = tuple[str, bytes]
Channel = tuple[str, int]
Row = tuple[int, int, int, int, bytes]


def run_messages() -> tuple[list[Schema], list[Channel], list[Row]]:
    """The schemas, channels and encoded messages of a 2 s offline run of the paper example."""
    written: list[tuple[str, Message, int]] = []
    keep = SimpleNamespace(write=lambda *message: written.append(message), close=lambda: None)
    run_offline(load_scenario(PAPER, ["duration_s=2"]), sinks=[keep], pair="offline")
    encode = msgspec.json.Encoder().encode
    schemas: dict[type[Message], int] = {}
    channels: dict[str, tuple[int, int]] = {}  # per key, in the order of first use: its index and schema
    rows: list[Row] = []
    for key, message, log_time_ns in written:
        schema = schemas.setdefault(type(message), len(schemas))
        channel, _ = channels.setdefault(key, (len(channels), schema))
        rows.append((channel, message.seq % SEQUENCE_MODULUS, log_time_ns, message.mono_ns, encode(message)))
    return ([(kind.__name__, encode(json_schema(kind))) for kind in schemas],
            [(key, schema) for key, (_, schema) in channels.items()], rows)


def write_mcap_file(stream: IO[bytes], schemas: list[Schema], channels: list[Channel], rows: list[Row],
                    batch: int) -> None:
    file = McapFile(stream, LIBRARY, chunk_span_ns=NO_SPAN_LIMIT_NS, chunk_size_bytes=CHUNK_SIZE_BYTES)
    schema_ids = [file.register_schema(name, SCHEMA_ENCODING, data) for name, data in schemas]
    channel_ids = [file.register_channel(topic, MESSAGE_ENCODING, schema_ids[schema])
                   for topic, schema in channels]
    messages = [(channel_ids[channel], *rest) for channel, *rest in rows]
    add = file.add_messages
    if batch == 1:
        for message in messages:
            add((message,))
    else:
        for start in range(0, len(messages), batch):
            add(messages[start:start + batch])
    file.finish()


def write_library(stream: IO[bytes], schemas: list[Schema], channels: list[Channel], rows: list[Row],
                  batch: int) -> None:
    writer = Writer(stream, chunk_size=CHUNK_SIZE_BYTES, compression=CompressionType.ZSTD)
    writer.start(profile="", library=LIBRARY)
    schema_ids = [writer.register_schema(name, SCHEMA_ENCODING, data) for name, data in schemas]
    channel_ids = [writer.register_channel(topic, MESSAGE_ENCODING, schema_ids[schema])
                   for topic, schema in channels]
    add = writer.add_message
    for channel, sequence, log_time, publish_time, data in rows:
        add(channel_ids[channel], log_time, data, publish_time, sequence)
    writer.finish()


Write = Callable[[IO[bytes], list[Schema], list[Channel], list[Row], int], None]


def messages_per_s(write: Write, batch: int, schemas: list[Schema], channels: list[Channel],
                   rows: list[Row], path: Path) -> float:
    with path.open("wb") as stream:
        start = time.perf_counter()
        write(stream, schemas, channels, rows, batch)
        stream.flush()
        elapsed = time.perf_counter() - start
    with path.open("rb") as stream:
        read = sum(1 for _ in SeekingReader(stream, validate_crcs=True).iter_messages(log_time_order=False))
    if read != len(rows):
        raise SystemExit(f"{write.__name__} wrote {read} of {len(rows)} messages")
    return len(rows) / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=9, help="runs of each writer (default 9)")
    args = parser.parse_args()
    schemas, channels, rows = run_messages()
    cases = {
        "McapFile, one message per call": (write_mcap_file, 1),
        f"McapFile, batches of {BATCH}": (write_mcap_file, BATCH),
        "mcap.writer.Writer, one message per call": (write_library, 1),
    }
    rates: dict[str, list[float]] = {name: [] for name in cases}
    with tempfile.TemporaryDirectory() as folder:
        for _ in range(args.repeats):  # interleaved, so that a slow moment of the machine hits all
            for name, (write, batch) in cases.items():
                rates[name].append(messages_per_s(write, batch, schemas, channels, rows,
                                                  Path(folder) / "bench.mcap"))
    print(f"{len(rows)} messages of a 2 s offline run of the paper example, {len(channels)} channels; "
          f"median of {args.repeats} runs")
    medians = {name: statistics.median(values) for name, values in rates.items()}
    for name, rate in medians.items():
        print(f"  {name:42s} {rate:10,.0f} messages/s  ({1e6 / rate:5.2f} us a message)")
    library = medians["mcap.writer.Writer, one message per call"]
    single, batched = medians["McapFile, one message per call"], medians[f"McapFile, batches of {BATCH}"]
    print(f"McapFile / Writer: {single / library:.1f}x one message per call, {batched / library:.1f}x in "
          f"batches of {BATCH}")


if __name__ == "__main__":
    main()
