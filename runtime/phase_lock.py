"""Locking a station's ticks to its peer's arrivals, so that an input is used as soon as it has come.

A station that takes a periodic input at its own deadlines uses each message, on average, half a period
after it arrives when the two stations tick at unrelated phases. :class:`PhaseLock` measures, for every
new input, its *lead*: how long before the deadline that uses it it arrived. Every
:data:`UPDATE_TICKS` ticks it aims the deadlines so that the :data:`LATE_SHARE` quantile of the recent
leads is :data:`GUARD_NS`: nearly every input then arrives just before its deadline. The locked station
starts each tick as its input arrives, on the thread that received it (:class:`runtime.station.Station`),
so the deadline is the latest start, kept for the ticks whose input does not come in time. The
deadlines move by at most :data:`MAX_SLEW_NS` a tick, so the loop stays on its fixed period but for that
slew (the exact integrator's tick is virtual time and does not change). With no new input, the lock
holds its phase and the loop keeps its deadlines.

Arrivals whose middle 80 % spread over half a period or more (a peer starting up, a busy host) have no
phase to lock to: the lock then holds. The leads are measured on the station's own monotonic clock,
with its arrival stamps; nothing of the peer's clock enters, so a clock offset or step between the
hosts does not move the lock.
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: How far before its deadline an input should arrive at the quantile below (ns).
GUARD_NS = 20_000
#: The share of inputs allowed to arrive later than that (the quantile of the leads aimed at).
LATE_SHARE = 0.01
#: Ticks between two aims.
UPDATE_TICKS = 100
#: Leads kept for the quantile (the last half second at 1 kHz).
WINDOW = 500
#: The largest move of the deadlines in one tick (ns): 1 ms of phase takes 50 ticks.
MAX_SLEW_NS = 20_000
#: Leads needed before the first aim.
MIN_LEADS = 50


class PhaseLock:
    """Aims a deadline loop's phase at its input's arrivals (see the module docstring).

    Parameters
    ----------
    period_ns : int
        The loop's period.
    """

    def __init__(self, period_ns: int) -> None:
        self.period_ns = period_ns
        self._leads: deque[int] = deque(maxlen=WINDOW)
        self._ticks = 0
        self._pending_ns = 0
        #: The sum of every shift the lock asked for so far (ns).
        self.shifted_ns = 0

    def arrived(self, arrival_ns: int, deadline_ns: int) -> None:
        """Note a new input that arrived at ``arrival_ns`` and is used by the deadline ``deadline_ns``.

        Parameters
        ----------
        arrival_ns, deadline_ns : int
            On the same clock.
        """
        # Kept as the lead on the deadlines without the shifts so far, so that the window stays valid
        # while the lock slews.
        self._leads.append(deadline_ns - arrival_ns - self.shifted_ns)

    def _centred(self) -> np.ndarray:
        """The window's leads on the current deadlines, sorted, each within half a period of their centre.

        An arrival's lead is only known modulo the period (which deadline it was meant for). The centre
        is the leads' circular mean; an input that came just after the previous deadline is then late,
        not nearly a period early. Rounded to whole nanoseconds (half to even) and sorted by numpy: the
        tick that aims the lock must still fit in its period, and Python's ``round`` and ``sorted`` of
        the window's 500 numpy floats cost half a millisecond or more, numpy some 50 us.
        """
        period = self.period_ns
        leads = np.array(self._leads, dtype=np.float64) + self.shifted_ns
        angle = np.angle(np.mean(np.exp(2j * np.pi * leads / period)))
        centre = angle / (2 * np.pi) * period
        leads = centre + (leads - centre + period / 2) % period - period / 2
        return np.sort(np.rint(leads)).astype(np.int64)

    def shift_ns(self) -> int:
        """How far to move the deadlines after this tick (positive: later); call once a tick.

        Returns
        -------
        int
            At most :data:`MAX_SLEW_NS` either way.
        """
        self._ticks += 1
        if self._ticks % UPDATE_TICKS == 0 and len(self._leads) >= MIN_LEADS:
            ordered = self._centred()
            last = len(ordered) - 1
            late = int(ordered[int(LATE_SHARE * last)])
            # Arrivals whose middle 80 % spread over half a period or more have no phase to lock to (a
            # peer starting up, a busy host): aiming at them would chase the spread round the period.
            if int(ordered[int(0.9 * last)] - ordered[int(0.1 * last)]) < self.period_ns // 2:
                self._pending_ns = GUARD_NS - late
            else:
                self._pending_ns = 0
        step = max(-MAX_SLEW_NS, min(MAX_SLEW_NS, self._pending_ns))
        self._pending_ns -= step
        self.shifted_ns += step
        return step
