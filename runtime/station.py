"""What both station processes share: flags, session, clock sync, emergency stop, status, the loop.

A station subclass drives its tick protocol (:mod:`master_station.protocol`, :mod:`slave_station.protocol`)
in :meth:`Station.tick`; this class stamps and sends its messages, runs the deadline loop around it,
answers and sends clock pings, listens to the emergency stop, publishes Status at 10 Hz, logs every state
change, and stops cleanly on SIGINT or SIGTERM with a final statistics line. The command line is read in
:func:`main_for` only: the station itself takes typed options (:class:`StationOptions`).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Protocol

import zenoh

from common.config import Link, Scenario
from common.messages import (
    NO_EPOCH,
    ClockPing,
    ClockPong,
    Message,
    Status,
    Time,
    clock_key,
    envelope,
    key,
    liveliness_key,
    wire_encoding,
)
from common.safety import RUNNING, SafetyState
from common.scenario_file import ConfigError, load_scenario
from common.wire import UNSOLICITED, WireDecoder, encode
from runtime.bad_input import bad_input
from runtime.clock_sync import ClockSync
from runtime.emergency_stop import EmergencyStopResponder
from runtime.exit_codes import EXIT_OK
from runtime.journal import Journal
from runtime.latest_input import LATENCY_WINDOW, LatestInput, input_figures, input_for
from runtime.pair import PAIR_HELP, pair_id
from runtime.phase_lock import PhaseLock
from runtime.signals import dump_threads_on_sigusr2
from runtime.ticker import DeadlineTicker, enable_sched_fifo, quantiles
from runtime.transport import (
    StreamClass,
    ZenohConfigError,
    add_zenoh_arguments,
    declare_publisher,
    number_in,
    open_session,
    zenoh_config,
    zenoh_options,
)

#: Status messages (and clock pings) per second.
STATUS_RATE_HZ = 10.0
#: The tick thread's SCHED_FIFO priority (the journal's writer runs one below it).
TICK_PRIORITY = 50
#: How long a thread may hold the GIL while another waits for it.
GIL_SWITCH_INTERVAL_S = 1e-4
#: Pings awaiting a pong that are remembered (at 10 Hz, 3 s of lost pongs).
PINGS_REMEMBERED = 32
#: How long a stopping station waits for its last messages to leave.
LINGER_S = 0.1
#: State changes kept in Status.
TRANSITIONS_KEPT = 8

#: How long before each deadline a station spins by default (a sleeping thread wakes ~90 us late).
DEFAULT_SPIN_US = 150.0
#: Longest --duration-s: a year. Longer runs are runs until stopped (0).
MAX_DURATION_S = 365 * 86400.0
#: Largest --clock-offset-ms and --clock-step-ms, either way: a day, far more than any two hosts'
#: clocks disagree by, and small enough that the stamped nanoseconds stay far inside the wire's int64.
MAX_CLOCK_SHIFT_MS = 86400e3


def station_parser(name: str, description: str) -> argparse.ArgumentParser:
    """The command line common to both stations.

    Parameters
    ----------
    name : str
        The command's name.
    description : str
        What it does.

    Returns
    -------
    argparse.ArgumentParser
        The parser.
    """
    parser = argparse.ArgumentParser(prog=name, description=description)
    parser.add_argument("--config", required=True, metavar="FILE", help="the scenario file (TOML)")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override a key of the scenario, as for teleop-scenario run (repeatable)")
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    parser.add_argument("--duration-s", type=number_in(0.0, MAX_DURATION_S, "s"), default=0.0, metavar="S",
                        help="stop after S seconds of operation with the peer, 0 to "
                             f"{MAX_DURATION_S:.0f} (365 days; default 0: run until stopped)")
    parser.add_argument("--no-sched-fifo", action="store_true",
                        help="do not ask for SCHED_FIFO (by default it is tried, with a warning on failure)")
    parser.add_argument("--spin-us", type=float, default=None, metavar="US",
                        help="spin this long before each deadline instead of sleeping, 0 to one tick "
                             f"(1e6 / timing.rate_hz us; default {DEFAULT_SPIN_US:g}, or a tick if shorter)")
    clock_shift = number_in(-MAX_CLOCK_SHIFT_MS, MAX_CLOCK_SHIFT_MS, "ms")
    parser.add_argument("--clock-offset-ms", type=clock_shift, default=0.0, metavar="MS",
                        help="add MS to this station's clock (to test unsynchronised hosts), "
                             f"-{MAX_CLOCK_SHIFT_MS:.0f} to {MAX_CLOCK_SHIFT_MS:.0f} (a day; default 0)")
    parser.add_argument("--clock-step-ms", type=clock_shift, default=0.0, metavar="MS",
                        help="on SIGUSR1, step this station's clock by MS (to test a host whose clock "
                             f"steps), -{MAX_CLOCK_SHIFT_MS:.0f} to {MAX_CLOCK_SHIFT_MS:.0f} "
                             "(default 0: off)")
    parser.add_argument("--phase-lock", action="store_true",
                        help="slave: lock the ticks to the master's arrivals: a tick runs as its state "
                             "arrives, on zenoh's receiving thread, and the deadlines come to fall just "
                             "after the arrivals, for the ticks whose state is late (less latency; more "
                             "deadline misses on a host whose cores the other processes share; the master "
                             "ignores it)")
    parser.add_argument("--journal-dir", type=Path, default=None, metavar="DIR",
                        help="keep every message sent in DIR/<station>-<epoch>.journal, for a recorder "
                             "given --journals DIR to merge what it did not receive (default: no journal)")
    parser.add_argument("--quiet", action="store_true", help="log only warnings and errors")
    parser.add_argument("--link-emulated", action="store_true",
                        help="a link emulator applies the scenario's [link] impairment between the stations "
                             "(teleop-scenario run sets it); without it a station whose scenario asks for "
                             "impairment warns that nothing applies it")
    add_zenoh_arguments(parser)
    return parser


@dataclass(frozen=True)
class StationOptions:
    """How a station runs, from its command line (see :func:`station_parser`).

    Attributes
    ----------
    pair : str
        The pair id: keys live under ``teleop/<pair>/``.
    duration_s : float
        Stop after this much operation with the peer; 0: run until stopped.
    sched_fifo : bool
        Ask for SCHED_FIFO.
    spin_us : float
        How long before each deadline the loop spins instead of sleeping.
    clock_offset_ms : float
        Added to the station's clocks (to test unsynchronised hosts).
    clock_step_ms : float
        Step of the clocks on SIGUSR1 (0: off).
    quiet : bool
        Log only warnings and errors.
    link_emulated : bool
        A link emulator applies the scenario's ``[link]`` between the stations.
    phase_lock : bool
        Lock the ticks to the input's arrivals, for a station that can (:attr:`Station.locks_phase`).
    journal_dir : Path or None
        Where to keep the journal of what the station sends (:mod:`runtime.journal`); None: no journal.
    """

    pair: str = "default"
    duration_s: float = 0.0
    sched_fifo: bool = True
    spin_us: float = DEFAULT_SPIN_US
    clock_offset_ms: float = 0.0
    clock_step_ms: float = 0.0
    quiet: bool = False
    link_emulated: bool = False
    phase_lock: bool = False
    journal_dir: Path | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace, rate_hz: float) -> StationOptions:
        """The options of a parsed command line, for a station ticking at ``rate_hz``.

        Parameters
        ----------
        args : argparse.Namespace
            From :func:`station_parser`.
        rate_hz : float
            The scenario's tick rate: ``--spin-us`` defaults to :data:`DEFAULT_SPIN_US` or one tick,
            whichever is shorter.

        Returns
        -------
        StationOptions
            The options.
        """
        spin_us = args.spin_us if args.spin_us is not None else min(DEFAULT_SPIN_US, 1e6 / rate_hz)
        return cls(pair=args.pair, duration_s=args.duration_s, sched_fifo=not args.no_sched_fifo,
                   spin_us=spin_us, clock_offset_ms=args.clock_offset_ms, clock_step_ms=args.clock_step_ms,
                   quiet=args.quiet, link_emulated=args.link_emulated, phase_lock=args.phase_lock,
                   journal_dir=args.journal_dir)


class TickProtocol(Protocol):
    """What the scaffold reads of a station's tick protocol."""

    safety: SafetyState

    @property
    def operating(self) -> bool:
        """Whether the station operates with its peer (for --duration-s)."""
        ...

    @property
    def finished(self) -> bool:
        """Whether the peer has ended the run (the station then stops too)."""
        ...


