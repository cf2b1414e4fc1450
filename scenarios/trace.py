"""A run's signals on the tick grid, assembled from its message stream.

The summary and the report are computed from a :class:`Trace` only, and a trace is built only from the
messages a run published (:class:`TraceBuilder` is a :class:`scenarios.sink.MessageSink`). A report made
later from a recording of the same messages is therefore the same as the one the run wrote.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.messages import LinkDecision, MasterState, Message, SlaveTruth

DIRECTIONS = ("master_to_slave", "slave_to_master")


@dataclass(frozen=True)
class LinkRecord:
    """What one direction of the link did over the run."""

    sent_ns: np.ndarray
    latency_ns: np.ndarray  # of the messages delivered by the end of the run
    dropped: int
    in_flight: int  # sent, not dropped, but due after the run ended

    @property
    def sent(self) -> int:
        """Messages sent."""
        return int(self.sent_ns.size)

    @property
    def delivered(self) -> int:
        """Messages delivered."""
        return int(self.latency_ns.size)


@dataclass(frozen=True)
class Trace:
    """Signals sampled at the tick boundaries t_k = k / rate_hz, k = 0 ... len - 1."""

    time_s: np.ndarray
    master_position_m: np.ndarray
    master_velocity_m_per_s: np.ndarray
    operator_force_N: np.ndarray
    displayed_force_N: np.ndarray
    reference_m: np.ndarray
    slave_position_m: np.ndarray
    slave_velocity_m_per_s: np.ndarray
    environment_force_N: np.ndarray
    held_estimate_N: np.ndarray
    instantaneous_estimate_N: np.ndarray
    phase: np.ndarray
    links: dict[str, LinkRecord]

    def __len__(self) -> int:
        return int(self.time_s.size)


_MASTER_FIELDS = ("position_m", "velocity_m_per_s", "operator_force_N", "feedback_force_N", "reference_m")
_TRUTH_FIELDS = ("slave_position_m", "slave_velocity_m_per_s", "environment_force_N", "held_estimate_N",
                 "instantaneous_estimate_N", "phase")


@dataclass
class TraceBuilder:
    """Collects master states, slave truth and link decisions, joined on the tick (sequence) number."""

    _master: dict[int, MasterState] = field(default_factory=dict)
    _truth: dict[int, SlaveTruth] = field(default_factory=dict)
    _decisions: dict[str, list[LinkDecision]] = field(default_factory=lambda: {d: [] for d in DIRECTIONS})

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Take one message (see :class:`scenarios.sink.MessageSink`).

        Parameters
        ----------
        key : str
            The key it was seen on (unused: the message's type says what it is).
        message : Message
            The message.
        log_time_ns : int
            When it was seen.
        """
        if isinstance(message, MasterState):
            self._master[message.seq] = message
        elif isinstance(message, SlaveTruth):
            self._truth[message.seq] = message
        elif isinstance(message, LinkDecision):
            self._decisions.setdefault(message.direction, []).append(message)

    def close(self) -> None:
        """Nothing to release."""

    def trace(self) -> Trace:
        """Assemble the trace from the ticks for which both stations' samples are present.

        Returns
        -------
        Trace
            The joined signals, in tick order.
        """
        ticks = sorted(self._master.keys() & self._truth.keys())
        master = [self._master[k] for k in ticks]
        truth = [self._truth[k] for k in ticks]

        def column(rows: list, name: str) -> np.ndarray:
            return np.array([getattr(r, name) for r in rows], dtype=float)

        end_ns = master[-1].mono_ns if master else 0
        links = {}
        for direction, decisions in self._decisions.items():
            kept = [d for d in decisions if not d.dropped]
            delivered = [d for d in kept if d.delivered_ns <= end_ns]
            links[direction] = LinkRecord(
                sent_ns=np.array([d.sent_ns for d in decisions], dtype=np.int64),
                latency_ns=np.array([d.delivered_ns - d.sent_ns for d in delivered], dtype=np.int64),
                dropped=len(decisions) - len(kept),
                in_flight=len(kept) - len(delivered),
            )
        m = {name: column(master, name) for name in _MASTER_FIELDS}
        s = {name: column(truth, name) for name in _TRUTH_FIELDS}
        return Trace(
            time_s=np.array([r.mono_ns for r in master], dtype=float) / 1e9,
            master_position_m=m["position_m"],
            master_velocity_m_per_s=m["velocity_m_per_s"],
            operator_force_N=m["operator_force_N"],
            displayed_force_N=m["feedback_force_N"],
            reference_m=m["reference_m"],
            slave_position_m=s["slave_position_m"],
            slave_velocity_m_per_s=s["slave_velocity_m_per_s"],
            environment_force_N=s["environment_force_N"],
            held_estimate_N=s["held_estimate_N"],
            instantaneous_estimate_N=s["instantaneous_estimate_N"],
            phase=s["phase"],
            links=links,
        )
