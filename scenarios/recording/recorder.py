"""The recorder: every message of a pair into one MCAP file (``teleop-record``), or to the live view.

``teleop-record --pair ID --config FILE [--set KEY=VALUE]... --out FILE.mcap [--live [PORT]]
[--journals DIR]... [zenoh flags]`` (also ``python -m scenarios.recording.recorder``, as the scenario
runner starts it), and ``teleop-view --pair ID [--port PORT] [zenoh flags]``, which serves the live view
(:mod:`scenarios.recording.live`) without a file.

It subscribes to ``teleop/<pair>/**``, decodes each sample by its stream name (``master/state``,
``slave/feedback``, ``slave/truth``, ``<station>/status``, ``<station>/estop``,
``<station>/clock/{ping,pong}``, and the link emulator's ``link/...`` decisions) and writes it through
:class:`scenarios.recording.sink.McapSink` (and the live view) with its arrival on this host's
``CLOCK_MONOTONIC``, which :class:`scenarios.recording.timeline.ReceiptTimeline` turns into Unix time.
What does not decode (an unknown key, garbage, another schema version) is counted by key and reason,
not recorded; a message with a non-finite number is recorded (it is data, not an attack: a station's
status has NaN latencies before its first input). It reports on standard error every station that
appears or disappears (their liveliness tokens).

Zenoh's callback (on zenoh-python's own callback thread, see :data:`INDIRECT`) only queues the key, the
payload and the arrival time; the main thread decodes and writes what has queued every
:data:`scenarios.recording.sink.FLUSH_POLL_NS` (10 ms), in one batch. Decoding and writing in the callback,
one sample at a time, cost 35–40 µs of CPU a sample at 3 kHz (``benchmarks.bench_recorder``), several
times what the same work costs in a loop.

It prints ``ready`` on standard output once subscribed. Chunks are closed at most 100 ms after their
oldest message arrived (the time it waited in the queue counts), so a killed recorder loses at most the
last 100 ms (``teleop-scenario salvage`` repairs the file). On SIGINT (Ctrl-C) or SIGTERM, or after
``--duration-s``, it stops taking samples, writes what is still queued, finishes the file, prints how
many messages it wrote per key, and only then closes the session (whatever finishing the file raised): a
close that hangs (zenoh's waits for its links) costs no recording, and after
:data:`runtime.transport.CLOSE_TIMEOUT_S` the recorder says so and exits without it. With ``--journals
DIR`` it first merges into the file what the stations' journals in DIR hold and it did not receive
(:mod:`scenarios.recording.journal_merge`), and says how many it recovered. SIGUSR2 prints every thread's
stack to standard error (a recorder that seems stuck). It never forks (a child of a process with a zenoh
session hangs).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import traceback
from collections import Counter, defaultdict, deque
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NoReturn

import zenoh

from common.messages import Message, pair_streams, stream_type
from common.scenario_file import ConfigError, load_scenario
from common.wire import WireDecoder
from runtime.bad_input import bad_input, help_from_docstring
from runtime.exit_codes import EXIT_FAILED, EXIT_OK
from runtime.journal import journal_files
from runtime.pair import PAIR_HELP, pair_id
from runtime.presence import watch_presence
from runtime.signals import dump_threads_on_sigusr2, stop_on_signals
from runtime.station import MAX_DURATION_S
from runtime.transport import (
    CLOSE_TIMEOUT_S,
    ZenohConfigError,
    add_zenoh_arguments,
    close_session,
    number_in,
    open_session,
    zenoh_config,
    zenoh_options,
)
from scenarios.recording.journal_merge import MergeReport, Received, merge_journals
from scenarios.recording.mcap_file import MAX_CHANNELS
from scenarios.recording.sink import FLUSH_POLL_NS, McapSink
from scenarios.recording.timeline import ReceiptTimeline

if TYPE_CHECKING:
    from scenarios.recording.live import LiveView

#: The live view's port when ``--live`` is given without one (the Foxglove WebSocket protocol's usual).
DEFAULT_PORT = 8765


def live_port(text: str) -> int:
    """Parse a ``--live`` or ``--port`` value: a TCP port, 0 for any free one.

    Parameters
    ----------
    text : str
        The value.

    Returns
    -------
    int
        The port.
    """
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is outside 0 to 65535 (0: any free port)")
    return port

#: Why a sample's key is not recorded: no stream of a pair has that name, or the recording already has a
#: channel for as many keys as MCAP allows (a peer that invents ``link/...`` keys; the pair's own streams
#: always have theirs).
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
    sinks : sequence of McapSink or LiveView
        Where the messages go: each is given every batch.
    pair : str
        The pair id.
    received : Received, optional
        Where to note every message recorded, for merging the stations' journals at the end.
    """

    def __init__(self, sinks: Sequence[McapSink | LiveView], pair: str,
                 received: Received | None = None) -> None:
        self.sinks = list(sinks)
        self.pair = pair
        self.prefix = f"teleop/{pair}/"
        self.received = received
        #: What merging the journals recovered (None: no journals were given, or nothing was recorded).
        self.merged: MergeReport | None = None
        self.stopping = False
        # A deque, because zenoh's threads append while the main thread pops (both atomic in CPython).
        self._queue: deque[tuple[str, bytes, int]] = deque()
        # Held by a callback from its look at `stopping` to its append, and by stop().
        self._taking = threading.Lock()
        self._decoders: dict[str, WireDecoder[Message] | str] = {}
        #: The pair's own streams, for which the recording declares channels up front.
        self._declared = set(pair_streams())
        #: Other keys recorded (a peer inventing link/... keys), each a channel more.
        self._invented_keys = 0
        self.skipped: defaultdict[str, Counter[str]] = defaultdict(Counter)
        #: Samples refused because MAX_QUEUED were already waiting.
        self.overflowed = 0

    def decoder(self, key: str) -> WireDecoder[Message] | str:
        """The decoder of a key, or why it is not recorded.

        Parameters
        ----------
        key : str
            The whole key.

        Returns
        -------
        WireDecoder or str
            Its decoder, made on first use, or the reason (:data:`UNKNOWN_KEY`, :data:`TOO_MANY_KEYS`).
        """
        known = self._decoders.get(key)
        if known is not None:
            return known
        name = key[len(self.prefix):] if key.startswith(self.prefix) else ""
        kind = stream_type(name) if name else None
        if kind is None:
            decoder: WireDecoder[Message] | str = UNKNOWN_KEY
        elif name not in self._declared and self._invented_keys >= MAX_CHANNELS - len(self._declared):
            decoder = TOO_MANY_KEYS
        else:
            decoder = WireDecoder(kind, require_finite=False)
            self._invented_keys += name not in self._declared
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
        with self._taking:
            if self.stopping:
                return
            if len(self._queue) >= MAX_QUEUED:
                # The writer has stalled for seconds, or a peer floods: lose samples, not the process.
                self.overflowed += 1
                return
            self._queue.append((str(sample.key_expr), sample.payload.to_bytes(), arrival_ns))

    def stop(self) -> None:
        """Take no more samples: once this returns, no callback queues one that the next drain misses."""
        with self._taking:
            self.stopping = True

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
        received = self.received
        for _ in range(taken):
            key, payload, arrival_ns = queue.popleft()
            decoder = self._decoders.get(key)
            if decoder is None:
                decoder = self.decoder(key)
            if isinstance(decoder, str):
                self.skipped[key][decoder] += 1
                continue
            message = decoder.decode(payload)
            if isinstance(message, str):
                self.skipped[key][message] += 1
                continue
            batch.append((key, message, arrival_ns))
            if received is not None:
                received.note(key, message)
        if batch:
            # Zenoh's threads take their arrival times and queue in either order: the oldest may not be first.
            oldest_ns = min(arrival_ns for _, _, arrival_ns in batch)
            for sink in self.sinks:
                sink.write_many(batch, received_ns=oldest_ns)
        return taken

    def merge_journals(self, directories: Sequence[Path], wall_minus_mono_ns: int) -> None:
        """Write into the recording what the stations' journals hold and it did not receive.

        Call it once the recorder has stopped receiving and has drained its queue, before the sinks close
        (see :mod:`scenarios.recording.journal_merge`).

        Parameters
        ----------
        directories : sequence of Path
            Where the journals are.
        wall_minus_mono_ns : int
            The recorder's wall clock minus its ``CLOCK_MONOTONIC``.
        """
        recording = next((sink for sink in self.sinks if isinstance(sink, McapSink)), None)
        if self.received is None or recording is None:
            return
        self.received.stop_ns = time.monotonic_ns()  # the window: what was sent while it recorded
        self.merged = merge_journals(journal_files(directories), self.pair, self.received,
                                     wall_minus_mono_ns, recording, self.decoder)

    def flush_if_due(self) -> None:
        """Close the recording's open chunk if it is due (see :meth:`McapSink.flush_if_due`)."""
        for sink in self.sinks:
            if isinstance(sink, McapSink):
                sink.flush_if_due()


