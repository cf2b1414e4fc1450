"""The recorder process: every message of a pair, into one MCAP file.

``python -m scenarios.recording.recorder --pair ID --out FILE --config FILE [--set KEY=VALUE]...
[zenoh flags]``

It subscribes to ``teleop/<pair>/**``, decodes each sample by its stream name (``master/state``,
``slave/feedback``, ``slave/truth``, ``<station>/status``, ``estop``, ``<station>/clock/{ping,pong}``, and
the link emulator's ``link/...`` decisions) and writes it through :class:`scenarios.recording.sink.McapSink`
with its arrival time on this host's ``CLOCK_MONOTONIC`` as the log time. What does not decode (an
unknown key, garbage, another schema version) is counted by key and reason, not recorded; a message with
a non-finite number is recorded (it is data, not an attack: a station's status has NaN latencies before
its first input).

Zenoh's callback (on zenoh-python's own callback thread, see :data:`INDIRECT`) only queues the key, the
payload and the arrival time; the main thread decodes and writes what has queued every
:data:`scenarios.recording.sink.FLUSH_POLL_NS` (10 ms), in one batch. Decoding and writing in the callback,
one sample at a time, cost 35–40 µs of CPU a sample at 3 kHz (``benchmarks.bench_recorder``), several
times what the same work costs in a loop.

It prints ``ready`` on standard output once subscribed. Chunks are closed at most 100 ms after their
oldest message arrived (the time it waited in the queue counts), so a killed recorder loses at most the
last 100 ms (``teleop-scenario salvage`` repairs the file). On SIGINT or SIGTERM, or after
``--duration-s``, it closes the session, writes what is still queued, finishes the file and prints how
many messages it wrote per key. It never forks (a child of a process with a zenoh session hangs).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter, defaultdict, deque
from pathlib import Path

import zenoh

from common.messages import (
    Message,
    stream_type,
)
from common.scenario_file import ConfigError, load_scenario
from common.wire import WireDecoder
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_OK
from runtime.pair import pair_id
from runtime.signals import stop_on_signals
from runtime.transport import ZenohConfigError, add_zenoh_arguments, open_session, zenoh_config, zenoh_options
from scenarios.recording.mcap_file import MAX_CHANNELS
from scenarios.recording.sink import FLUSH_POLL_NS, McapSink

#: Why a sample's key is not recorded: no stream of a pair has that name, or the recording already has a
#: channel for as many keys as MCAP allows (a peer that invents ``link/...`` keys).
UNKNOWN_KEY = "unknown_key"
TOO_MANY_KEYS = "too_many_keys"
#: Most samples waiting for the writer: 30 s of a pair's 3 kHz, some 10 MB.
MAX_QUEUED = 100_000
#: Zenoh's network thread hands each sample to a channel (256 deep) that one Python thread empties
#: into :meth:`Recorder.on_sample`, instead of taking the GIL itself: the sockets are read while the main
#: thread holds the GIL, and it costs less CPU than a direct callback at 3 kHz, for the same arrival
#: times (``benchmarks.bench_recorder``).
INDIRECT = True


class Recorder:
    """Queues the samples of one pair as they arrive, and decodes and writes them in batches.

    Parameters
    ----------
    sink : McapSink
        Where the messages go.
    pair : str
        The pair id.
    """

    def __init__(self, sink: McapSink, pair: str) -> None:
        self.sink = sink
        self.prefix = f"teleop/{pair}/"
        self.stopping = False
        # A deque, because zenoh's threads append while the main thread pops (both atomic in CPython).
        self._queue: deque[tuple[str, bytes, int]] = deque()
        self._decoders: dict[str, WireDecoder[Message] | str] = {}
        self._recorded_keys = 0
        self.skipped: defaultdict[str, Counter[str]] = defaultdict(Counter)
        #: Samples refused because MAX_QUEUED were already waiting.
        self.overflowed = 0

    def _decoder(self, key: str) -> WireDecoder[Message] | str:
        """The decoder of a key seen for the first time, or why it is not recorded."""
        kind = stream_type(key[len(self.prefix):]) if key.startswith(self.prefix) else None
        if kind is None:
            decoder: WireDecoder[Message] | str = UNKNOWN_KEY
        elif self._recorded_keys >= MAX_CHANNELS:
            decoder = TOO_MANY_KEYS
        else:
            decoder = WireDecoder(kind, require_finite=False)
            self._recorded_keys += 1
        self._decoders[key] = decoder
        return decoder

    def on_sample(self, sample: zenoh.Sample) -> None:
        """Queue one sample for :meth:`drain` (zenoh's callback: it does as little as it can).

        Parameters
        ----------
        sample : zenoh.Sample
            What arrived.
        """
        arrival_ns = time.monotonic_ns()  # first: the log time is the arrival, not the end of decoding
        if self.stopping:
            return
        if len(self._queue) >= MAX_QUEUED:
            # The writer has stalled for seconds, or a peer floods: lose samples, not the process.
            self.overflowed += 1
            return
        self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), arrival_ns))

    def drain(self) -> int:
        """Decode every sample queued so far and write the valid ones to the sink, in arrival order.

        Call it before each :meth:`McapSink.flush_if_due`, so that a chunk that is due also takes what
        waited in the queue; the sink counts a chunk's age from its oldest message's arrival.

        Returns
        -------
        int
            How many samples were taken from the queue (recorded or not).
        """
        queue = self._queue
        taken = len(queue)  # what arrives meanwhile waits for the next call
        batch: list[tuple[str, Message, int]] = []
        for _ in range(taken):
            key, payload, arrival_ns = queue.popleft()
            decoder = self._decoders.get(key)
            if decoder is None:
                decoder = self._decoder(key)
            if isinstance(decoder, str):
                self.skipped[key][decoder] += 1
                continue
            message = decoder.decode(payload)
            if isinstance(message, str):
                self.skipped[key][message] += 1
                continue
            batch.append((key, message, arrival_ns))
        if batch:
            # Zenoh's threads take their arrival times and queue in either order: the oldest may not be first.
            self.sink.write_many(batch, received_ns=min(arrival_ns for _, _, arrival_ns in batch))
        return taken


def recorder_parser() -> argparse.ArgumentParser:
    """The recorder's command line.

    ``--mode`` is the recording's run mode (as in ``teleop-scenario run``); zenoh's session mode, which
    :func:`runtime.transport.add_zenoh_arguments` would call ``--mode``, is ``--zenoh-mode`` here.

    Returns
    -------
    argparse.ArgumentParser
        The parser.
    """
    parser = argparse.ArgumentParser(
        prog="python -m scenarios.recording.recorder", conflict_handler="resolve",
        description="Record every message of a master-slave pair into one MCAP file.",
    )
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID",
                        help="the pair: records teleop/<ID>/** (default: default)")
    parser.add_argument("--out", required=True, metavar="FILE", help="the MCAP file to write")
    parser.add_argument("--config", required=True, metavar="FILE",
                        help="the scenario file (TOML), stored in the recording's metadata")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override a key of the scenario, as for teleop-scenario run (repeatable)")
    parser.add_argument("--duration-s", type=float, default=0.0, metavar="S",
                        help="stop after S seconds (default 0: until SIGINT or SIGTERM)")
    add_zenoh_arguments(parser)
    # Replaces zenoh's --mode (conflict_handler="resolve"), which moves to --zenoh-mode.
    parser.add_argument("--mode", dest="run_mode", choices=("realtime", "offline"), default="realtime",
                        help="the run mode stored in the metadata (default realtime)")
    parser.add_argument("--zenoh-mode", dest="mode", choices=("peer", "client", "router"), default="peer",
                        help="zenoh session mode (default peer)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the recorder.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after a clean stop, 2 for bad input, a file that cannot be written, or a session that
        cannot be opened.
    """
    args = recorder_parser().parse_args(argv)
    name = "teleop-recorder"
    options = zenoh_options(args)
    try:
        scenario = load_scenario(args.config, args.set)
        config = zenoh_config(options)
    except (ConfigError, ZenohConfigError) as error:
        return bad_input(name, str(error))
    out = Path(args.out)
    stop = stop_on_signals()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        sink = McapSink(out, scenario, mode=args.run_mode, pair=args.pair)
    except OSError as error:
        return bad_input(name, f"--out {out}: cannot create the recording: {error.strerror or error}")
    recorder = Recorder(sink, args.pair)
    try:
        try:
            session = open_session(config, options.config_file)
        except ConnectionError as error:
            return bad_input(name, f"cannot open the zenoh session: {error}")
        with session:
            session.declare_subscriber(f"teleop/{args.pair}/**",
                                       zenoh.handlers.Callback(recorder.on_sample, indirect=INDIRECT))
            print("ready", flush=True)
            deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else None
            while not stop.wait(FLUSH_POLL_NS / 1e9):
                recorder.drain()
                sink.flush_if_due()
                if deadline is not None and time.monotonic() >= deadline:
                    break
            recorder.stopping = True
        # Callbacks may fire while the session closes; what they queued before stopping is recorded.
        recorder.drain()
    finally:
        recorder.stopping = True
        sink.close()
    print(f"recorded {sink.messages_written} messages in {sink.chunks_flushed} chunks to {out}")
    for key, count in sorted(sink.counts.items()):
        print(f"  {key}: {count}")
    for key, reasons in sorted(recorder.skipped.items()):
        detail = ", ".join(f"{count} {reason}" for reason, count in sorted(reasons.items()))
        print(f"{name}: not recorded from {key}: {detail}", file=sys.stderr)
    if recorder.overflowed:
        print(f"{name}: {recorder.overflowed} samples lost: the writer fell {MAX_QUEUED} samples behind",
              file=sys.stderr)
    sys.stdout.flush()
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
