"""A missed deadline is told by its cause: a late start, a long tick, or a garbage collection in it.

Each case checks the classification against the lateness the ticker measured, so that a busy machine
(which can make any wait late) changes which cause is expected, never whether the count is right.
"""

from __future__ import annotations

import gc
import time

from runtime.ticker import DeadlineTicker

RATE_HZ = 100.0  # 10 ms ticks: the stalls below are several of them
HALF_PERIOD_NS = 5_000_000


def missed(stall_before_s: float, stall_in_s: float, collect: bool = False) -> tuple[dict[str, int], int]:
    """One tick with stalls before and in it: the ticker's causes, and the lateness it measured."""
    ticker = DeadlineTicker(RATE_HZ, spin_us=0.0)
    try:
        time.sleep(stall_before_s)
        lateness = ticker.wait()
        if collect:
            gc.collect()
        time.sleep(stall_in_s)
        ticker.done()
        assert ticker.misses == 1
        return dict(ticker.miss_causes), lateness
    finally:
        ticker.close()


def test_a_tick_that_starts_late_is_a_late_start() -> None:
    causes, lateness = missed(0.05, 0.0)
    assert lateness > HALF_PERIOD_NS and causes == {"late_start": 1, "long_tick": 0, "gc": 0}


def test_a_tick_whose_work_outruns_the_period_is_a_long_tick() -> None:
    causes, lateness = missed(0.0, 0.03)
    expected = "late_start" if lateness > HALF_PERIOD_NS else "long_tick"
    assert causes[expected] == 1 and sum(causes.values()) == 1


def test_a_long_tick_with_a_collection_in_it_is_the_collectors() -> None:
    causes, lateness = missed(0.0, 0.03, collect=True)
    expected = "late_start" if lateness > HALF_PERIOD_NS else "gc"
    assert causes[expected] == 1 and sum(causes.values()) == 1


def test_the_ticker_stops_watching_the_collector_when_closed() -> None:
    before = len(gc.callbacks)
    DeadlineTicker(RATE_HZ).close()
    assert len(gc.callbacks) == before