def recorder_parser(prog: str, record: bool) -> argparse.ArgumentParser:
    """The command line of ``teleop-record`` (``record``) or ``teleop-view``.

    Parameters
    ----------
    prog : str
        The command's name.
    record : bool
        Record to a file (``--config``, ``--out`` and ``--live``), or serve the live view only
        (``--port``).

    Returns
    -------
    argparse.ArgumentParser
        The parser.
    """
    description, epilog = help_from_docstring(__doc__)
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog)
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    if record:
        parser.add_argument("--out", required=True, metavar="FILE", help="the MCAP file to write")
        parser.add_argument("--config", required=True, metavar="FILE",
                            help="the stations' scenario file (TOML), stored in the recording's metadata")
        parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                            help="override a key of the scenario, as the stations were given (repeatable)")
        parser.add_argument("--live", type=live_port, nargs="?", const=DEFAULT_PORT, metavar="PORT",
                            help=f"also serve the live view on PORT (default {DEFAULT_PORT}; 0: any free "
                                 "port)")
    else:
        parser.add_argument("--port", type=live_port, default=DEFAULT_PORT, metavar="PORT",
                            help=f"serve the live view on PORT (default {DEFAULT_PORT}; 0: any free port)")
    if record:
        parser.add_argument("--journals", type=Path, action="append", default=[], metavar="DIR",
                            help="when stopping, merge into the recording what the stations' journals in DIR "
                                 "(their --journal-dir) hold and it did not receive, sent while it recorded "
                                 "(repeatable)")
    parser.add_argument("--host", default="127.0.0.1", metavar="ADDRESS",
                        help="the address the live view listens on (default 127.0.0.1; 0.0.0.0 for every "
                             "interface)")
    parser.add_argument("--duration-s", type=number_in(0.0, MAX_DURATION_S, "s"), default=0.0, metavar="S",
                        help="stop after S seconds (default 0: until Ctrl-C, SIGINT or SIGTERM)")
    add_zenoh_arguments(parser)
    return parser


