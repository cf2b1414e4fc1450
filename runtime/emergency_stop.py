"""A station's end of the emergency stop: the latch, the acknowledgements, and the relay to the peer.

``teleop-estop`` sends its command as a query on ``teleop/<pair>/estop`` (:mod:`runtime.estop`). A
station that receives it sets its latch at once (on zenoh's thread: decoding and a flag, nothing that
blocks), and a worker thread of its own then waits until the station's tick has acted on it, answers with
an :class:`common.messages.EmergencyStopAck` (its role, epoch and state), publishes that answer on
``<station>/estop`` for the recording, and passes the command on to its peer's relay queryable
(``<peer>/estop/relay``), forwarding the peer's acknowledgement as a second reply. A command that reaches
one station (an e-stop connected to the slave only, which peers do not route for) thus reaches both, and
the e-stop learns from the replies who holds it. A relayed command is answered but not relayed again.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable

import zenoh

from common.messages import (
    EMERGENCY_STOP,
    EmergencyStop,
    EmergencyStopAck,
    estop_ack_key,
    estop_relay_key,
    key,
    wire_encoding,
)
from common.safety import ESTOP
from common.wire import WireDecoder, encode

#: Longest wait for the station's tick to act on a command before it is answered anyway.
ACK_WAIT_S = 0.2
#: Longest wait for the peer's acknowledgement of a relayed command.
RELAY_TIMEOUT_S = 0.5
#: How often the worker looks at the station's state while it waits.
POLL_S = 0.001
#: What the command queries and their answers declare they hold.
COMMAND_ENCODING = zenoh.Encoding(wire_encoding(EmergencyStop))
ACK_ENCODING = zenoh.Encoding(wire_encoding(EmergencyStopAck))


class EmergencyStopResponder:
    """Takes emergency-stop commands for one station (see the module docstring).

    Parameters
    ----------
    session : zenoh.Session
        The station's session.
    pair, station, peer : str
        The pair, this station's role and its peer's.
    state : callable
        The station's safety state now.
    envelope : callable
        Stamps the acknowledgement (:meth:`runtime.station.Station.stamp`).
    publish : callable
        ``publish(name, message)``: sends the acknowledgement on a stream for the recording.
    log : callable
        ``log(text)``: the station's log.
    """

    def __init__(
        self, session: zenoh.Session, pair: str, station: str, peer: str, state: Callable[[], str],
        envelope: Callable[[str], dict[str, int]], publish: Callable[[str, EmergencyStopAck], None],
        log: Callable[[str], None],
    ) -> None:
        self.engaged = False
        #: Commands that could not be decoded, by reason.
        self.rejected: Counter[str] = Counter()
        self._session, self._pair, self._station, self._peer = session, pair, station, peer
        self._state, self._envelope, self._publish, self._log = state, envelope, publish, log
        self._decoder = WireDecoder(EmergencyStop)
        self._work: queue.Queue[tuple[zenoh.Query, EmergencyStop, str, bool]] = queue.Queue()
        self._stopping = threading.Event()
        self._queryables = [
            session.declare_queryable(key(pair, name), lambda query, name=name, relayed=relayed:
                                      self._take(query, key(pair, name), relayed))
            for name, relayed in ((EMERGENCY_STOP, False), (estop_relay_key(station), True))
        ]
        self._worker = threading.Thread(target=self._answer_all, name=f"estop-{station}", daemon=True)
        self._worker.start()

    def _take(self, query: zenoh.Query, reply_key: str, relayed: bool) -> None:
        """On zenoh's thread: decode the command and set the latch; the worker answers."""
        payload = query.payload
        command = self._decoder.decode(payload.to_bytes() if payload is not None else b"")
        if isinstance(command, str):
            self.rejected[command] += 1
            query.drop()
            return
        if command.engaged != self.engaged:
            self.engaged = command.engaged
            self._log(f"emergency stop {'ENGAGED' if command.engaged else 're-armed'}"
                      + (f": {command.reason}" if command.reason else ""))
        self._work.put((query, command, reply_key, relayed))

    def _answer_all(self) -> None:
        while not self._stopping.is_set():
            try:
                query, command, reply_key, relayed = self._work.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                with query:
                    self._answer(query, command, reply_key, relayed)
            except zenoh.ZError:
                pass  # the session closes while a command is answered: nobody is left to hear the answer
            except Exception as error:  # the latch holds whatever happened; the next command is answered too
                self._log(f"could not answer an emergency-stop command: {error!r}")

    def _answer(self, query: zenoh.Query, command: EmergencyStop, reply_key: str, relayed: bool) -> None:
        deadline = time.monotonic() + ACK_WAIT_S
        while (self._state() == ESTOP) != command.engaged and time.monotonic() < deadline:
            time.sleep(POLL_S)
        ack_stream = estop_ack_key(self._station)
        ack = EmergencyStopAck(**self._envelope(ack_stream), station=self._station, state=self._state(),
                               engaged=self.engaged, command_epoch=command.epoch, command_seq=command.seq)
        query.reply(reply_key, encode(ack), encoding=ACK_ENCODING)
        self._publish(ack_stream, ack)
        if relayed:
            return
        replies = self._session.get(key(self._pair, estop_relay_key(self._peer)), payload=encode(command),
                                    encoding=COMMAND_ENCODING, consolidation=zenoh.ConsolidationMode.NONE,
                                    timeout=RELAY_TIMEOUT_S)
        for reply in replies:
            if reply.ok is not None:
                query.reply(reply_key, reply.ok.payload.to_bytes(), encoding=ACK_ENCODING)

    def close(self) -> None:
        """Stop answering (before the session closes)."""
        self._stopping.set()
        for queryable in self._queryables:
            with contextlib.suppress(zenoh.ZError):
                queryable.undeclare()
        self._worker.join(timeout=1.0)
