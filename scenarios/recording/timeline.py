"""The times a recording (and the live view) gives each message: ``log_time`` and ``publish_time``.

Both are Unix time in nanoseconds, so that Foxglove shows the date of the run and two recordings of one
experiment line up:

- offline (:class:`VirtualTimeline`): the run's start on the wall clock plus the virtual time, for both
  (the receive time, and the sender's ``mono``);
- real time (:class:`ReceiptTimeline`): ``log_time`` is the recorder's wall clock at receipt, kept as
  ``CLOCK_MONOTONIC`` plus the difference between the two clocks measured once at the recorder's start
  (a wall clock stepped during the recording does not tear the timeline; the difference is in the
  metadata, so the receive times on ``CLOCK_MONOTONIC`` can be recovered). ``publish_time`` is the
  sender's wall clock (its ``wall``); the slave's, when the stations' own clock-offset estimate shows that
  the two stations' wall clocks disagree by more than that estimate's uncertainty (half its round trip,
  plus :data:`AGREEMENT_TOLERANCE_NS`), is put on the master's wall clock through that estimate.
"""

from __future__ import annotations

import time
from typing import Protocol

from common.messages import Message, Status

#: Wall clocks that agree this well beyond the round trip count as agreeing: NTP keeps hosts within a
#: few milliseconds, which the message's own ``wall`` shows better than the estimate would.
AGREEMENT_TOLERANCE_NS = 1_000_000
#: The ``run`` metadata key of the recorder's wall clock minus its ``CLOCK_MONOTONIC``.
WALL_MINUS_MONOTONIC = "wall_minus_monotonic_ns"


class Timeline(Protocol):
    """How a sink turns a message's receive time and the message into Unix times."""

    def log_time_ns(self, received_ns: int) -> int:
        """The Unix time of a receive time as the writer gives it."""
        ...

    def publish_time_ns(self, key: str, message: Message) -> int:
        """The Unix time at which the message was published."""
        ...

    def describe(self) -> dict[str, str]:
        """The convention, for the recording's ``run`` metadata record."""
        ...


class VirtualTimeline:
    """The offline runtime's times: the run's start on the wall clock plus virtual time.

    Parameters
    ----------
    start_ns : int, optional
        The run's start, Unix ns (default: now).
    """

    def __init__(self, start_ns: int | None = None) -> None:
        self.start_ns = time.time_ns() if start_ns is None else start_ns

    def log_time_ns(self, received_ns: int) -> int:
        """``start_ns`` plus the virtual receive time."""
        return self.start_ns + received_ns

    def publish_time_ns(self, key: str, message: Message) -> int:
        """``start_ns`` plus the message's virtual ``mono``."""
        return self.start_ns + message.mono_ns

    def describe(self) -> dict[str, str]:
        """The convention, with the start."""
        return {
            "time_origin_unix_ns": str(self.start_ns),
            "log_time": "Unix ns: time_origin_unix_ns + the virtual time at which the message was received",
            "publish_time": "Unix ns: time_origin_unix_ns + the message's mono (virtual time from 0)",
        }


class ReceiptTimeline:
    """The recorder's times (see the module docstring).

    Parameters
    ----------
    wall_minus_mono_ns : int, optional
        The recorder's wall clock minus its ``CLOCK_MONOTONIC`` (default: measured now).
    """

    def __init__(self, wall_minus_mono_ns: int | None = None) -> None:
        self.wall_minus_mono_ns = (time.time_ns() - time.monotonic_ns() if wall_minus_mono_ns is None
                                   else wall_minus_mono_ns)
        #: Per station, its wall clock minus its monotonic clock, from its newest message.
        self._wall_minus_mono: dict[str, int] = {}
        #: The slave's monotonic clock minus the master's, and its round trip, from the newest Status.
        self._slave_ahead: tuple[int, int] | None = None

    def log_time_ns(self, received_ns: int) -> int:
        """The Unix time of a receipt on the recorder's ``CLOCK_MONOTONIC``."""
        return received_ns + self.wall_minus_mono_ns

    def publish_time_ns(self, key: str, message: Message) -> int:
        """The sender's wall clock, the slave's on the master's where theirs disagree (module docstring)."""
        station = key.split("/", 3)[2] if key.count("/") >= 3 else ""
        if station not in ("master", "slave"):
            return message.wall_ns
        self._wall_minus_mono[station] = message.wall_ns - message.mono_ns
        if isinstance(message, Status) and message.round_trip_ns > 0:
            sign = 1 if station == "master" else -1
            self._slave_ahead = (sign * message.clock_offset_ns, message.round_trip_ns)
        if station != "slave" or self._slave_ahead is None or "master" not in self._wall_minus_mono:
            return message.wall_ns
        slave_ahead_ns, round_trip_ns = self._slave_ahead
        # At one instant the slave's monotonic clock reads the master's plus slave_ahead_ns; each
        # station's wall clock is its monotonic clock plus its own wall_minus_mono.
        disagreement_ns = (slave_ahead_ns + self._wall_minus_mono["slave"]) - self._wall_minus_mono["master"]
        if abs(disagreement_ns) <= round_trip_ns // 2 + AGREEMENT_TOLERANCE_NS:
            return message.wall_ns
        return message.wall_ns - disagreement_ns

    def describe(self) -> dict[str, str]:
        """The convention, with the recorder's clock difference."""
        return {
            WALL_MINUS_MONOTONIC: str(self.wall_minus_mono_ns),
            "log_time": "Unix ns: the recorder's CLOCK_MONOTONIC at receipt + wall_minus_monotonic_ns (its "
                        "wall clock minus CLOCK_MONOTONIC, measured at its start)",
            "publish_time": "Unix ns: the sender's wall; the slave's on the master's wall clock, through the "
                            "stations' clock-offset estimate, when the two disagree by more than half its "
                            "round trip + 1 ms",
        }
