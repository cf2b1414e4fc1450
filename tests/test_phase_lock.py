"""The phase lock: its deadlines come to fall just after the inputs' arrivals, slowly, and stay put alone."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from runtime.phase_lock import GUARD_NS, LATE_SHARE, MAX_SLEW_NS, PhaseLock
from runtime.ticker import DeadlineTicker

PERIOD_NS = 1_000_000


def locked_leads(arrival_phase_ns: float, jitter_ns: float, ticks: int = 3000,
                 seed: int = 0) -> tuple[np.ndarray, list[int]]:
    """A lock against inputs at a phase of the period with jitter: each tick's lead, and its shifts."""
    rng = np.random.default_rng(seed)
    lock, deadline, leads, shifts = PhaseLock(PERIOD_NS), 0, [], []
    for k in range(ticks):
        deadline = k * PERIOD_NS + lock.shifted_ns
        arrival = k * PERIOD_NS - PERIOD_NS + arrival_phase_ns + abs(rng.normal(0.0, jitter_ns))
        lock.arrived(round(arrival), deadline)
        leads.append(deadline - arrival)
        shifts.append(lock.shift_ns())
    return np.array(leads), shifts


@pytest.mark.parametrize("phase_ns", [100_000, 480_000, 510_000, 950_000])
def test_the_deadlines_come_to_just_after_nearly_every_arrival(phase_ns: int) -> None:
    leads, shifts = locked_leads(phase_ns, 30_000)
    settled = (leads[-1000:] + PERIOD_NS // 2) % PERIOD_NS - PERIOD_NS // 2
    late = np.mean(settled < 0)
    assert late <= 2 * LATE_SHARE  # arrivals after their deadline: about the share aimed at
    # ... and nearly all the rest just before it: the wait is the guard plus the jitter's spread.
    assert np.median(settled) < GUARD_NS + 4 * 30_000
    assert max(abs(s) for s in shifts) <= MAX_SLEW_NS


def test_without_inputs_the_lock_holds_its_phase() -> None:
    lock = PhaseLock(PERIOD_NS)
    assert all(lock.shift_ns() == 0 for _ in range(1000)) and lock.shifted_ns == 0


def test_a_lead_of_nearly_a_period_is_an_input_that_came_just_late() -> None:
    # Inputs arriving 1 us after each deadline: the lock moves the deadlines later by the guard and a bit,
    # not earlier by nearly a period.
    lock = PhaseLock(PERIOD_NS)
    for k in range(200):
        lock.arrived(k * PERIOD_NS + 1_000, (k + 1) * PERIOD_NS + lock.shifted_ns)
        lock.shift_ns()
    assert lock.shifted_ns == GUARD_NS + 1_000


def test_arrivals_with_no_phase_do_not_move_the_deadlines() -> None:
    # Arrivals spread evenly over the period (a peer starting up): no phase to lock to, so no chase of
    # the spread round the period.
    rng = np.random.default_rng(1)
    lock = PhaseLock(PERIOD_NS)
    for k in range(2000):
        lock.arrived(k * PERIOD_NS + int(rng.uniform(0, PERIOD_NS)), (k + 1) * PERIOD_NS + lock.shifted_ns)
        lock.shift_ns()
    assert lock.shifted_ns == 0


def test_a_tick_another_thread_runs_ends_the_wait_for_its_deadline_at_once() -> None:
    # A locked slave's tick starts on zenoh's thread as its input arrives; the tick thread, asleep until
    # that tick's deadline, must learn at once that its next deadline is a period later, not sleep
    # through it. A busy machine can delay the wake-up, not turn it into the deadline's.
    ticker = DeadlineTicker(2.0)  # a deadline every 500 ms
    ticker.done()  # the first deadline is the start itself: wait for the next
    taken = threading.Event()

    def run_the_tick() -> None:
        ticker.start()
        ticker.done()
        taken.set()

    threading.Timer(0.05, run_the_tick).start()
    started = time.monotonic()
    try:
        assert not ticker.sleep_unless_taken(taken)
        assert time.monotonic() - started < 0.4
        assert ticker.tick == 2
    finally:
        ticker.close()


def test_a_tick_nobody_else_runs_waits_for_its_deadline() -> None:
    ticker = DeadlineTicker(20.0)  # a deadline every 50 ms
    ticker.done()
    taken = threading.Event()
    threading.Timer(0.01, taken.set).start()  # a wake-up with no tick run: the wait goes on
    try:
        assert ticker.sleep_unless_taken(taken)
        assert time.monotonic_ns() >= ticker.deadline_ns
    finally:
        ticker.close()