class Station:
    """The scaffold of a station process (see the module docstring).

    Parameters
    ----------
    name : str
        ``"master"`` or ``"slave"``.
    peer : str
        The other station's name.
    options : StationOptions
        How it runs.
    scenario : Scenario
        The validated scenario.
    session : zenoh.Session
        The open session.
    make_protocol : callable
        Builds the station's tick protocol, given :meth:`stamp` to stamp its messages with.
    """

    protocol: TickProtocol
    #: Whether ``--phase-lock`` locks this station's ticks to its input's arrivals (the slave's do).
    locks_phase = False

    def __init__(
        self, name: str, peer: str, options: StationOptions, scenario: Scenario, session: zenoh.Session,
        make_protocol: Callable[[Callable[[str], dict[str, int]]], TickProtocol],
    ) -> None:
        self.name, self.peer = name, peer
        self.options, self.scenario, self.session = options, scenario, session
        self.pair = options.pair
        self.epoch = os.urandom(8).hex()
        # First: a directory it cannot write to is the user's mistake, reported before anything is declared.
        self.journal = (Journal(options.journal_dir, self.pair, name, self.epoch)
                        if options.journal_dir is not None else None)
        self._offset_ns = round(options.clock_offset_ms * 1e6)
        self.clock = ClockSync()
        self.transitions: deque[str] = deque(maxlen=TRANSITIONS_KEPT)
        self.stopping = False
        self.inputs: list[LatestInput[Any]] = []
        #: Whether the run's ticks are locked to the input's arrivals, and how many ticks started as their
        #: input arrived (the Status says both).
        self._phase_locked = False
        self._ticks_on_arrival = 0
        #: The newest input a tick has seen, and the status period's use latencies and loop delays (ns).
        self._used: Message | None = None
        self._use_ns: list[int] = []
        self._loop_ns: list[int] = []
        self._subscribers: list[zenoh.Subscriber] = []
        self._seq: dict[str, int] = {}
        self._publishers: dict[tuple[str, StreamClass], zenoh.Publisher] = {}
        self._pong_decoder = WireDecoder(ClockPong)
        self._ping_decoder = WireDecoder(ClockPing)
        #: Rejections on the clock and emergency-stop keys (the control streams count their own).
        self._side_rejected: Counter[str] = Counter()
        #: t1 of the pings still awaiting their pong (the last few only: a lost pong is forgotten).
        self._pings_sent: set[int] = set()
        if options.clock_step_ms:
            signal.signal(signal.SIGUSR1, self._step_clock)
        # Before anything that answers the network: a command may come in at once.
        self.protocol = make_protocol(self.stamp)
        self._estop = EmergencyStopResponder(
            session, self.pair, name, peer, lambda: self.state, self.stamp,
            lambda stream, ack: self.send(stream, ack, StreamClass.BULK), self.log)
        self.subscribe(clock_key(peer, "ping"), self._on_ping)
        self.subscribe(clock_key(peer, "pong"), self._on_pong)
        #: The newest Status, encoded, for whoever asks (:meth:`_answer_status`).
        self._last_status: bytes | None = None
        status_key = key(self.pair, f"{name}/status")
        self._status_queryable = session.declare_queryable(
            status_key, lambda query: self._answer_status(query, status_key))
        # Last: the station is up for the others once it can answer.
        self._alive = session.liveliness().declare_token(liveliness_key(self.pair, name))

    # -- time and messages -------------------------------------------------------------------------

    def _step_clock(self, signum: int, frame: FrameType | None) -> None:
        """SIGUSR1 with --clock-step-ms: the station's clock steps, as a host's might."""
        self._offset_ns += round(self.options.clock_step_ms * 1e6)
        # A raw write: a buffered print could be interrupted by this very handler mid-write.
        os.write(sys.stderr.fileno(), f"teleop-{self.name}[{self.pair}]: clock stepped by "
                                      f"{self.options.clock_step_ms:+g} ms\n".encode())

    def now_ns(self) -> int:
        """Read the station's monotonic clock (with the configured test offset)."""
        return time.monotonic_ns() + self._offset_ns

    def wall_ns(self) -> int:
        """Read the station's wall clock (with the configured test offset)."""
        return time.time_ns() + self._offset_ns

    def stamp(self, name: str) -> dict[str, Any]:
        """The envelope of the next message on a stream: epoch, the stream's next number, the clocks now.

        Parameters
        ----------
        name : str
            The stream, e.g. ``"master/state"`` (under ``teleop/<pair>/``).

        Returns
        -------
        dict
            ``epoch``, ``seq``, ``mono`` and ``wall``.
        """
        seq = self._seq.get(name, 0)
        self._seq[name] = seq + 1
        return envelope(seq, self.now_ns(), self.wall_ns(), self.epoch)

    def send(self, name: str, message: Message, stream: StreamClass) -> None:
        """Put a stamped message on its stream.

        Parameters
        ----------
        name : str
            The stream, under ``teleop/<pair>/``.
        message : Message
            The message, stamped by :meth:`stamp`.
        stream : StreamClass
            Its QoS class (a stream has a publisher per class it is sent with).
        """
        publisher = self._publishers.get((name, stream))
        if publisher is None:
            publisher = self._publishers[name, stream] = declare_publisher(
                self.session, key(self.pair, name), stream, type(message))
        payload = encode(message)
        publisher.put(payload)
        if self.journal is not None:
            self.journal.append(name, message.seq, payload)

    def publish(self, name: str, kind: type[Message], stream: StreamClass, **fields: Any) -> Message:
        """Stamp a message with :meth:`stamp` and send it.

        Parameters
        ----------
        name : str
            The stream, under ``teleop/<pair>/``.
        kind : type
            The message struct.
        stream : StreamClass
            Its QoS class.
        **fields
            The payload.

        Returns
        -------
        Message
            What was sent.
        """
        message = kind(**self.stamp(name), **fields)
        self.send(name, message, stream)
        return message

    def subscribe(self, name: str, handle: Callable[[bytes, int], None]) -> None:
        """Call ``handle(payload, arrival_ns)`` on zenoh's thread for every sample of a stream.

        Parameters
        ----------
        name : str
            The stream, under ``teleop/<pair>/``.
        handle : callable
            Must not block: it decodes and hands over, the tick reads.
        """
        def callback(sample: zenoh.Sample) -> None:
            # Callbacks may still fire while the session closes; a reply then has nowhere to go.
            if self.stopping:
                return
            try:
                handle(sample.payload.to_bytes(), self.now_ns())
            except zenoh.ZError:
                if not self.stopping:
                    raise

        self._subscribers.append(self.session.declare_subscriber(
            key(self.pair, name), zenoh.handlers.Callback(callback, indirect=False)))

    def input_stream(self, name: str, kind: type[Message]) -> LatestInput[Any]:
        """Subscribe to a peer's control stream through a :class:`LatestInput`.

        Parameters
        ----------
        name : str
            The stream.
        kind : type
            Its message struct.

        Returns
        -------
        LatestInput
            Holds the newest valid message; counts every rejection by reason.
        """
        latest: LatestInput[Any] = input_for(self.scenario, self.clock)
        decoder = WireDecoder(kind)

        def handle(payload: bytes, arrival_ns: int) -> None:
            decoded = decoder.decode(payload)
            if isinstance(decoded, str):
                latest.reject(decoded)
            else:
                latest.offer(decoded, arrival_ns)

        self.subscribe(name, handle)
        self.inputs.append(latest)
        return latest

    def _on_ping(self, payload: bytes, arrival_ns: int) -> None:
        ping = self._ping_decoder.decode(payload)
        if isinstance(ping, str):
            self._side_rejected[ping] += 1
            return
        self.publish(clock_key(self.name, "pong"), ClockPong, StreamClass.CLOCK, origin=ping.origin,
                     ping_mono=ping.mono, received_mono=Time.from_ns(arrival_ns))

    def _on_pong(self, payload: bytes, arrival_ns: int) -> None:
        pong = self._pong_decoder.decode(payload)
        if isinstance(pong, str):
            self._side_rejected[pong] += 1
            return
        if pong.origin != self.name:
            return  # the peer's answer to someone else's ping
        # Only an answer to a ping this station sent, with a causal exchange, may move the offset: a
        # forged one could poison it (and with absurd times, overflow the Status fields).
        if pong.ping_mono_ns not in self._pings_sent or not (
            pong.ping_mono_ns <= arrival_ns and pong.received_mono_ns <= pong.mono_ns
        ):
            self._side_rejected[UNSOLICITED] += 1
            return
        self._pings_sent.discard(pong.ping_mono_ns)
        steps = self.clock.steps
        estimate = self.clock.add_exchange(pong.ping_mono_ns, pong.received_mono_ns, pong.mono_ns, arrival_ns)
        if self.clock.steps != steps and estimate is not None:
            self.log(f"the {self.peer}'s clock and ours disagree by a step: offset now "
                     f"{estimate.peer_ahead_ns / 1e6:+.3f} ms", warning=True)

    def _answer_status(self, query: zenoh.Query, status_key: str) -> None:
        """On zenoh's thread: answer a query for this station's status with its newest Status."""
        status = self._last_status
        if status is None or self.stopping:
            query.drop()
            return
        try:
            with query:
                query.reply(status_key, status, encoding=zenoh.Encoding(wire_encoding(Status)))
        except zenoh.ZError:
            if not self.stopping:
                raise

    def _close_declarations(self) -> None:
        """Withdraw the status queryable and the liveliness token before the session closes."""
        for declared in (self._status_queryable, self._alive):
            with contextlib.suppress(zenoh.ZError):
                declared.undeclare()

    # -- states and logging ------------------------------------------------------------------------

    def log(self, text: str, warning: bool = False) -> None:
        """Print a line on standard error (unless --quiet, for non-warnings).

        Parameters
        ----------
        text : str
            The line.
        warning : bool
            Print even with --quiet.
        """
        if warning or not self.options.quiet:
            print(f"teleop-{self.name}[{self.pair}]: {text}", file=sys.stderr, flush=True)

    @property
    def state(self) -> str:
        """The station's safety state, as its tick protocol has it."""
        return self.protocol.safety.state

    @property
    def estop_engaged(self) -> bool:
        """Whether the emergency stop is engaged."""
        return self._estop.engaged

    def report_changes(self, decided_ns: int) -> None:
        """Log the protocol's state changes, stamped when the tick decided them; keep them for Status."""
        for change in self.protocol.safety.take_changes():
            self.transitions.append(change.entry(decided_ns))
            self.log(str(change), warning=change.after != RUNNING and not change.shutdown)

    # -- the loop ----------------------------------------------------------------------------------

    def tick(self) -> int:
        """One tick of the station: publish, take the newest input, advance (see the subclasses).

        Returns
        -------
        int
            When the tick decided the station's state (its changes are stamped with it, so that they
            precede the first message that carries them).
        """
        raise NotImplementedError

    def finish(self) -> None:
        """Publish what belongs at the end of the run, after --duration-s (nothing by default)."""

    def loop_delay_ns(self, used: Message, now_ns: int) -> int | None:
        """The loop delay that an input used at ``now_ns`` closes (None by default: only the master's)."""
        return None

    def _note_use(self, latest: Message, now_ns: int) -> None:
        """Take the use latency (and loop delay) of an input that a tick at ``now_ns`` is the first to use."""
        sent = self.clock.to_local_ns(latest.mono_ns)
        if sent is not None and len(self._use_ns) < LATENCY_WINDOW:
            self._use_ns.append(now_ns - sent)
        loop = self.loop_delay_ns(latest, now_ns)
        if loop is not None and len(self._loop_ns) < LATENCY_WINDOW:
            self._loop_ns.append(loop)

    def _taken_ms(self, samples: list[int]) -> tuple[float, float]:
        """The p50 and p99 of a status period's samples in ms (NaN for none), and a new period."""
        if not samples:
            return math.nan, math.nan
        p50, p99, _ = quantiles(samples)
        samples.clear()
        return p50 / 1e6, p99 / 1e6

    def _status(self, ticker: DeadlineTicker, fifo: bool) -> None:
        p50, p99, worst = ticker.window_quantiles_us()
        inputs = input_figures(self.inputs, self._side_rejected + self._estop.rejected)
        estimate = self.clock.estimate
        peer_epoch = next((s.latest.epoch for s in self.inputs if s.latest is not None), NO_EPOCH)
        (use_p50, use_p99), (loop_p50, loop_p99) = self._taken_ms(self._use_ns), self._taken_ms(self._loop_ns)
        status = self.publish(
            f"{self.name}/status", Status, StreamClass.BULK, station=self.name, state=self.state,
            sched_fifo=fifo, phase_locked=self._phase_locked, ticks=ticker.tick,
            ticks_on_arrival=self._ticks_on_arrival,
            deadline_misses=ticker.misses, lateness_p50_us=p50, lateness_p99_us=p99, lateness_max_us=worst,
            lateness_histogram=list(ticker.histogram),
            accepted=inputs.accepted, rejected=inputs.rejected, latency_p50_ms=inputs.latency_p50_ms,
            latency_p99_ms=inputs.latency_p99_ms, use_latency_p50_ms=use_p50, use_latency_p99_ms=use_p99,
            loop_delay_p50_ms=loop_p50, loop_delay_p99_ms=loop_p99,
            clock_offset=Time.from_ns(estimate.peer_ahead_ns if estimate else 0),
            round_trip=Time.from_ns(estimate.round_trip_ns if estimate else 0), peer_epoch=peer_epoch,
            transitions=list(self.transitions))
        self._last_status = encode(status)
        ping = self.publish(clock_key(self.name, "ping"), ClockPing, StreamClass.CLOCK, origin=self.name)
        if len(self._pings_sent) >= PINGS_REMEMBERED:
            self._pings_sent.clear()
        self._pings_sent.add(ping.mono_ns)
        self._tend_journal()

    def _tend_journal(self) -> None:
        """If the journal had to end (a write failed), say so once and let it go."""
        journal = self.journal
        if journal is None or not journal.problem:
            return
        self.journal = None
        self.log(f"warning: {journal.problem}", warning=True)
        journal.close()

    def run(self) -> int:
        """Run the deadline loop until a signal, or --duration-s of operation.

        Returns
        -------
        int
            The exit code.
        """
        def stop(signum: int, frame: FrameType | None) -> None:
            self.stopping = True

        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGTERM, stop)
        fifo = False
        if self.options.sched_fifo:
            problem = enable_sched_fifo(TICK_PRIORITY)
            fifo = problem is None
            if problem:
                self.log(f"warning: SCHED_FIFO {problem}; running with the normal scheduler "
                         "(expect ~100 us of wake-up lateness)", warning=True)
            elif self.journal is not None and self.journal.writer_id is not None:
                # Under the tick, over the other processes: a busy host delays no write past the tick's.
                problem = enable_sched_fifo(TICK_PRIORITY - 1, self.journal.writer_id)
                if problem:
                    self.log(f"warning: the journal's writer: SCHED_FIFO {problem}", warning=True)
        # Zenoh's callbacks need the GIL too; with the default 5 ms switch interval a callback that
        # holds it when a deadline comes makes the tick that late.
        sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        rate = self.scenario.timing.rate_hz
        ticker = DeadlineTicker(rate, self.options.spin_us)
        status_every = max(1, round(rate / STATUS_RATE_HZ))
        operating_ticks, limit_ticks = 0, round(self.options.duration_s * rate)
        self.log(f"started: epoch {self.epoch}, {rate:g} Hz, waiting for the {self.peer} "
                 f"on teleop/{self.pair}/")
        if self.scenario.link != Link() and not self.options.link_emulated:
            impaired = [d for d in ("master_to_slave", "slave_to_master")
                        if getattr(self.scenario.link, d) != getattr(Link(), d)]
            self.log(f"warning: the scenario's [link] asks for impairment ({', '.join(impaired)}), which "
                     "is NOT applied between stations started by hand: only teleop-scenario run applies it, "
                     "with its link emulator", warning=True)
        # The station's input is its first (a station has one control input): the one its ticks use, and
        # the one a locked loop paces itself by.
        source = self.inputs[0] if self.inputs else None
        locked = self.options.phase_lock and self.locks_phase and source is not None
        lock = PhaseLock(ticker.period_ns) if locked else None
        self._phase_locked = locked

        # Locked, a tick starts on zenoh's thread as soon as its input is there (no wake-up of this
        # thread between the two); this thread runs the ticks whose input has not come by the deadline.
        # Whichever runs a tick holds the tick lock.
        tick_lock, taken = threading.Lock(), threading.Event()
        over = False
        promoted: set[int] = set()
        # What a tick on zenoh's thread raised, raised again on this one (zenoh's would only log it).
        failure: BaseException | None = None

        def one_tick(lateness_ns: int) -> bool:
            """Run the current tick; true when the run is over."""
            nonlocal operating_ticks
            # One read of each: zenoh's thread may hand over a newer input meanwhile.
            latest, arrival_ns = (source.latest, source.arrived_ns) if source else (None, None)
            fresh = latest is not None and latest is not self._used
            # A tick the loop owes after a stall, run late, sees its input as late by the stall:
            # counted, it would move the deadlines later at every stall.
            if lock and fresh and arrival_ns is not None and lateness_ns < ticker.period_ns // 2:
                # The arrival on the ticker's clock: the station's own carries its test offset.
                lock.arrived(arrival_ns - self._offset_ns, ticker.deadline_ns)
            decided = self.tick()
            if fresh:
                self._used = latest
                self._note_use(latest, decided)
            self.report_changes(decided)
            if ticker.tick % status_every == 0:
                self._status(ticker, fifo)
            if lock is not None:
                ticker.shift(lock.shift_ns())  # before done(): it judges the tick by the next deadline
            ticker.done()
            if self.protocol.operating:
                operating_ticks += 1
                if limit_ticks and operating_ticks >= limit_ticks:
                    self.finish()
                    return True
                return False
            # The peer's last message ended the run: a station that spent ticks out of running (a
            # watchdog trip) has fewer operating ticks than its peer, and would otherwise hold on.
            return self.protocol.finished

        def on_input() -> None:
            """On zenoh's thread, an input accepted: run the tick it is for, unless a tick runs."""
            nonlocal over, failure
            if over or self.stopping or not tick_lock.acquire(blocking=False):
                return
            try:
                if fifo and threading.get_native_id() not in promoted:
                    # A tick must not wait for the other processes: the thread that runs it, whichever of
                    # zenoh's it is, gets the tick thread's priority (for good: it only ever waits on I/O).
                    promoted.add(threading.get_native_id())
                    problem = enable_sched_fifo(TICK_PRIORITY)
                    if problem:
                        self.log(f"warning: zenoh's receiving thread: SCHED_FIFO {problem}", warning=True)
                # Its tick is the next one to come, within a period: a burst of inputs after a stall
                # must not run the loop ahead of its deadlines.
                if over or ticker.deadline_ns - time.monotonic_ns() > ticker.period_ns:
                    return
                self._ticks_on_arrival += 1
                over = one_tick(ticker.start())
            except BaseException as error:
                failure, over = error, True
            finally:
                tick_lock.release()
            taken.set()

        if lock and source is not None:
            source.on_accept = on_input
        try:
            while not self.stopping and not over:
                if lock is None:
                    over = one_tick(ticker.wait())
                elif ticker.sleep_unless_taken(taken):
                    with tick_lock:
                        # Unless zenoh's thread ran the tick while this one took the lock.
                        if not over and ticker.deadline_ns <= time.monotonic_ns():
                            over = one_tick(ticker.start())
        finally:
            with tick_lock:
                over = True
            ticker.close()
        if failure is not None:
            raise failure
        self._status(ticker, fifo)
        # Give zenoh a moment to send what was just published before the session closes.
        time.sleep(LINGER_S)
        self.stopping = True
        self._estop.close()
        self._close_declarations()
        journal, self.journal = self.journal, None
        if journal is not None:
            journal.close()  # the last write, on this thread: the ticks are over
            if journal.problem:
                self.log(f"warning: {journal.problem}", warning=True)
        p50, p99, worst = ticker.quantiles_us()
        accepted = sum(s.accepted for s in self.inputs)
        rejected = sum(sum(s.rejected.values()) for s in self.inputs)
        print(f"teleop-{self.name}[{self.pair}]: stopped after {ticker.tick} ticks "
              f"({operating_ticks} operating); lateness p50 {p50:.0f} us, p99 {p99:.0f} us, "
              f"max {worst:.0f} us; {ticker.misses} deadline misses; {accepted} messages accepted, "
              f"{rejected} rejected; misses by cause: "
              + ", ".join(f"{cause} {count}" for cause, count in ticker.miss_causes.items())
              + f"; {ticker.collections.count} garbage collections, the longest "
                f"{ticker.collections.longest_ns / 1e3:.0f} us"
              + (f"; the phase lock moved the deadlines by {lock.shifted_ns / 1e3:+.0f} us, and "
                 f"{self._ticks_on_arrival} ticks started as their input arrived" if lock else ""),
              file=sys.stderr, flush=True)
        return EXIT_OK


