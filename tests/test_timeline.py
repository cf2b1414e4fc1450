"""The Unix times a recording gives a real-time run's messages (scenarios.recording.timeline)."""

from __future__ import annotations

from common.messages import MasterState, Rejections, SlaveFeedback, Status, Time, envelope
from scenarios.recording.timeline import AGREEMENT_TOLERANCE_NS, ReceiptTimeline

MS = 1_000_000
#: The master's clocks: its wall clock is its monotonic clock plus this.
MASTER_WALL_MINUS_MONO_NS = 1_700_000_000 * 10**9


def _state(mono_ns: int) -> MasterState:
    return MasterState(**envelope(0, mono_ns, mono_ns + MASTER_WALL_MINUS_MONO_NS), position_m=0.0,
                       velocity_m_per_s=0.0, operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0)


def _feedback(mono_ns: int, wall_ns: int) -> SlaveFeedback:
    return SlaveFeedback(**envelope(0, mono_ns, wall_ns), held_estimate_N=0.0, display_force_N=0.0, phase=1,
                         cycle=0, slave_position_m=0.0, master_seq=-1, master_mono=Time(0, 0))


def _master_status(slave_ahead_ns: int, round_trip_ns: int, mono_ns: int) -> Status:
    return Status(**envelope(0, mono_ns, mono_ns + MASTER_WALL_MINUS_MONO_NS), station="master",
                  state="running", sched_fifo=False, ticks=0, deadline_misses=0, lateness_p50_us=0.0,
                  lateness_p99_us=0.0, lateness_max_us=0.0, lateness_histogram=[], accepted=0,
                  rejected=Rejections(), latency_p50_ms=0.0, latency_p99_ms=0.0,
                  clock_offset=Time.from_ns(slave_ahead_ns), round_trip=Time.from_ns(round_trip_ns),
                  peer_epoch="0", transitions=[])


def _slave_publish_time(slave_mono_ahead_ns: int, slave_wall_error_ns: int, round_trip_ns: int) -> int:
    """The publish time given to a slave message sent when the master's monotonic clock read 10 s."""
    timeline = ReceiptTimeline(wall_minus_mono_ns=0)
    timeline.publish_time_ns("teleop/p/master/state", _state(10 * 10**9))
    timeline.publish_time_ns("teleop/p/master/status", _master_status(slave_mono_ahead_ns, round_trip_ns,
                                                                      10 * 10**9))
    slave_mono_ns = 10 * 10**9 + slave_mono_ahead_ns
    true_wall_ns = 10 * 10**9 + MASTER_WALL_MINUS_MONO_NS
    return timeline.publish_time_ns("teleop/p/slave/feedback",
                                    _feedback(slave_mono_ns, true_wall_ns + slave_wall_error_ns))


def test_a_slave_wall_clock_an_hour_ahead_is_put_on_the_master_s() -> None:
    true_wall_ns = 10 * 10**9 + MASTER_WALL_MINUS_MONO_NS
    # The slave's monotonic clock is 5 days ahead (it booted earlier) and its wall clock an hour fast.
    assert _slave_publish_time(5 * 86_400 * 10**9, 3_600 * 10**9, 2 * MS) == true_wall_ns


def test_wall_clocks_that_agree_within_the_estimate_s_uncertainty_are_left_alone() -> None:
    true_wall_ns = 10 * 10**9 + MASTER_WALL_MINUS_MONO_NS
    # 1.5 ms off with a 2 ms round trip: within half the round trip plus the tolerance.
    off_ns = MS + AGREEMENT_TOLERANCE_NS // 2
    assert _slave_publish_time(7 * 10**9, off_ns, 2 * MS) == true_wall_ns + off_ns
    # The same disagreement measured with a 0.2 ms round trip is more than the estimate's uncertainty.
    off_ns = AGREEMENT_TOLERANCE_NS + MS
    assert _slave_publish_time(7 * 10**9, off_ns, MS // 5) == true_wall_ns


def test_a_master_s_message_keeps_its_own_wall_clock_and_the_log_time_is_the_recorder_s() -> None:
    timeline = ReceiptTimeline(wall_minus_mono_ns=123)
    assert timeline.publish_time_ns("teleop/p/master/state", _state(5)) == 5 + MASTER_WALL_MINUS_MONO_NS
    assert timeline.log_time_ns(1000) == 1123
