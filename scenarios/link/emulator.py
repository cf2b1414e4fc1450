"""The link emulator: a process between the two stations that delays, drops, duplicates and reorders.

It holds two zenoh sessions, one the master connects to and one the slave connects to. The stations are
not connected to each other, and zenoh peers do not route for one another, so everything between them
passes through here: what the master publishes arrives on the master-side session and is republished,
with its impairment (:mod:`scenarios.link.impairment`, the same seeded code as the offline runtime), on
the slave-side session, and back. Neither station knows the emulator is there: the keys are the same.

Each forwarded stream has its own model, seeded from the scenario seed, so the control streams
(``master/state``, ``slave/feedback``) meet exactly the decisions the offline runtime would make for the
same send times. Times count from the first master state the emulator sees (the master publishes from
its start), which is where the scenario's outage windows and schedule are anchored. Every decision is
published on ``link/<direction>`` (control streams) or
``link/<direction>/<stream>`` (status and clock pings) on a third session, for the recorder. A payload
that does not decode is forwarded unchanged (the emulator is a network, not a firewall) with sequence -1.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass

import msgspec
import zenoh

from common.config import Scenario
from common.messages import (
    LINK_STREAMS,
    MASTER_STATE,
    STREAM_TYPES,
    LinkDecision,
    Message,
    Time,
    decision_stream,
    key,
)
from common.scenario_file import ConfigError, load_scenario
from common.wire import WireDecoder, encode
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_OK
from runtime.pair import PAIR_HELP, pair_id
from runtime.signals import stop_on_signals
from runtime.transport import StreamClass, declare_publisher, open_session, peer_config
from scenarios.link.model import LinkModel, link_from_config

#: The QoS class each carried stream is forwarded with, by its place in its direction's
#: :data:`common.messages.LINK_STREAMS`: the control stream, the status, the clock ping and pong.
_QOS_BY_PLACE = (StreamClass.CONTROL, StreamClass.BULK, StreamClass.CLOCK, StreamClass.CLOCK)

#: Seeds of the non-control streams are offset so that they never share a random stream.
_STREAM_SEED_STRIDE = 1_000_003
#: How long the emulator waits for the recorder to subscribe to its decisions before it is ready.
MATCH_TIMEOUT_S = 10.0


@dataclass(frozen=True, slots=True)
class Carried:
    """A payload in flight; the link models only look at ``seq``."""

    seq: int
    payload: bytes


class _Origin:
    """The emulator's time origin: the first master state it sees."""

    def __init__(self) -> None:
        self.ns: int | None = None

    def since(self, now_ns: int) -> int:
        return 0 if self.ns is None else max(0, now_ns - self.ns)


class _Stream:
    """One stream of one direction: decode, decide, hold, republish."""

    def __init__(self, name: str, kind: type[Message], model: LinkModel, out: zenoh.Publisher,
                 decisions: zenoh.Publisher | None, origin: _Origin) -> None:
        self.name = name
        self._decoder = WireDecoder(kind)
        self._model = model
        self._out = out
        self._decisions = decisions
        self._origin = origin
        self._lock = threading.Lock()
        self.forwarded = 0

    def arrive(self, payload: bytes, now_ns: int) -> None:
        decoded = self._decoder.decode(payload)
        seq = -1 if isinstance(decoded, str) else decoded.seq
        if self.name == MASTER_STATE and self._origin.ns is None:
            self._origin.ns = now_ns
        with self._lock:
            sent_ns = self._origin.since(now_ns)
            decisions = self._model.send(Carried(seq, payload), sent_ns)  # type: ignore[arg-type]
        if self._decisions is not None:
            for decision in decisions:
                self._decisions.put(encode(self._absolute(decision)))
        self.release(now_ns)

    def _absolute(self, decision: LinkDecision) -> LinkDecision:
        """The decision with its times on the monotonic clock the stations stamp their messages with."""
        origin = self._origin.ns or 0
        sent = Time.from_ns(decision.sent_ns + origin)
        delivered = decision.delivered if decision.dropped else Time.from_ns(decision.delivered_ns + origin)
        return msgspec.structs.replace(decision, mono=sent, wall=Time.from_ns(time.time_ns()), sent=sent,
                                       delivered=delivered)

    def release(self, now_ns: int) -> None:
        """Publish what is due by ``now_ns``, in the link model's order.

        Called from zenoh's callback thread (on each arrival) and from the main loop (when something
        held is due). The messages are published under the lock they are taken under: published after
        it, a thread could take message k, lose the CPU, and publish it after the other thread had
        published k + 1, reordering a link that the model keeps in order (the receiving station counts
        that as ``out_of_order``).
        """
        with self._lock:
            for carried in self._model.deliver(self._origin.since(now_ns)):
                self._out.put(carried.payload)  # type: ignore[attr-defined]
                self.forwarded += 1

    def next_due_ns(self) -> int | None:
        with self._lock:
            due = self._model.next_due_ns()
        if due is None or self._origin.ns is None:
            return due
        return due + self._origin.ns


def _session(endpoint: str, listen: bool) -> zenoh.Session:
    return open_session(peer_config(listen=[endpoint]) if listen else peer_config(connect=[endpoint]))


