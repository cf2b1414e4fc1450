"""The offline runtime: both stations' tick protocols and the link model in one process, in virtual time.

Deterministic: the same scenario gives the same messages, bit for bit. The stations are the same tick
protocols the real-time stations run (:mod:`master_station.protocol`, :mod:`slave_station.protocol`),
with the same safety logic (watchdog, safe hold, fade) and the same judgement of their inputs
(:class:`runtime.latest_input.LatestInput`), on virtual time; they meet at t = 0, so both start
``running``, and each publishes its Status ten times a second and at every change of state, as a
real-time station does. At every tick boundary t_k:

1. the slave publishes its feedback (held estimate, force to display) and its ground truth;
2. the slave-to-master link hands the master what has arrived by t_k; the master takes the newest valid
   feedback (held between arrivals; zero before the first) as the force it applies over the tick, and
   publishes its state with that force;
3. the master-to-slave link hands the slave what has arrived by t_k; the slave tracks the newest sample
   (the master's initial rest state before the first one arrives), or holds its position when the
   stream has been silent for the watchdog;
4. both advance one tick.

With zero delay the slave thus tracks the master's sample of the same instant, and the master displays
the feedback of the same instant. Every message goes to the sinks (the in-memory trace, and a recorder),
with the link's decision about it.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from common.config import Scenario
from common.messages import (
    LINK_MASTER_TO_SLAVE,
    LINK_SLAVE_TO_MASTER,
    MASTER_STATE,
    MASTER_STATUS,
    NO_EPOCH,
    SLAVE_FEEDBACK,
    SLAVE_STATUS,
    SLAVE_TRUTH,
    ZERO_TIME,
    Message,
    Status,
    envelope,
    key,
)
from common.safety import RUNNING, SafetyState
from master_station.protocol import MasterProtocol
from runtime.clock_sync import ClockSync
from runtime.latest_input import LatestInput, input_figures, input_for
from runtime.station import STATUS_RATE_HZ, TRANSITIONS_KEPT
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
    """Stamps the messages of tick k with the virtual time t_k, no epoch, and each stream's next number."""

    def __init__(self) -> None:
        self.now_ns = 0
        self._seq: dict[str, int] = {}

    def __call__(self, stream: str) -> dict[str, Any]:
        seq = self._seq.get(stream, 0)
        self._seq[stream] = seq + 1
        return envelope(seq, self.now_ns, self.now_ns)


class _Station:
    """One station's end of the link: its input, judged as a real-time station judges it, and its Status."""

    def __init__(self, name: str, scenario: Scenario, link: LinkModel, safety: SafetyState) -> None:
        self.name, self.link, self.safety = name, link, safety
        clock = ClockSync()
        clock.add_exchange(0, 0, 0, 0)  # virtual time: both stations read one clock
        self.input: LatestInput[Any] = input_for(scenario, clock)
        self.transitions: deque[str] = deque(maxlen=TRANSITIONS_KEPT)

    def receive(self, now_ns: int) -> None:
        for arrived in self.link.deliver(now_ns):
            self.input.offer(arrived, now_ns)

    def changed(self, now_ns: int) -> bool:
        """Take the protocol's state changes into the transitions Status lists; whether there were any."""
        changes = self.safety.take_changes()
        self.transitions.extend(change.entry(now_ns) for change in changes)
        return bool(changes)

    def status(self, stamp: _VirtualStamp, tick: int) -> Status:
        inputs = input_figures([self.input], {})
        return Status(**stamp(f"{self.name}/status"), station=self.name, state=self.safety.state,
                      sched_fifo=False, ticks=tick, deadline_misses=0, lateness_p50_us=0.0,
                      lateness_p99_us=0.0, lateness_max_us=0.0, lateness_histogram=[],
                      accepted=inputs.accepted, rejected=inputs.rejected,
                      latency_p50_ms=inputs.latency_p50_ms, latency_p99_ms=inputs.latency_p99_ms,
                      clock_offset=ZERO_TIME, round_trip=ZERO_TIME, peer_epoch=NO_EPOCH,
                      transitions=list(self.transitions))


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
    master = MasterProtocol(scenario, stamp, start=RUNNING)
    slave = SlaveProtocol(scenario, stamp, start=RUNNING)
    at_master = _Station("master", scenario,
                         link_from_config("slave_to_master", scenario.link.slave_to_master, scenario.seed),
                         master.safety)
    at_slave = _Station("slave", scenario,
                        link_from_config("master_to_slave", scenario.link.master_to_slave, scenario.seed),
                        slave.safety)
    builder = TraceBuilder()
    outputs: list[MessageSink] = [builder, *sinks]
    keys = {name: key(pair, name) for name in (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, MASTER_STATUS,
                                               SLAVE_STATUS, LINK_MASTER_TO_SLAVE, LINK_SLAVE_TO_MASTER)}

    def publish(name: str, message: Message, now_ns: int) -> None:
        for sink in outputs:
            sink.write(keys[name], message, now_ns)

    def send(name: str, message: Message, receiver: _Station, decisions: str, now_ns: int) -> None:
        publish(name, message, now_ns)
        for decision in receiver.link.send(message, now_ns):
            publish(decisions, decision, now_ns)

    def report(tick: int, now_ns: int, every: bool) -> None:
        for station, name in ((at_master, MASTER_STATUS), (at_slave, SLAVE_STATUS)):
            if station.changed(now_ns) or every:
                publish(name, station.status(stamp, tick), now_ns)

    ticks = scenario.ticks
    status_every = max(1, round(scenario.timing.rate_hz / STATUS_RATE_HZ))
    bound = scenario.limits.position_bound_m
    interrupted = False
    tick, now_ns = 0, 0
    try:
        for tick in range(ticks + 1):
            now_ns = round(tick * 1e9 / scenario.timing.rate_hz)
            stamp.now_ns = now_ns
            feedback, truth = slave.publish()
            send(SLAVE_FEEDBACK, feedback, at_master, LINK_SLAVE_TO_MASTER, now_ns)
            publish(SLAVE_TRUTH, truth, now_ns)
            at_master.receive(now_ns)
            received = at_master.input
            state = master.publish(now_ns, received.latest, received.silent_for_ns(now_ns))
            send(MASTER_STATE, state, at_slave, LINK_MASTER_TO_SLAVE, now_ns)
            at_slave.receive(now_ns)
            if not (abs(state.position_m) < bound and abs(truth.slave_position_m) < bound and math.isfinite(
                    state.velocity_m_per_s + truth.slave_velocity_m_per_s + feedback.held_estimate_N
                    + state.feedback_force_N)):
                break
            if tick == ticks:
                break
            master.advance()
            slave.advance(at_slave.input.latest, at_slave.input.silent_for_ns(now_ns))
            report(tick, now_ns, tick % status_every == 0)
            if progress is not None and tick % PROGRESS_EVERY_TICKS == 0:
                progress(tick / ticks)
    except KeyboardInterrupt:
        interrupted = True
    report(tick, now_ns, True)
    return OfflineRun(trace=builder.trace(), interrupted=interrupted)