def main_for(station_class: type[Station], name: str, description: str, argv: list[str] | None) -> int:
    """Parse the command line, open the session, run a station, and map failures to exit codes.

    Parameters
    ----------
    station_class : type
        The station to run.
    name : str
        The command's name.
    description : str
        Its description.
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 after a clean stop, 2 for bad input or a session that cannot be opened.
    """
    args = station_parser(name, description).parse_args(argv)
    zenoh.try_init_log_from_env()  # RUST_LOG=... then shows zenoh's own view (refused links, ...)
    try:
        scenario = load_scenario(args.config, args.set)
    except ConfigError as error:
        return bad_input(name, str(error))
    # Spinning longer than a tick would spin through the whole period, a full core for nothing; the
    # tick is known only now, from the scenario.
    tick_us = 1e6 / scenario.timing.rate_hz
    if args.spin_us is not None and not 0.0 <= args.spin_us <= tick_us:
        return bad_input(name, f"--spin-us {args.spin_us:g}: must be from 0 to one tick, {tick_us:g} us at "
                               f"the scenario's {scenario.timing.rate_hz:g} Hz")
    options = zenoh_options(args)
    try:
        config = zenoh_config(options)  # last: its check of the connect endpoints may ask the resolver
    except ZenohConfigError as error:
        return bad_input(name, str(error))
    dump_threads_on_sigusr2()
    try:
        session = open_session(config, options.config_file)
    except ConnectionError as error:
        return bad_input(name, f"cannot open the zenoh session: {error}")
    with session:
        station_options = StationOptions.from_args(args, scenario.timing.rate_hz)
        try:
            station = station_class(station_options, scenario, session)
        except OSError as error:  # the journal is the only file a station opens
            return bad_input(name, f"--journal-dir {args.journal_dir}: cannot create the journal: "
                                   f"{error.strerror or error}")
        return station.run()
