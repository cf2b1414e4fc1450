"""The trace that summaries are computed from: joined on the master's ticks, one master run at a time."""

from __future__ import annotations

import numpy as np
import pytest

from common.messages import MasterState, SlaveTruth, envelope
from scenarios.report.summary import summarize
from scenarios.report.trace import TraceBuilder
from tests.conftest import paper

MS = 1_000_000


def _master(epoch: int, tick: int, at_ns: int, x_m: float) -> MasterState:
    return MasterState(**envelope(tick, at_ns, 0, epoch), position_m=x_m, velocity_m_per_s=0.0,
                       operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0, tick=tick)


def _truth(seq: int, at_ns: int, x_m: float) -> SlaveTruth:
    return SlaveTruth(**envelope(seq, at_ns, 0, "9"), environment_force_N=0.0,
                      slave_position_m=x_m, slave_velocity_m_per_s=0.0, instantaneous_estimate_N=0.0,
                      held_estimate_N=0.0, phase=2, estimate_error_N=0.0, tracking_error_m=0.0)


def test_a_restarted_master_is_traced_by_its_longest_run_only() -> None:
    builder = TraceBuilder()
    # The slave sits at 0.1 m throughout; the first master run (ticks 0-119) at 0.3 m, then after a
    # restart the second (ticks 0-149, later in time) at 0.2 m. The same tick numbers occur twice.
    for k in range(400):
        builder.write("teleop/p/slave/truth", _truth(k, k * MS, 0.1), k * MS)
    for k in range(120):
        builder.write("teleop/p/master/state", _master(1, k, k * MS, 0.3), k * MS)
    for k in range(150):
        builder.write("teleop/p/master/state", _master(2, k, (200 + k) * MS, 0.2), (200 + k) * MS)
    trace = builder.trace()
    assert trace.master_epochs == 2 and len(trace) == 150
    assert np.all(trace.master_position_m == 0.2)
    assert np.allclose(trace.master_position_m - trace.slave_position_m, 0.1)
    summary = summarize(trace, paper("duration_s=0.15"), "realtime")
    assert summary["master_restarts"] == 1 and summary["tracking_rmse_m"] == pytest.approx(0.1)


def test_a_stray_state_of_another_epoch_is_not_a_run() -> None:
    # A forged (or corrupt) master state with its own epoch, far from the real run, is recorded too.
    builder = TraceBuilder()
    for k in range(300):
        builder.write("teleop/p/slave/truth", _truth(k, k * MS, 0.1), k * MS)
        if k < 250:
            builder.write("teleop/p/master/state", _master(1, k, k * MS, 0.3), k * MS)
    builder.write("teleop/p/master/state", _master(666, 5, 260 * MS, 1000.0), 260 * MS)
    trace = builder.trace()
    assert trace.master_epochs == 1 and len(trace) == 250 and np.all(trace.master_position_m == 0.3)


def test_one_master_run_is_one_epoch() -> None:
    builder = TraceBuilder()
    for k in range(10):
        builder.write("teleop/p/slave/truth", _truth(k, k * MS, 0.0), k * MS)
        builder.write("teleop/p/master/state", _master(1, k, k * MS, 0.0), k * MS)
    trace = builder.trace()
    assert trace.master_epochs == 1 and len(trace) == 10
    assert summarize(trace, paper("duration_s=0.01"), "offline")["master_restarts"] == 0


@pytest.mark.parametrize("offset_ns", [0, MS // 2])
def test_the_slave_at_the_master_instants_is_its_sample_or_between_two(offset_ns: int) -> None:
    # The slave runs away: finite up to tick 5, then infinite. At the master's instants (the slave's own,
    # or halfway between two of its samples) a finite sample is itself and a half is the mean, up to
    # the last sample whose interval is finite: the run diverges where the slave does, not before.
    builder = TraceBuilder()
    for k in range(10):
        builder.write("teleop/p/slave/truth", _truth(k, k * MS, float(k) if k <= 5 else np.inf), k * MS)
    for k in range(9):
        builder.write("teleop/p/master/state", _master(1, k, k * MS + offset_ns, 0.0), k * MS)
    trace = builder.trace()
    expected = np.arange(9) + offset_ns / MS
    finite = 5 if offset_ns else 6
    assert np.array_equal(trace.slave_position_m[:finite], expected[:finite])
    assert not np.any(np.isfinite(trace.slave_position_m[finite:]))
