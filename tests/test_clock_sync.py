"""The clock offset estimate, and the watchdog's view of a clock that steps (the fault suite's clock step)."""

from __future__ import annotations

import pytest

from common.messages import MasterState, envelope
from runtime.clock_sync import STEP_TOLERANCE_NS, WINDOW, ClockSync
from runtime.latest_input import LatestInput

MS = 1_000_000


def exchange(clock: ClockSync, at_ns: int, peer_ahead_ns: int, out_ns: int, back_ns: int,
             hold_ns: int = 50_000) -> None:
    """One ping/pong with a peer whose clock reads ours + ``peer_ahead_ns``, over the given one-way delays."""
    t1 = at_ns
    t2 = t1 + out_ns + peer_ahead_ns
    t3 = t2 + hold_ns
    t4 = t3 - peer_ahead_ns + back_ns
    clock.add_exchange(t1, t2, t3, t4)


def test_the_offset_is_exact_for_symmetric_delays_and_within_half_the_round_trip_otherwise() -> None:
    clock = ClockSync()
    exchange(clock, 0, peer_ahead_ns=123 * MS, out_ns=300_000, back_ns=300_000)
    assert clock.estimate is not None
    assert clock.estimate.peer_ahead_ns == 123 * MS and clock.estimate.round_trip_ns == 600_000
    # Queueing on one leg: the estimate keeps the fastest exchange, the symmetric one.
    exchange(clock, 100 * MS, peer_ahead_ns=123 * MS, out_ns=5 * MS, back_ns=300_000)
    assert clock.estimate.peer_ahead_ns == 123 * MS


@pytest.mark.parametrize("step_ms", [-1000.0, -5.0, 5.0, 1000.0])
def test_a_stepped_clock_is_followed_at_the_next_exchange(step_ms: float) -> None:
    clock = ClockSync()
    for i in range(WINDOW // 2):
        exchange(clock, i * 100 * MS, peer_ahead_ns=7 * MS, out_ns=200_000, back_ns=200_000)
    step_ns = round(step_ms * MS)
    # Slower exchanges after the step: without step detection the old, faster ones would win for a
    # whole window.
    exchange(clock, 5000 * MS, peer_ahead_ns=7 * MS + step_ns, out_ns=400_000, back_ns=400_000)
    assert clock.estimate is not None and clock.estimate.peer_ahead_ns == 7 * MS + step_ns
    assert clock.steps == 1


def test_a_disagreement_beyond_the_round_trips_but_within_the_tolerance_is_not_a_step() -> None:
    # Two exchanges with 0.4 ms round trips may disagree by 0.4 ms; beyond that, up to the 1 ms tolerance,
    # it is drift; beyond the tolerance, a step.
    assert STEP_TOLERANCE_NS == MS
    clock = ClockSync()
    exchange(clock, 0, peer_ahead_ns=7 * MS, out_ns=200_000, back_ns=200_000)
    exchange(clock, 100 * MS, peer_ahead_ns=7 * MS + 900_000, out_ns=200_000, back_ns=200_000)
    assert clock.steps == 0
    exchange(clock, 200 * MS, peer_ahead_ns=7 * MS + 1_500_000, out_ns=200_000, back_ns=200_000)
    assert clock.steps == 1


def test_an_exchange_during_which_a_clock_stepped_back_is_ignored() -> None:
    clock = ClockSync()
    exchange(clock, 0, peer_ahead_ns=7 * MS, out_ns=200_000, back_ns=200_000)
    before = clock.estimate
    # Our clock stepped back by a second between the ping and the pong: a negative round trip.
    t1 = 100 * MS
    clock.add_exchange(t1, t1 + 7 * MS + 200_000, t1 + 7 * MS + 250_000, t1 - 1000 * MS)
    assert clock.estimate == before and clock.steps == 0


def test_a_clock_stepped_back_does_not_blind_the_watchdog() -> None:
    stream: LatestInput[MasterState] = LatestInput(200 * MS, 50 * MS, ClockSync(), max_seq_jump=500)
    sent = MasterState(**envelope(0, 10_000 * MS, 0, "1"), position_m=0.0, velocity_m_per_s=0.0,
                       operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0, tick=0)
    assert stream.offer(sent, 10_000 * MS) is None
    # One second back: the silence counts from the step, so the watchdog trips 50 ms later, not 1.05 s.
    assert stream.silent_for_ns(9_000 * MS) == 0
    assert stream.silent_for_ns(9_050 * MS) == 50 * MS
