"""A batched run's message stream, as the single-run engine publishes it, for its recording.

:func:`messages` rebuilds, from a :class:`scenarios.batch.engine.BatchRun`'s arrays, every message
:func:`scenarios.offline.run_offline` sends to its sinks, in its order and with its log times: per tick,
the slave's feedback and the link's decisions about it, the slave's truth, the master's state and the
decisions about it, and the stations' Status messages (at every change of state and ten times a second,
with their input counts, latencies and transitions). :func:`write_recording` hands them to the MCAP
sink in batches, so that a recording costs the building of its messages and no per-message dispatch.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator

import numpy as np

from common.controller import control_law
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
    LinkDecision,
    MasterState,
    Message,
    Rejections,
    SlaveFeedback,
    SlaveTruth,
    Status,
    Time,
    envelope,
    key,
)
from common.safety import RUNNING, SAFE
from common.wire import REJECTIONS
from runtime.latest_input import LATENCY_WINDOW
from runtime.station import STATUS_RATE_HZ, TRANSITIONS_KEPT
from runtime.ticker import quantiles
from scenarios.batch.engine import STATES, BatchRun, state_changes
from scenarios.batch.schedule import JUDGEMENTS, REASONS, LinkSchedule, StreamJudgement

#: Messages handed to the sink at a time.
WRITE_BATCH = 8192
#: Which stream each station takes its input from.
_INPUTS = {"master": "slave_to_master", "slave": "master_to_slave"}


def _decisions(direction: str, schedule: LinkSchedule, now_ns: np.ndarray) -> list[list[LinkDecision]]:
    """The decisions about each message, by message."""
    per: list[list[LinkDecision]] = [[] for _ in range(now_ns.size)]
    for seq, (m, copy, dropped, reason, due) in enumerate(zip(
            schedule.message.tolist(), schedule.duplicate.tolist(), schedule.dropped.tolist(),
            schedule.reason.tolist(), schedule.due_ns.tolist(), strict=True)):
        sent = Time.from_ns(int(now_ns[m]))
        per[m].append(LinkDecision(seq=seq, mono=sent, wall=sent, direction=direction, message_seq=m,
                                   sent=sent, delivered=Time.from_ns(due), dropped=dropped,
                                   reason=REASONS[reason], duplicate=copy))
    return per


class _StatusBuilder:
    """One station's Status messages: its input counts, latency windows and transitions over time."""

    def __init__(self, station: str, judgement: StreamJudgement, schedule: LinkSchedule) -> None:
        self.station = station
        handed = np.flatnonzero(judgement.boundary >= 0)
        # Delivery order: by due time, then decision order (the boundary follows the due time).
        handed = handed[np.argsort(schedule.due_ns[handed], kind="stable")]
        self._boundary = judgement.boundary[handed]
        self._judged = judgement.judged[handed]
        self._age = judgement.age_ns[handed]
        self._at = 0  # copies counted so far
        self._window: list[int] = []
        self.accepted = 0
        self.rejected = dict.fromkeys(REJECTIONS, 0)
        self.transitions: deque[str] = deque(maxlen=TRANSITIONS_KEPT)
        self.seq = 0

    def status(self, tick: int, now_ns: int, state: str) -> Status:
        """The Status at tick ``tick`` (its inputs judged by then)."""
        while self._at < self._boundary.size and self._boundary[self._at] <= tick:
            verdict = int(self._judged[self._at])
            if verdict == 0:
                self.accepted += 1
                if len(self._window) < LATENCY_WINDOW:
                    self._window.append(int(self._age[self._at]))
            else:
                self.rejected[JUDGEMENTS[verdict]] += 1  # type: ignore[index]
            self._at += 1
        p50, p99, _ = quantiles(self._window) if self._window else (math.nan, math.nan, math.nan)
        self._window = []
        seq, self.seq = self.seq, self.seq + 1
        return Status(**envelope(seq, now_ns, now_ns), station=self.station, state=state,
                      sched_fifo=False, ticks=tick, deadline_misses=0, lateness_p50_us=0.0,
                      lateness_p99_us=0.0, lateness_max_us=0.0, lateness_histogram=[],
                      accepted=self.accepted, rejected=Rejections(**self.rejected),
                      latency_p50_ms=p50 / 1e6, latency_p99_ms=p99 / 1e6, clock_offset=ZERO_TIME,
                      round_trip=ZERO_TIME, peer_epoch=NO_EPOCH, transitions=list(self.transitions))


