"""The newest valid message of a stream, as a station's tick reads it.

While the stream is live (a message was accepted less than ``silence_ns`` ago), a message is accepted
only if it moves the stream forward: within the sender's epoch the sequence number must grow (equal:
duplicate; smaller: out of order), and by no more than ``max_seq_jump`` (a sender at the scenario's rate
cannot get further ahead while the stream is live: a larger jump is forged or corrupt, and accepting it
would make every genuine message after it look out of order). A different epoch (the sender restarted)
is refused as foreign while the stream is live. Once nothing has been accepted for ``silence_ns`` the
stream starts over: the next message is judged by its age alone, whatever its epoch and sequence, so
that no single message, forged or not, can lock a stream out for longer than ``silence_ns``.

Once the clocks are synchronised, a message older than ``stale_ns`` is refused as stale, and one stamped
more than ``stale_ns`` in the future as from the future. Accepted messages are held until a newer one
comes.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from common.config import Scenario
from common.messages import Message, Rejections
from common.wire import DUPLICATE, FOREIGN_EPOCH, FROM_FUTURE, OUT_OF_ORDER, REJECTIONS, SEQ_JUMP, STALE
from runtime.clock_sync import ClockSync
from runtime.ticker import quantiles

M = TypeVar("M", bound=Message)

#: Most latencies kept between two reads of :meth:`LatestInput.take_latencies` (1 s at 1 kHz).
LATENCY_WINDOW = 1000
#: Slack on the largest sequence step a live stream may take, for tick-rate rounding and bursts.
SEQ_JUMP_SLACK = 16


class LatestInput(Generic[M]):
    """Latest-value holder with ordering, epoch and age checks.

    Parameters
    ----------
    stale_ns : int
        Oldest (and most future) acceptable age of a message, once the clock offset is known.
    silence_ns : int
        How long after the last accepted message the stream starts over (another epoch, any sequence).
    clock : ClockSync
        The offset to the sender's clock.
    max_seq_jump : int
        The largest sequence step accepted while the stream is live.
    """

    def __init__(self, stale_ns: int, silence_ns: int, clock: ClockSync, max_seq_jump: int) -> None:
        self._stale_ns = stale_ns
        self._silence_ns = silence_ns
        self._clock = clock
        self._max_seq_jump = max_seq_jump
        self.latest: M | None = None
        self.arrived_ns: int | None = None
        #: Called on the receiving thread after every accepted message (a locked loop starts its tick).
        self.on_accept: Callable[[], None] | None = None
        self._latencies_ns: list[int] = []
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.epoch_changes = 0

    def offer(self, message: M, now_ns: int) -> str | None:
        """Consider a decoded message that arrived at ``now_ns`` (our monotonic clock).

        Parameters
        ----------
        message : Message
            The decoded message.
        now_ns : int
            Arrival time.

        Returns
        -------
        str or None
            None when accepted, else the rejection reason (also counted in ``rejected``).
        """
        reason, age_ns = self._judge(message, now_ns)
        if reason is not None:
            self.rejected[reason] += 1
            return reason
        if age_ns is not None and len(self._latencies_ns) < LATENCY_WINDOW:
            self._latencies_ns.append(age_ns)
        if self.latest is not None and message.epoch != self.latest.epoch:
            self.epoch_changes += 1
        self.latest, self.arrived_ns = message, now_ns
        self.accepted += 1
        if self.on_accept is not None:
            self.on_accept()
        return None

    def reject(self, reason: str) -> None:
        """Count a message refused before it could be decoded.

        Parameters
        ----------
        reason : str
            The reason, from :data:`common.wire.REJECTIONS`.
        """
        self.rejected[reason] += 1

    def _judge(self, message: M, now_ns: int) -> tuple[str | None, int | None]:
        # While the stream is live, the message it holds is what a new one is judged against.
        live = self.latest if self.arrived_ns is not None and now_ns - self.arrived_ns < self._silence_ns \
            else None
        if live is not None:
            if message.epoch != live.epoch:
                return FOREIGN_EPOCH, None
            if message.seq == live.seq:
                return DUPLICATE, None
            if message.seq < live.seq:
                return OUT_OF_ORDER, None
        age_ns = None
        sent_ns = self._clock.to_local_ns(message.mono_ns)
        if sent_ns is not None:
            age_ns = now_ns - sent_ns
            if age_ns > self._stale_ns:
                return STALE, None
            if age_ns < -self._stale_ns:
                return FROM_FUTURE, None
        if live is not None and message.seq - live.seq > self._max_seq_jump:
            return SEQ_JUMP, None
        return None, age_ns

    def take_latencies(self) -> list[int]:
        """One-way latencies (ns) of the messages accepted since the last call.

        Known once the clocks are synchronised; at most :data:`LATENCY_WINDOW` of them.

        Returns
        -------
        list of int
            The latencies, oldest first.
        """
        taken, self._latencies_ns = self._latencies_ns, []
        return taken

    def silent_for_ns(self, now_ns: int) -> int | None:
        """Time since the last accepted message (a clock that stepped back restarts the count).

        Parameters
        ----------
        now_ns : int
            The current time.

        Returns
        -------
        int or None
            Nanoseconds, or None when nothing was ever accepted.
        """
        if self.arrived_ns is None:
            return None
        if self.arrived_ns - now_ns > self._silence_ns:
            # Our clock stepped back (a message that arrived since the caller read its clock is
            # microseconds ahead, not this much): count the silence from now, or the watchdog would be
            # blind for as long as the step.
            self.arrived_ns = now_ns
        return now_ns - self.arrived_ns


def input_limits(scenario: Scenario) -> tuple[int, int, int]:
    """What a station judges a control stream by, from the scenario's safety settings.

    A live stream was accepted less than a watchdog period ago, and both of its ends were then at most
    ``stale_ms`` old: a genuine sender at the scenario's rate cannot be further ahead than that, doubled
    for safety, so a larger sequence step is refused.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (``safety.stale_ms``, ``safety.watchdog_ms``, ``timing.rate_hz``).

    Returns
    -------
    stale_ns : int
        The oldest (and most future) acceptable age of a message.
    silence_ns : int
        How long after the last accepted message the stream starts over: the watchdog period.
    max_seq_jump : int
        The largest sequence step accepted while the stream is live.
    """
    stale_ns, watchdog_ns = round(scenario.safety.stale_ms * 1e6), round(scenario.safety.watchdog_ms * 1e6)
    window_s = (stale_ns + watchdog_ns) / 1e9
    return stale_ns, watchdog_ns, 2 * math.ceil(scenario.timing.rate_hz * window_s) + SEQ_JUMP_SLACK


def input_for(scenario: Scenario, clock: ClockSync) -> LatestInput[Any]:
    """The holder of one control stream, judging by :func:`input_limits`.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    clock : ClockSync
        The offset to the sender's clock.

    Returns
    -------
    LatestInput
        The holder.
    """
    stale_ns, silence_ns, max_seq_jump = input_limits(scenario)
    return LatestInput(stale_ns, silence_ns, clock, max_seq_jump)


@dataclass(frozen=True)
class InputFigures:
    """What a station's Status says of its inputs since the last one."""

    accepted: int
    rejected: Rejections
    latency_p50_ms: float
    latency_p99_ms: float


def input_figures(
    streams: Iterable[LatestInput[Any]], other_rejections: Mapping[str, int]
) -> InputFigures:
    """Accepted and rejected messages (all of a station's life) and the latencies since the last call.

    Parameters
    ----------
    streams : iterable of LatestInput
        The station's control streams; their latency windows are emptied.
    other_rejections : mapping
        Rejections counted elsewhere (the clock and emergency-stop keys), by reason.

    Returns
    -------
    InputFigures
        Every reason of :data:`common.wire.REJECTIONS` counted; NaN latencies when none were measured.
    """
    rejected = {reason: other_rejections.get(reason, 0) for reason in REJECTIONS}
    latencies: list[int] = []
    accepted = 0
    for stream in streams:
        accepted += stream.accepted
        for reason, count in stream.rejected.items():
            rejected[reason] += count
        latencies.extend(stream.take_latencies())
    p50, p99, _ = quantiles(latencies) if latencies else (math.nan, math.nan, math.nan)
    return InputFigures(accepted, Rejections(**rejected), p50 / 1e6, p99 / 1e6)
