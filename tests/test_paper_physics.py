"""The switching controller against the paper's analysis and against physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import Scenario
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from slave_station.core import SlaveCore
from tests.conftest import identical_masses, paper

MASSES_KG = (0.1, 0.3, 1.0, 3.0, 10.0)


def _run(scenario: Scenario):
    run = run_offline(scenario)
    return run.trace, summarize(run.trace, scenario, "offline")


@pytest.mark.parametrize("mass_kg", MASSES_KG)
def test_remark3_constant_force_is_estimated_exactly(mass_kg: float) -> None:
    force_N = 2.0
    scenario = paper(*identical_masses(mass_kg), "duration_s=1.0",
                     f'environment={{kind="constant", force_N={force_N}}}')
    trace, _ = _run(scenario)
    second_cycle = trace.time_s >= scenario.controller.period_s
    np.testing.assert_allclose(trace.held_estimate_N[second_cycle], force_N, rtol=1e-6)
    np.testing.assert_allclose(trace.displayed_force_N[second_cycle], force_N, rtol=1e-6)


@pytest.mark.parametrize("mass_kg", (0.1, 1.0, 10.0))
def test_eq3_estimate_error_decays_with_rate_K0_over_m(mass_kg: float) -> None:
    # Sample phase 1 far faster than its time constant m / K0 (a tick of m / K0 / 20).
    k0 = 1e5
    rate_hz = 20 * k0 / mass_kg
    force_N = 0.7
    scenario = paper(*identical_masses(mass_kg), f"timing.rate_hz={rate_hz}", "duration_s=0.02",
                     f'environment={{kind="constant", force_N={force_N}}}')
    slave = SlaveCore(scenario)
    period, estimation = scenario.period_ticks, scenario.estimation_ticks
    # Cycle 0 ends with the slave moving towards a master held at 0.1 m; cycle 1's phase 1 then starts
    # with a large estimate error K0 v_S - F_E.
    for _ in range(period):
        slave.step(0.1, 0.0)
    times, errors = [], []
    for tick in range(estimation):
        errors.append(slave.instantaneous_estimate_N - force_N)
        times.append(tick / rate_hz)
        slave.step(0.1, 0.0)
    times, errors = np.array(times), np.abs(np.array(errors))
    # Fit over the first five time constants, where the error is far above rounding.
    window = times < 5 * mass_kg / k0
    assert errors[0] > 1e3 * force_N * 1e-9
    slope = np.polyfit(times[window], np.log(errors[window]), 1)[0]
    assert -slope == pytest.approx(k0 / mass_kg, rel=0.01)


def test_at_rest_everything_stays_exactly_at_rest() -> None:
    scenario = paper('operator.reference={kind="step", final_m=0.0}', 'environment={kind="none"}',
                     "duration_s=2.0")
    trace, summary = _run(scenario)
    for name in ("master_position_m", "master_velocity_m_per_s", "slave_position_m", "slave_velocity_m_per_s",
                 "held_estimate_N", "displayed_force_N", "operator_force_N", "environment_force_N"):
        assert np.all(getattr(trace, name) == 0.0), name
    assert summary["tracking_max_abs_m"] == 0.0


@pytest.mark.parametrize("mass_kg", (0.1, 1.0, 10.0))
@pytest.mark.parametrize("k2", (0.0, 1.0, 10.0, 100.0))
def test_held_feedback_is_stable(mass_kg: float, k2: float) -> None:
    scenario = paper(*identical_masses(mass_kg), f"controller.K2={k2}")
    _trace, summary = _run(scenario)
    assert summary["stable"] and summary["completed"]
    # Stable here means more than bounded: the master settles near the operator's target, whatever the
    # slave does (the operator's DC gain is Kd, so the displayed force of at most 0.5 N moves it < 1 mm).
    assert abs(summary["final_master_position_m"] - 0.25) < 0.5 / 500 + 1e-3


def test_continuous_feedback_diverges_for_light_mass_and_high_k2() -> None:
    scenario = paper(*identical_masses(0.1), "controller.K2=10", "controller.feedback=continuous")
    _, summary = _run(scenario)
    assert summary["stable"] is False
    assert summary["diverged_at_s"] is not None and summary["diverged_at_s"] < scenario.duration_s


def test_held_estimate_lags_the_true_force_by_at_most_one_period() -> None:
    # Eq. (8): between updates the estimate error grows by the change of F_E, at most max|dF_E/dt| T.
    scenario = paper()
    _trace, summary = _run(scenario)
    bound = 0.5 * 2 * math.pi * 1.0 * scenario.controller.period_s
    assert summary["estimate_max_abs_N"] <= bound
    # ... and it is not trivially small: it is the zero-order-hold lag of a 1 Hz sine.
    assert summary["estimate_max_abs_N"] > 0.5 * bound


def test_slave_pushed_into_a_wall_settles_where_forces_balance() -> None:
    scenario = paper(*identical_masses(0.1), "duration_s=6.0",
                     'environment={kind="wall", position_m=0.2, stiffness_N_per_m=1000, damping_Ns_per_m=5}')
    trace, summary = _run(scenario)
    assert summary["stable"]
    # Springs in series: operator (DC gain Kd), PD (K1) and wall (k) share one force F.
    kd, k1, k, x_ref, wall = 500.0, 200.0, 1000.0, 0.25, 0.2
    penetration = (x_ref - wall) / (1 + k * (1 / kd + 1 / k1))
    wall_force = -k * penetration
    end = trace.time_s > trace.time_s[-1] - 0.2
    x_s = trace.slave_position_m[end]
    assert np.all(np.abs(trace.slave_velocity_m_per_s[end]) < 1e-3)
    # Phase 1 lets the wall push the slave out at F/K0 for T0 each period, which phase 2 must undo: a
    # relative offset of order 2 m T0 / (K0 (T - T0)^2) = 4e-4 of the PD force, well inside 1 %.
    assert np.mean(x_s) == pytest.approx(wall + penetration, rel=1e-3)
    assert np.mean(trace.master_position_m[end]) == pytest.approx(x_ref + wall_force / kd, rel=1e-3)
    np.testing.assert_allclose(trace.held_estimate_N[end], wall_force, rtol=0.01)
    np.testing.assert_allclose(trace.held_estimate_N[end], trace.environment_force_N[end], rtol=0.01)


def test_fixed_delay_is_seen_by_the_link_statistics() -> None:
    scenario = paper("link.master_to_slave.delay_ms=20", "link.slave_to_master.delay_ms=5", "duration_s=1")
    _, summary = _run(scenario)
    assert summary["link"]["master_to_slave"]["latency_ms"] == {"p50": 20.0, "p99": 20.0, "max": 20.0}
    assert summary["link"]["slave_to_master"]["latency_ms"]["max"] == 5.0
    # Messages sent in the last 20 ms are still in flight when the run ends.
    assert summary["link"]["master_to_slave"]["delivered"] == summary["link"]["master_to_slave"]["sent"] - 20
