"""The newest valid message of a stream, as a station's tick reads it.

Messages are accepted only if they move the stream forward: within one sender epoch the sequence
number must grow (equal: duplicate; smaller: out of order). A different epoch (the sender restarted)
is accepted once the current one has been silent for ``epoch_silence_ns``; before that it is taken for
a stray or replayed stream and refused. Once the clocks are synchronised, a message older than
``stale_ns`` is refused as stale, and one stamped more than ``stale_ns`` in the future as from the
future. Accepted messages are held until a newer one comes.
"""

from __future__ import annotations

from collections import Counter
from typing import Generic, TypeVar

from common.clock_sync import ClockSync
from common.messages import Message
from common.wire import DUPLICATE, FOREIGN_EPOCH, FROM_FUTURE, OUT_OF_ORDER, STALE

M = TypeVar("M", bound=Message)

#: Most latencies kept between two reads of :meth:`LatestInput.take_latencies` (1 s at 1 kHz).
LATENCY_WINDOW = 1000


class LatestInput(Generic[M]):
    """Latest-value holder with ordering, epoch and age checks.

    Parameters
    ----------
    stale_ns : int
        Oldest (and most future) acceptable age of a message, once the clock offset is known.
    epoch_silence_ns : int
        How long the current epoch must have been silent before another epoch is accepted.
    clock : ClockSync
        The offset to the sender's clock.
    """

    def __init__(self, stale_ns: int, epoch_silence_ns: int, clock: ClockSync) -> None:
        self._stale_ns = stale_ns
        self._epoch_silence_ns = epoch_silence_ns
        self._clock = clock
        self.latest: M | None = None
        self.arrived_ns: int | None = None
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
        latest = self.latest
        if latest is not None:
            if message.epoch != latest.epoch:
                if self.arrived_ns is not None and now_ns - self.arrived_ns < self._epoch_silence_ns:
                    return FOREIGN_EPOCH, None
            elif message.seq == latest.seq:
                return DUPLICATE, None
            elif message.seq < latest.seq:
                return OUT_OF_ORDER, None
        sent_ns = self._clock.to_local_ns(message.mono_ns)
        if sent_ns is None:
            return None, None
        age_ns = now_ns - sent_ns
        if age_ns > self._stale_ns:
            return STALE, None
        if age_ns < -self._stale_ns:
            return FROM_FUTURE, None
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
        """Time since the last accepted message.

        Parameters
        ----------
        now_ns : int
            The current time.

        Returns
        -------
        int or None
            Nanoseconds, or None when nothing was ever accepted.
        """
        return None if self.arrived_ns is None else now_ns - self.arrived_ns