def run(scenario: Scenario, pair: str, master_side: str, slave_side: str, record: str | None,
        stop: threading.Event) -> dict[str, int]:
    """Forward between the two sides until ``stop`` is set.

    Parameters
    ----------
    scenario : Scenario
        Its ``[link]`` tables and ``seed`` define the impairment.
    pair : str
        The pair id.
    master_side, slave_side : str
        Endpoints to listen on for the master and for the slave.
    record : str or None
        Endpoint of the recorder to connect to for the decisions.
    stop : threading.Event
        Set to finish.

    Returns
    -------
    dict
        Messages forwarded per stream.
    """
    log = _session(record, listen=False) if record else None
    try:
        return _forward(scenario, pair, master_side, slave_side, log, stop)
    finally:
        if log is not None:
            log.close()


def _await_recorder(publishers: list[zenoh.Publisher], stop: threading.Event) -> None:
    """Wait until the recorder has subscribed to every stream of decisions, for :data:`MATCH_TIMEOUT_S`.

    A decision published before the recorder's subscription has reached this session is lost, and the
    fault suite places a link fault from the first decision recorded: the emulator is ready only once
    the recorder would receive its first one. After the timeout it warns and goes on.
    """
    deadline = time.monotonic() + MATCH_TIMEOUT_S
    while not all(publisher.matching_status.matching for publisher in publishers):
        if stop.is_set():
            return
        if time.monotonic() > deadline:
            print(f"teleop-link-emulator: warning: no recorder subscribed to the decisions within "
                  f"{MATCH_TIMEOUT_S:g} s; going on without waiting", file=sys.stderr, flush=True)
            return
        time.sleep(0.01)


def _forward(scenario: Scenario, pair: str, master_side: str, slave_side: str, log: zenoh.Session | None,
             stop: threading.Event) -> dict[str, int]:
    with _session(master_side, listen=True) as to_master, _session(slave_side, listen=True) as to_slave:
        sides = {"master_to_slave": (to_master, to_slave), "slave_to_master": (to_slave, to_master)}
        origin = _Origin()
        streams: list[_Stream] = []
        wake = threading.Event()
        subscribers = []
        recorded: list[zenoh.Publisher] = []  # the decisions' publishers, to the recorder
        for direction, names in LINK_STREAMS.items():
            source, sink = sides[direction]
            settings = getattr(scenario.link, direction)
            for index, (name, stream_class) in enumerate(zip(names, _QOS_BY_PLACE, strict=True)):
                kind = STREAM_TYPES[name]
                model = link_from_config(direction, settings, scenario.seed + index * _STREAM_SEED_STRIDE)
                decisions = (None if log is None else declare_publisher(
                    log, key(pair, decision_stream(direction, name)), StreamClass.BULK, LinkDecision))
                if decisions is not None:
                    recorded.append(decisions)
                out = declare_publisher(sink, key(pair, name), stream_class, kind)
                stream = _Stream(name, kind, model, out, decisions, origin)
                streams.append(stream)

                def on_sample(sample: zenoh.Sample, stream: _Stream = stream) -> None:
                    if not stop.is_set():
                        stream.arrive(sample.payload.to_bytes(), time.monotonic_ns())
                        wake.set()

                subscribers.append(source.declare_subscriber(
                    key(pair, name), zenoh.handlers.Callback(on_sample, indirect=False)))
        _await_recorder(recorded, stop)
        print("ready", flush=True)
        while not stop.is_set():
            now = time.monotonic_ns()
            for stream in streams:
                stream.release(now)
            dues = [d for d in (s.next_due_ns() for s in streams) if d is not None]
            timeout_s = 0.05 if not dues else max(0.0, (min(dues) - time.monotonic_ns()) / 1e9)
            wake.wait(timeout_s)
            wake.clear()
        return {s.name: s.forwarded for s in streams}


def main(argv: list[str] | None = None) -> int:
    """Entry point of the link emulator (``python -m scenarios.link.emulator``).

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 after a clean stop, 2 for bad input or a session that cannot be opened.
    """
    parser = argparse.ArgumentParser(prog="teleop-link-emulator", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, metavar="FILE", help="the scenario: [link] and seed")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], help="override a key")
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    parser.add_argument("--master-side", required=True, metavar="ENDPOINT",
                        help="endpoint to listen on for the master, e.g. tcp/127.0.0.1:7450")
    parser.add_argument("--slave-side", required=True, metavar="ENDPOINT",
                        help="endpoint to listen on for the slave")
    parser.add_argument("--record", metavar="ENDPOINT", help="the recorder's endpoint, for the decisions")
    args = parser.parse_args(argv)
    try:
        scenario = load_scenario(args.config, args.set)
    except ConfigError as error:
        return bad_input("teleop-link-emulator", str(error))
    stop = stop_on_signals()
    try:
        forwarded = run(scenario, args.pair, args.master_side, args.slave_side, args.record, stop)
    except ConnectionError as error:
        return bad_input("teleop-link-emulator", f"cannot open a zenoh session: {error}")
    print("teleop-link-emulator: forwarded " + ", ".join(f"{n} {k}" for k, n in forwarded.items()),
          file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