def messages(run: BatchRun, pair: str = "offline") -> Iterator[tuple[str, Message, int]]:
    """The run's messages, with their keys and log times, in the single-run engine's order.

    Parameters
    ----------
    run : BatchRun
        The run.
    pair : str
        The pair id in the keys.

    Returns
    -------
    iterator of (str, Message, int)
        Key, message and log time.
    """
    scenario, now_ns, end = run.scenario, run.now_ns, run.end_tick
    keys = {name: key(pair, name) for name in (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, MASTER_STATUS,
                                               SLAVE_STATUS, LINK_MASTER_TO_SLAVE, LINK_SLAVE_TO_MASTER)}
    law = control_law(scenario)
    to_master = _decisions("slave_to_master", run.schedules["slave_to_master"], now_ns)
    to_slave = _decisions("master_to_slave", run.schedules["master_to_slave"], now_ns)
    builders = {station: _StatusBuilder(station, run.judgements[d], run.schedules[d])
                for station, d in _INPUTS.items()}
    changes = {station: dict(found) for station, found in state_changes(run).items()}
    # The master state the slave last tracked (SlaveProtocol._used): the one it held at its last
    # running decision before the boundary.
    held = run.judgements["master_to_slave"].latest
    running = np.flatnonzero(run.valid[1 : end + 1])
    last_running = np.full(end + 1, -1, dtype=np.int64)
    last_running[running + 1] = running
    last_running = np.maximum.accumulate(last_running)
    every = max(1, round(scenario.timing.rate_hz / STATUS_RATE_HZ))
    x_m, v_m, f_h, applied, reference = (run.master[i].tolist() for i in range(5))
    x_s, v_s, f_e, held_n, live = (run.slave[i].tolist() for i in range(5))
    display, phase, valid = run.display.tolist(), run.phase.tolist(), run.valid.tolist()

    def state_of(station: str, tick: int) -> str:
        if station == "master":
            return STATES[int(run.master_state[tick])]
        return RUNNING if run.valid[min(tick + 1, end)] else SAFE

    def report(tick: int, now: int, always: bool) -> Iterator[tuple[str, Message, int]]:
        for station, name in (("master", MASTER_STATUS), ("slave", SLAVE_STATUS)):
            change = changes[station].get(tick)
            builder = builders[station]
            if change is not None:
                builder.transitions.append(change.entry(now))
            if change is not None or always:
                yield keys[name], builder.status(tick, now, state_of(station, tick)), now

    for k in range(end + 1):
        now = int(now_ns[k])
        used = int(held[last_running[k]]) if last_running[k] >= 0 else -1
        stamp = envelope(k, now, now)
        yield keys[SLAVE_FEEDBACK], SlaveFeedback(
            **stamp, held_estimate_N=held_n[k], display_force_N=display[k], phase=phase[k],
            cycle=law.cycle(k), slave_position_m=x_s[k], master_seq=used,
            master_mono=Time.from_ns(int(now_ns[used])) if used >= 0 else ZERO_TIME, valid=valid[k]), now
        for decision in to_master[k]:
            yield keys[LINK_SLAVE_TO_MASTER], decision, now
        yield keys[SLAVE_TRUTH], SlaveTruth(
            **stamp, environment_force_N=f_e[k], slave_position_m=x_s[k], slave_velocity_m_per_s=v_s[k],
            instantaneous_estimate_N=live[k], held_estimate_N=held_n[k], phase=phase[k],
            estimate_error_N=held_n[k] - f_e[k],
            tracking_error_m=(x_m[used] if used >= 0 else 0.0) - x_s[k]), now
        yield keys[MASTER_STATE], MasterState(
            **stamp, position_m=x_m[k], velocity_m_per_s=v_m[k],
            operator_force_N=f_h[k], feedback_force_N=applied[k], reference_m=reference[k], tick=k), now
        for decision in to_slave[k]:
            yield keys[LINK_MASTER_TO_SLAVE], decision, now
        if k < end:
            yield from report(k, now, k % every == 0)
    yield from report(end, int(now_ns[end]), True)
