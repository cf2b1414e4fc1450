"""Clock offset between two stations from NTP-style ping/pong exchanges.

A ping leaves at t1 (sender's clock), arrives at t2 (peer's clock), the pong leaves at t3 (peer) and
arrives at t4 (sender). Then the peer's clock is ahead by ``((t2 - t1) + (t3 - t4)) / 2`` and the round
trip is ``(t4 - t1) - (t3 - t2)``. The estimate keeps the exchange with the shortest round trip among
the last :data:`WINDOW` ones: queueing only ever adds delay, so the fastest exchange is the most
symmetric one.

An exchange bounds the true offset to within half its round trip, so two exchanges of one and the same
pair of clocks always agree to within the sum of their half round trips (plus drift). One that does not
means a clock stepped: the older exchanges measure a relation that no longer holds, and are forgotten,
so that the estimate follows the step at the next exchange instead of a window later. An exchange with
a negative round trip (a clock stepped while it was under way) measures nothing and is ignored.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

#: Exchanges the estimate is chosen from (at 10 Hz, the last 3.2 s).
WINDOW = 32
#: Disagreement beyond the round trips still taken for drift, not a step (100 ppm over the window is
#: 0.3 ms; a step smaller than this is far below any age the stations judge by).
STEP_TOLERANCE_NS = 1_000_000


@dataclass(frozen=True)
class ClockEstimate:
    """The peer's clock minus ours, and the round trip it was measured with."""

    peer_ahead_ns: int
    round_trip_ns: int


class ClockSync:
    """Keeps the best recent offset estimate."""

    def __init__(self) -> None:
        self._samples: deque[ClockEstimate] = deque(maxlen=WINDOW)
        self.estimate: ClockEstimate | None = None
        #: How many times a clock was found to have stepped.
        self.steps = 0

    def add_exchange(self, t1_ns: int, t2_ns: int, t3_ns: int, t4_ns: int) -> ClockEstimate | None:
        """Take one completed exchange.

        Parameters
        ----------
        t1_ns, t4_ns : int
            Ping sent and pong received, on our clock.
        t2_ns, t3_ns : int
            Ping received and pong sent, on the peer's clock.

        Returns
        -------
        ClockEstimate or None
            The current best estimate (None while there is none).
        """
        sample = ClockEstimate(((t2_ns - t1_ns) + (t3_ns - t4_ns)) // 2, (t4_ns - t1_ns) - (t3_ns - t2_ns))
        if sample.round_trip_ns < 0:
            return self.estimate
        current = self.estimate
        if current is not None and abs(sample.peer_ahead_ns - current.peer_ahead_ns) > (
                (sample.round_trip_ns + current.round_trip_ns) // 2 + STEP_TOLERANCE_NS):
            self._samples.clear()
            self.steps += 1
        self._samples.append(sample)
        self.estimate = min(self._samples, key=lambda s: s.round_trip_ns)
        return self.estimate

    def to_local_ns(self, peer_ns: int) -> int | None:
        """Convert a time on the peer's clock to ours.

        Parameters
        ----------
        peer_ns : int
            A timestamp taken by the peer.

        Returns
        -------
        int or None
            The same instant on our clock, or None before the first exchange.
        """
        return None if self.estimate is None else peer_ns - self.estimate.peer_ahead_ns