class _Presence:
    """Reports the stations that appear and disappear, on standard error and to the live view."""

    def __init__(self, prog: str, pair: str, live: LiveView | None) -> None:
        self._prog, self._pair, self._live = prog, pair, live

    def __call__(self, station: str, alive: bool) -> None:
        print(f"{self._prog}: the {station} station of pair {self._pair} "
              f"{'is up' if alive else 'is gone (its liveliness token was withdrawn)'}",
              file=sys.stderr, flush=True)
        if self._live is not None:
            self._live.presence(station, alive)


def serve(prog: str, argv: list[str], record: bool) -> int:
    """Run ``teleop-record`` (``record``) or ``teleop-view`` until a signal or ``--duration-s``.

    Parameters
    ----------
    prog : str
        The command's name.
    argv : list of str
        The arguments.
    record : bool
        Record to a file (and serve the live view with ``--live``), or serve the live view only.

    Returns
    -------
    int
        0 after a clean stop, 2 for bad input, a file that cannot be written, a port that cannot be
        served, or a session that cannot be opened.
    """
    args = recorder_parser(prog, record).parse_args(argv)
    options = zenoh_options(args)
    try:
        scenario = load_scenario(args.config, args.set) if record else None
        config = zenoh_config(options)
    except (ConfigError, ZenohConfigError) as error:
        return bad_input(prog, str(error))
    timeline = ReceiptTimeline()
    stop = stop_on_signals()
    dump_threads_on_sigusr2()
    sinks: list[McapSink | LiveView] = []
    port = args.live if record else args.port
    if port is not None:
        # Imported here: foxglove-sdk is needed only for the live view.
        from scenarios.recording.live import LiveView

        try:
            sinks.append(LiveView(args.pair, timeline, args.host, port))
        except OSError as error:
            return bad_input(prog, f"--{'live' if record else 'port'} {port}: {error}")
        print(f"{prog}: live view of pair {args.pair} on ws://{args.host}:{sinks[-1].port} (Foxglove: "
              "Open connection, Foxglove WebSocket)", file=sys.stderr, flush=True)
    if scenario is not None:
        out = Path(args.out)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(McapSink(out, scenario, mode="realtime", pair=args.pair, timeline=timeline))
        except OSError as error:
            for sink in sinks:
                sink.close()
            return bad_input(prog, f"--out {out}: cannot create the recording: {error.strerror or error}")
    journals: list[Path] = args.journals if record else []
    recorder = Recorder(sinks, args.pair, Received(time.monotonic_ns()) if journals else None)
    session = None
    stopped = False  # a clean stop, whose counts are printed
    try:
        try:
            session = open_session(config, options.config_file)
        except ConnectionError as error:
            return bad_input(prog, f"cannot open the zenoh session: {error}")
        live = next((s for s in sinks if not isinstance(s, McapSink)), None)
        watch_presence(session, args.pair, _Presence(prog, args.pair, live))
        session.declare_subscriber(f"teleop/{args.pair}/**",
                                   zenoh.handlers.Callback(recorder.on_sample, indirect=INDIRECT))
        print("ready", flush=True)
        deadline = time.monotonic() + args.duration_s if args.duration_s > 0 else None
        while not stop.wait(FLUSH_POLL_NS / 1e9):
            recorder.drain()
            recorder.flush_if_due()
            if deadline is not None and time.monotonic() >= deadline:
                break
        recorder.stop()
        recorder.drain()
        recorder.merge_journals(journals, timeline.wall_minus_mono_ns)
        stopped = True
    finally:
        recorder.stop()
        # The file is finished, and the counts printed, before the session closes: a close that hangs
        # must not cost the recording. The session is closed whatever the sinks' closing raised.
        try:
            for sink in sinks:
                sink.close()
            if stopped:
                _report(prog, recorder)
        finally:
            if session is not None and not close_session(session, CLOSE_TIMEOUT_S):
                _exit_without_session(prog)
    return EXIT_OK


