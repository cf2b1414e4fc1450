"""The offline runtime: both stations' tick protocols and the link model in one process, in virtual time.

Deterministic: the same scenario gives the same messages, bit for bit. The stations are the same tick
protocols the real-time stations run (:mod:`master_station.protocol`, :mod:`slave_station.protocol`), here
without their watchdogs. At every tick boundary t_k:

1. the slave publishes its feedback (held estimate, force to display) and its ground truth;
2. the slave-to-master link hands the master what has arrived by t_k; the master picks the newest
   feedback by sequence number (held between arrivals; zero before the first) as the force it applies
   over the tick, and publishes its state with that force;
3. the master-to-slave link hands the slave what has arrived by t_k; the slave tracks the newest sample
   (the master's initial rest state before the first one arrives);
4. both advance one tick.

With zero delay the slave thus tracks the master's sample of the same instant, and the master displays
the feedback of the same instant. Every message goes to the sinks (the in-memory trace, and a recorder),
with the link's decision about it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from common.config import Scenario
from common.messages import (
    LINK_MASTER_TO_SLAVE,
    LINK_SLAVE_TO_MASTER,
    MASTER_STATE,
    SLAVE_FEEDBACK,
    SLAVE_TRUTH,
    Message,
    envelope,
    key,
)
from master_station.protocol import MasterProtocol
from scenarios.link.model import LinkModel, link_from_config
from scenarios.recording.sink import MessageSink
from scenarios.report.trace import Trace, TraceBuilder
from slave_station.protocol import SlaveProtocol

#: How often (in ticks) the progress callback is called.
PROGRESS_EVERY_TICKS = 1000


@dataclass(frozen=True)
class OfflineRun:
    """The outcome of an offline run."""

    trace: Trace
    interrupted: bool


class _VirtualStamp:
    """Stamps every message of tick k with sequence number k and the virtual time t_k, epoch 0."""

    def __init__(self) -> None:
        self.envelope = envelope(0, 0, 0)

    def at(self, tick: int, now_ns: int) -> None:
        self.envelope = envelope(tick, now_ns, now_ns)

    def __call__(self, stream: str) -> dict[str, Any]:
        return self.envelope


class _Receiver:
    """One station's end of a link: the newest message delivered, by sequence number, and when it came."""

    def __init__(self, link: LinkModel) -> None:
        self.link = link
        self.latest: Message | None = None
        self.arrived_ns: int | None = None

    def receive(self, now_ns: int) -> None:
        for arrived in self.link.deliver(now_ns):
            if self.latest is None or arrived.seq > self.latest.seq:
                self.latest, self.arrived_ns = arrived, now_ns

    def silent_ns(self, now_ns: int) -> int | None:
        return None if self.arrived_ns is None else now_ns - self.arrived_ns


def run_offline(
    scenario: Scenario,
    sinks: Sequence[MessageSink] = (),
    pair: str = "offline",
    progress: Callable[[float], None] | None = None,
) -> OfflineRun:
    """Run a scenario in virtual time.

    The run stops early at the first tick boundary where a state is not finite or a position leaves
    ``limits.position_bound_m``, and on KeyboardInterrupt; what ran until then is kept.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    sinks : sequence of MessageSink
        Where to send every message besides the in-memory trace (a recorder).
    pair : str
        The pair id in the message keys.
    progress : callable, optional
        Called with the fraction of the run done, every :data:`PROGRESS_EVERY_TICKS` ticks.

    Returns
    -------
    OfflineRun
        The trace and whether the run was interrupted.
    """
    stamp = _VirtualStamp()
    master = MasterProtocol(scenario, stamp, watchdog=False)
    slave = SlaveProtocol(scenario, stamp, watchdog=False)
    at_slave = _Receiver(link_from_config("master_to_slave", scenario.link.master_to_slave, scenario.seed))
    at_master = _Receiver(link_from_config("slave_to_master", scenario.link.slave_to_master, scenario.seed))
    builder = TraceBuilder()
    outputs: list[MessageSink] = [builder, *sinks]
    keys = {name: key(pair, name) for name in
            (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, LINK_MASTER_TO_SLAVE, LINK_SLAVE_TO_MASTER)}

    def publish(name: str, message: Message, now_ns: int) -> None:
        for sink in outputs:
            sink.write(keys[name], message, now_ns)

    def send(name: str, message: Message, receiver: _Receiver, decisions: str, now_ns: int) -> None:
        publish(name, message, now_ns)
        for decision in receiver.link.send(message, now_ns):
            publish(decisions, decision, now_ns)

    ticks = scenario.ticks
    bound = scenario.limits.position_bound_m
    interrupted = False
    try:
        for tick in range(ticks + 1):
            now_ns = round(tick * 1e9 / scenario.timing.rate_hz)
            stamp.at(tick, now_ns)
            feedback, truth = slave.publish()
            send(SLAVE_FEEDBACK, feedback, at_master, LINK_SLAVE_TO_MASTER, now_ns)
            publish(SLAVE_TRUTH, truth, now_ns)
            at_master.receive(now_ns)
            state = master.publish(now_ns, at_master.latest, at_master.silent_ns(now_ns))  # type: ignore[arg-type]
            send(MASTER_STATE, state, at_slave, LINK_MASTER_TO_SLAVE, now_ns)
            at_slave.receive(now_ns)
            if not (abs(state.position_m) < bound and abs(truth.slave_position_m) < bound and math.isfinite(
                    state.velocity_m_per_s + truth.slave_velocity_m_per_s + feedback.held_estimate_N
                    + state.feedback_force_N)):
                break
            if tick == ticks:
                break
            master.advance()
            slave.advance(at_slave.latest, at_slave.silent_ns(now_ns))  # type: ignore[arg-type]
            if progress is not None and tick % PROGRESS_EVERY_TICKS == 0:
                progress(tick / ticks)
    except KeyboardInterrupt:
        interrupted = True
    return OfflineRun(trace=builder.trace(), interrupted=interrupted)
