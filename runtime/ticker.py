"""An absolute-deadline loop clock, with lateness statistics.

Deadlines are ``start + k * period``, never "now + period", so lateness does not accumulate into drift.
Each wait sleeps until ``spin_us`` before the deadline and spins the rest: a sleeping thread wakes
~90 us late on these machines, a spinning one within a few us, and spinning only the last part keeps the
cost to a fraction of a core. A tick may instead be started early by another thread, as its input
arrives (:meth:`DeadlineTicker.sleep_unless_taken`), and a phase lock may slew the deadlines
(:meth:`DeadlineTicker.shift`). A tick that overruns (its work ends after the next deadline) is a
deadline miss; the loop then runs the ticks it owes back to back, so the simulated plant keeps pace with
the wall clock through stalls.
"""

from __future__ import annotations

import gc
import os
import threading
import time
from collections import deque

#: Upper edges (us) of the lateness histogram published in Status; a last bucket holds the rest.
HISTOGRAM_EDGES_US = (10, 20, 50, 100, 200, 500, 1000, 2000, 5000, 10000)
#: Lateness samples kept for the quantiles (60 s at 1 kHz).
QUANTILE_WINDOW = 60_000


def enable_sched_fifo(priority: int, thread_id: int = 0) -> str | None:
    """Put a thread under SCHED_FIFO.

    Parameters
    ----------
    priority : int
        The real-time priority (1-99).
    thread_id : int
        The thread's kernel id (``threading.Thread.native_id``); 0, the calling thread.

    Returns
    -------
    str or None
        None on success, else why it could not be done (the caller warns and carries on).
    """
    if not hasattr(os, "sched_setscheduler"):
        return "this platform has no sched_setscheduler"
    try:
        os.sched_setscheduler(thread_id, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        return "not permitted (needs root or CAP_SYS_NICE, or an rtprio limit)"
    except OSError as error:
        return str(error)
    return None


class DeadlineTicker:
    """Waits for tick deadlines and keeps lateness statistics.

    Parameters
    ----------
    rate_hz : float
        Ticks per second.
    spin_us : float
        How long before each deadline to stop sleeping and spin.
    """

    def __init__(self, rate_hz: float, spin_us: float = 150.0) -> None:
        self.period_ns = round(1e9 / rate_hz)
        self._spin_ns = round(spin_us * 1e3)
        self._start_ns = time.monotonic_ns()
        self.tick = 0
        self.misses = 0
        self.max_lateness_ns = 0
        self.histogram = [0] * (len(HISTOGRAM_EDGES_US) + 1)
        self._recent: deque[int] = deque(maxlen=QUANTILE_WINDOW)
        self._window: list[int] = []
        #: Why each missed tick missed: it started more than half a period late (the process was held
        #: off the CPU before it: ``late_start``), or its work outran the period with (``gc``) or
        #: without (``long_tick``) a garbage collection in it.
        self.miss_causes = {"late_start": 0, "long_tick": 0, "gc": 0}
        self._lateness_ns = 0
        #: The garbage collections since the loop's first wait.
        self.collections = GarbageCollections()

    @property
    def deadline_ns(self) -> int:
        """The current tick's deadline (``CLOCK_MONOTONIC`` ns)."""
        return self._start_ns + self.tick * self.period_ns

    def shift(self, ns: int) -> None:
        """Move every deadline from the current tick's on by ``ns`` (later when positive): a slew.

        Parameters
        ----------
        ns : int
            The shift; a phase lock keeps it to a few microseconds a tick.
        """
        self._start_ns += ns

    def wait(self) -> int:
        """Wait for the current tick's deadline: sleep until the spin before it, then spin.

        Returns
        -------
        int
            How late (ns) the tick starts; 0 or more.
        """
        deadline = self.deadline_ns
        remaining = deadline - time.monotonic_ns()
        if remaining > self._spin_ns:
            time.sleep((remaining - self._spin_ns) / 1e9)
        while time.monotonic_ns() < deadline:
            pass
        return self.start()

    def sleep_unless_taken(self, taken: threading.Event) -> bool:
        """Sleep until the current tick's deadline, unless another thread runs the tick first.

        For a loop whose ticks an input's arrival may start on the thread that receives it: that thread
        sets ``taken`` once it has run a tick, and this one, woken, learns that its deadline has moved.

        Parameters
        ----------
        taken : threading.Event
            Set by the other thread after each tick it ran.

        Returns
        -------
        bool
            True at the deadline, the tick still to run; false when the other thread ran it meanwhile.
        """
        tick, deadline = self.tick, self.deadline_ns
        remaining = deadline - time.monotonic_ns()
        while remaining > 0:
            taken.wait(remaining / 1e9)
            taken.clear()
            if self.tick != tick:
                return False
            remaining = deadline - time.monotonic_ns()
        return True

    def start(self) -> int:
        """Start the current tick now, and keep how late that is on its deadline.

        Returns
        -------
        int
            How late (ns) the tick starts; 0 if it starts before its deadline.
        """
        self.collections.watch()  # once: then a no-op until close()
        lateness = max(0, time.monotonic_ns() - self.deadline_ns)
        self._lateness_ns = lateness
        self.collections.since()
        self._recent.append(lateness)
        self._window.append(lateness)
        self.max_lateness_ns = max(self.max_lateness_ns, lateness)
        bucket = 0
        lateness_us = lateness / 1e3
        while bucket < len(HISTOGRAM_EDGES_US) and lateness_us > HISTOGRAM_EDGES_US[bucket]:
            bucket += 1
        self.histogram[bucket] += 1
        return lateness

    def done(self) -> None:
        """Mark the current tick's work as finished and move to the next tick."""
        next_deadline = self._start_ns + (self.tick + 1) * self.period_ns
        if time.monotonic_ns() > next_deadline:
            self.misses += 1
            if self._lateness_ns > self.period_ns // 2:
                self.miss_causes["late_start"] += 1
            elif self.collections.since():
                self.miss_causes["gc"] += 1
            else:
                self.miss_causes["long_tick"] += 1
        self.tick += 1

    def close(self) -> None:
        """Stop watching the garbage collector (a loop that waits again watches it again)."""
        self.collections.close()

    def quantiles_us(self) -> tuple[float, float, float]:
        """Lateness p50, p99 and max over the last :data:`QUANTILE_WINDOW` ticks.

        Costs milliseconds: for the end of a run, not for the tick path.

        Returns
        -------
        (float, float, float)
            Microseconds; zeros before the first tick.
        """
        return _quantiles_us(self._recent)

    def window_quantiles_us(self) -> tuple[float, float, float]:
        """Lateness p50, p99 and max since the last call (cheap: one status period's ticks).

        Returns
        -------
        (float, float, float)
            Microseconds; zeros when no tick ran since the last call.
        """
        window, self._window = self._window, []
        return _quantiles_us(window)


class GarbageCollections:
    """Counts the interpreter's garbage collections and their longest pause (``gc.callbacks``)."""

    def __init__(self) -> None:
        self.count = 0
        self.longest_ns = 0
        self._seen = 0
        self._began_ns = 0
        self._watching = False

    def watch(self) -> None:
        """Start counting (again after :meth:`close`); a no-op while counting."""
        if not self._watching:
            gc.callbacks.append(self._callback)
            self._watching = True

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        """Time each collection."""
        if phase == "start":
            self._began_ns = time.monotonic_ns()
        else:
            self.count += 1
            self.longest_ns = max(self.longest_ns, time.monotonic_ns() - self._began_ns)

    def since(self) -> int:
        """How many collections ran since the last call."""
        ran, self._seen = self.count - self._seen, self.count
        return ran

    def close(self) -> None:
        """Stop counting."""
        if self._watching:
            gc.callbacks.remove(self._callback)
            self._watching = False


def _quantiles_us(samples_ns: deque[int] | list[int]) -> tuple[float, float, float]:
    p50, p99, worst = quantiles(samples_ns)
    return p50 / 1e3, p99 / 1e3, worst / 1e3


def quantiles(samples: deque[int] | list[int]) -> tuple[float, float, float]:
    """The p50, p99 and max of some samples (nearest rank; zeros for none).

    Sorting in Python beats numpy's call overhead for the hundred samples of a status period.

    Parameters
    ----------
    samples : sequence of int
        The samples.

    Returns
    -------
    (float, float, float)
        p50, p99 and max, in the samples' unit.
    """
    if not samples:
        return 0.0, 0.0, 0.0
    ordered = sorted(samples)
    last = len(ordered) - 1
    return float(ordered[round(0.5 * last)]), float(ordered[round(0.99 * last)]), float(ordered[last])
