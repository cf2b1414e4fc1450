"""The offline runtime: both station cores and the link model in one process, in virtual time.

Deterministic: the same scenario gives the same messages, bit for bit. At every tick boundary t_k:

1. the slave publishes its feedback (held estimate, force to display) and its ground truth;
2. the slave-to-master link hands the master what has arrived by t_k; the master picks the newest
   feedback by sequence number (held between arrivals; zero before the first) as the force it applies
   over the tick, and publishes its state with that force;
3. the master-to-slave link hands the slave what has arrived by t_k; the slave tracks the newest sample
   (the master's initial rest state before the first one arrives);
4. both cores advance one tick.

With zero delay the slave thus tracks the master's sample of the same instant, and the master displays
the feedback of the same instant. Every message goes to the sinks (the in-memory trace, and a recorder),
with the link's decision about it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from common.config import Scenario
from common.messages import (
    LINK_MASTER_TO_SLAVE,
    LINK_SLAVE_TO_MASTER,
    MASTER_STATE,
    SLAVE_FEEDBACK,
    SLAVE_TRUTH,
    MasterState,
    SlaveFeedback,
    SlaveTruth,
    key,
)
from master_station.core import MasterCore
from scenarios.link.model import link_from_config
from scenarios.recording.sink import MessageSink
from scenarios.report.trace import Trace, TraceBuilder
from slave_station.core import SlaveCore

#: How often (in ticks) the progress callback is called.
PROGRESS_EVERY_TICKS = 1000


@dataclass(frozen=True)
class OfflineRun:
    """The outcome of an offline run."""

    trace: Trace
    interrupted: bool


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
    master, slave = MasterCore(scenario), SlaveCore(scenario)
    to_slave = link_from_config("master_to_slave", scenario.link.master_to_slave, scenario.seed)
    to_master = link_from_config("slave_to_master", scenario.link.slave_to_master, scenario.seed)
    builder = TraceBuilder()
    outputs: list[MessageSink] = [builder, *sinks]
    keys = {name: key(pair, name) for name in
            (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, LINK_MASTER_TO_SLAVE, LINK_SLAVE_TO_MASTER)}

    def publish(name: str, message: MasterState | SlaveFeedback | SlaveTruth, now_ns: int) -> None:
        for sink in outputs:
            sink.write(keys[name], message, now_ns)

    ticks = scenario.ticks
    bound = scenario.limits.position_bound_m
    latest_feedback: SlaveFeedback | None = None
    latest_master: MasterState | None = None
    interrupted = False
    try:
        for tick in range(ticks + 1):
            now_ns = round(tick * 1e9 / scenario.timing.rate_hz)
            x_s, v_s = slave.state
            held = slave.held_estimate_N
            feedback = SlaveFeedback(
                seq=tick, mono_ns=now_ns, wall_ns=now_ns, held_estimate_N=held,
                display_force_N=slave.display_force_N, phase=slave.phase, cycle=slave.cycle,
                slave_position_m=x_s,
                master_seq=latest_master.seq if latest_master else -1,
                master_mono_ns=latest_master.mono_ns if latest_master else -1,
            )
            publish(SLAVE_FEEDBACK, feedback, now_ns)
            publish(SLAVE_TRUTH, SlaveTruth(
                seq=tick, mono_ns=now_ns, wall_ns=now_ns, environment_force_N=slave.environment_force_N,
                slave_position_m=x_s, slave_velocity_m_per_s=v_s,
                instantaneous_estimate_N=slave.instantaneous_estimate_N, held_estimate_N=held,
                phase=slave.phase,
            ), now_ns)
            for decision in to_master.send(feedback, now_ns):
                publish(LINK_SLAVE_TO_MASTER, decision, now_ns)
            for arrived in to_master.deliver(now_ns):
                if latest_feedback is None or arrived.seq > latest_feedback.seq:
                    latest_feedback = arrived  # type: ignore[assignment]
            applied = latest_feedback.display_force_N if latest_feedback else 0.0
            x_m, v_m, _ = master.state
            state = MasterState(
                seq=tick, mono_ns=now_ns, wall_ns=now_ns, position_m=x_m, velocity_m_per_s=v_m,
                operator_force_N=master.operator_force_N, feedback_force_N=applied,
                reference_m=master.reference_m, tick=master.tick,
            )
            publish(MASTER_STATE, state, now_ns)
            for decision in to_slave.send(state, now_ns):
                publish(LINK_MASTER_TO_SLAVE, decision, now_ns)
            for arrived in to_slave.deliver(now_ns):
                if latest_master is None or arrived.seq > latest_master.seq:
                    latest_master = arrived  # type: ignore[assignment]
            if not (abs(x_m) < bound and abs(x_s) < bound and math.isfinite(v_m + v_s + held + applied)):
                break
            if tick == ticks:
                break
            master.step(applied)
            if latest_master is None:
                slave.step(0.0, 0.0)
            else:
                slave.step(latest_master.position_m, latest_master.velocity_m_per_s)
            if progress is not None and tick % PROGRESS_EVERY_TICKS == 0:
                progress(tick / ticks)
    except KeyboardInterrupt:
        interrupted = True
    return OfflineRun(trace=builder.trace(), interrupted=interrupted)