def _exit_without_session(prog: str) -> NoReturn:
    """End the process whose session would not close: its file is finished; an error under way is printed."""
    failure = sys.exc_info()[1]
    print(f"{prog}: zenoh did not close the session within {CLOSE_TIMEOUT_S:g} s; exiting without it",
          file=sys.stderr, flush=True)
    if failure is not None:
        traceback.print_exception(failure)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(EXIT_OK if failure is None else EXIT_FAILED)


def _report(prog: str, recorder: Recorder) -> None:
    """Print what was recorded or served, and what was not."""
    for sink in recorder.sinks:
        if isinstance(sink, McapSink):
            print(f"recorded {sink.messages_written} messages in {sink.chunks_flushed} chunks to {sink.path}")
            for topic, count in sorted(sink.counts.items()):
                print(f"  {topic}: {count}")
        else:
            print(f"served {sum(sink.sent.values())} messages to the live view's clients")
    for topic, reasons in sorted(recorder.skipped.items()):
        detail = ", ".join(f"{count} {reason}" for reason, count in sorted(reasons.items()))
        print(f"{prog}: not recorded from {topic}: {detail}", file=sys.stderr)
    if recorder.merged is not None:
        merged = recorder.merged
        print(merged.describe())
        if merged.recovered:  # the network dropped something: worth a line in the log too
            print(f"{prog}: {merged.describe()}, which it had not received", file=sys.stderr)
        for problem in merged.problems:
            print(f"{prog}: journal: {problem}", file=sys.stderr)
    if recorder.overflowed:
        print(f"{prog}: {recorder.overflowed} samples lost: the writer fell {MAX_QUEUED} samples behind",
              file=sys.stderr)
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-record`` (and of ``python -m scenarios.recording.recorder``).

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
    return serve("teleop-record", argv if argv is not None else sys.argv[1:], record=True)


if __name__ == "__main__":
    sys.exit(main())
