"""The slave's methods (controller.method) against closed forms: the disturbance observer, the force
sensor, and our cruise variants; and the switching method left as it was."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.config import Scenario
from common.controller import REFERENCE_RATE_PER_TICK
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.loop import LinearLoop
from slave_station.core import SlaveCore
from tests.conftest import paper

SINE = 'environment={kind="sine", amplitude_N=0.5, frequency_hz=1.0}'


def _run(scenario: Scenario):
    run = run_offline(scenario)
    return run.trace, summarize(run.trace, scenario, "offline")


def _constant(force_N: float) -> str:
    return f'environment={{kind="constant", force_N={force_N}}}'


# ---------------------------------------------------------------------------------------------------------
# The disturbance observer: F_hat = Q(s) (m_n s v_S - u), Q = g / (s + g)
# ---------------------------------------------------------------------------------------------------------


def test_dob_with_a_matched_mass_misses_a_sine_by_one_minus_q() -> None:
    # m s v_S - u = F_E exactly when m = m_n, so F_hat - F_E = (Q - 1) F_E whatever the slave does; in
    # steady state a sine of amplitude A leaves an error of amplitude |1 - Q(jw)| A = A w / |jw + g|.
    g, amplitude, w = 500.0, 0.5, 2.0 * math.pi
    scenario = paper("controller.method=dob", f"controller.dob_cutoff_rad_s={g}", SINE, "duration_s=3")
    trace, _ = _run(scenario)
    steady = (trace.time_s >= 1.0) & (trace.tick < scenario.ticks)  # two whole periods, e^{-500 t} gone
    rms = float(np.sqrt(np.mean(trace.estimate_error_N[steady] ** 2)))
    expected = amplitude * w / math.hypot(w, g) / math.sqrt(2.0)
    assert rms == pytest.approx(expected, rel=0.02)


def test_dob_with_a_matched_mass_converges_to_a_constant_force_as_exp_minus_g_t() -> None:
    # From zero, Q of a constant F is F (1 - e^{-g t}); the master's step moves the slave meanwhile.
    g, force = 50.0, 2.0
    scenario = paper("controller.method=dob", f"controller.dob_cutoff_rad_s={g}", _constant(force),
                     "duration_s=0.2")
    trace, _ = _run(scenario)
    assert np.max(np.abs(trace.slave_velocity_m_per_s)) > 0.1
    np.testing.assert_allclose(trace.held_estimate_N, force * (1.0 - np.exp(-g * trace.time_s)),
                               rtol=0, atol=1e-9)


def test_dob_with_a_mass_error_sees_m_n_minus_m_times_q_of_the_acceleration() -> None:
    # With F_E = 0, F_hat = Q(m_n s v_S - u) = (m_n - m) Q(s) x_S''. A slave pulled by the PD towards a
    # master held at X from rest, m x'' + K2 x' + K1 x = K1 X, has x'' = sum_i A_i l_i^2 e^{l_i t}, so
    # Q x'' = sum_i A_i l_i^2 g (e^{l_i t} - e^{-g t}) / (l_i + g).
    m, m_n, g, k1, k2, target = 2.0, 1.0, 100.0, 200.0, 10.0, 0.1
    scenario = paper("controller.method=dob", f"plant.slave_mass_kg={m}",
                     f"controller.dob_nominal_mass_kg={m_n}", f"controller.dob_cutoff_rad_s={g}",
                     f"controller.K1={k1}", f"controller.tracking_K2={k2}", 'environment={kind="none"}',
                     "duration_s=1")
    core = SlaveCore(scenario)
    estimates = []
    for _ in range(500):
        estimates.append(core.held_estimate_N)
        core.step(target, 0.0)
    t = np.arange(500) * scenario.tick_s
    l1, l2 = np.roots([m, k2, k1]).astype(complex)
    a1, a2 = -target * l2 / (l2 - l1), target * l1 / (l2 - l1)
    filtered = sum(a * lam**2 * g * (np.exp(lam * t) - np.exp(-g * t)) / (lam + g)
                   for a, lam in ((a1, l1), (a2, l2)))
    expected = (m_n - m) * filtered.real
    assert np.max(np.abs(expected)) > 1.0
    np.testing.assert_allclose(estimates, expected, rtol=0, atol=1e-9 * np.max(np.abs(expected)))


# ---------------------------------------------------------------------------------------------------------
# The force sensor
# ---------------------------------------------------------------------------------------------------------


def test_an_ideal_force_sensor_reads_the_force_at_every_tick_wall_included() -> None:
    environment = ('environment={kind="sum", terms=[{kind="sine", amplitude_N=0.5, frequency_hz=1.0}, '
                   '{kind="wall", position_m=0.2, stiffness_N_per_m=1000.0}]}')
    scenario = paper("controller.method=force_sensor", environment, "duration_s=2")
    trace, summary = _run(scenario)
    assert np.max(trace.slave_position_m) > 0.2  # the wall's force is part of what is read
    np.testing.assert_array_equal(trace.held_estimate_N, trace.environment_force_N)
    np.testing.assert_array_equal(trace.displayed_force_N, trace.environment_force_N)
    assert summary["estimate_rmse_N"] == 0.0 and summary["displayed_rmse_N"] == 0.0


def test_a_force_sensor_with_a_bandwidth_is_first_order() -> None:
    w, force = 50.0, 1.5
    scenario = paper("controller.method=force_sensor", f"controller.sensor_cutoff_rad_s={w}",
                     _constant(force), "duration_s=0.2")
    trace, _ = _run(scenario)
    np.testing.assert_allclose(trace.held_estimate_N, force * (1.0 - np.exp(-w * trace.time_s)),
                               rtol=0, atol=1e-12)


def test_a_noisy_force_sensor_errs_by_its_noise_level_and_its_seed_decides() -> None:
    sigma = 0.05
    scenario = paper("controller.method=force_sensor", f"controller.sensor_noise_N={sigma}", SINE)
    trace, summary = _run(scenario)
    errors = trace.estimate_error_N[1 : scenario.ticks]  # boundary 0 holds no reading yet
    n = errors.size
    # The RMS of n normal draws has a standard error of sigma / sqrt(2 n); their mean, sigma / sqrt(n).
    assert abs(float(np.sqrt(np.mean(errors**2))) - sigma) < 3.0 * sigma / math.sqrt(2 * n)
    assert abs(float(np.mean(errors))) < 3.0 * sigma / math.sqrt(n)
    assert summary["estimate_rmse_N"] == pytest.approx(sigma, rel=3.0 / math.sqrt(2 * n))
    again, _ = _run(scenario)
    other, _ = _run(paper("controller.method=force_sensor", f"controller.sensor_noise_N={sigma}", SINE,
                          "seed=1"))
    np.testing.assert_array_equal(again.held_estimate_N, trace.held_estimate_N)
    assert not np.array_equal(other.held_estimate_N, trace.held_estimate_N)


# ---------------------------------------------------------------------------------------------------------
# Cruise: phase 1 holds the slave at a velocity instead of stopping it
# ---------------------------------------------------------------------------------------------------------


def _accelerating_master(core: SlaveCore, ticks: int, accel: float, h: float):
    """Drive the core with a master sample x_M = a t^2 / 2, v_M = a t; yield (tick, v_S, c, F_bar) at each
    boundary before stepping."""
    for tick in range(ticks):
        state = core.drive.state
        yield tick, state[1], (state[2] if len(state) > 2 else math.nan), core.held_estimate_N
        t = tick * h
        core.step(0.5 * accel * t * t, accel * t)


def test_cruise_tick_memory_is_biased_by_the_mass_times_the_masters_acceleration() -> None:
    # Each phase-1 tick starts with K0 (v_S - v_M) - F_E stepped by -K0 a h and decays as e^{-x}, x = K0 h /
    # m, so the memory is F + e^{-n0 x} (K0 (v_S - v_M)(kT) - F) - K0 a h sum_{j=1}^{n0-1} e^{-j x}.
    force, k0, m, accel = 0.3, 2000.0, 2.0, 1.5
    scenario = paper("controller.method=cruise_tick", f"controller.K0={k0}", f"plant.slave_mass_kg={m}",
                     _constant(force), "duration_s=1")
    h, period, n0 = scenario.tick_s, scenario.period_ticks, scenario.estimation_ticks
    x = k0 * h / m
    core = SlaveCore(scenario)
    starts, checked = {}, 0
    for tick, v_s, _, held in _accelerating_master(core, 20 * period, accel, h):
        if tick % period == 0:
            starts[tick] = v_s
        if tick % period == n0:  # the memory taken at the end of phase 1
            start = tick - n0
            expected = (force + math.exp(-n0 * x) * (k0 * (starts[start] - accel * start * h) - force)
                        - k0 * accel * h * sum(math.exp(-j * x) for j in range(1, n0)))
            assert held == pytest.approx(expected, rel=1e-9, abs=1e-12)
            checked += 1
    assert checked == 20


@pytest.mark.parametrize(("K0", "master_kg"), [(5e3, 1.0), (1e4, 1.0), (5e3, 2.0), (3e3, 2.0), (2e3, 2.0)])
def test_cruise_tick_bias_takes_mass_off_the_master_and_more_than_it_has_is_unstable(K0, master_kg) -> None:
    # The master is shown F_E - m a x / (e^x - 1) with a its own acceleration (the slave follows it): a
    # mass m x / (e^x - 1) taken off the master. The loop is stable while the master keeps some.
    m = 3.0
    x = K0 * 1e-3 / m
    taken_kg = m * x / math.expm1(x)
    scenario = paper("controller.method=cruise_tick", f"controller.K0={K0}",
                     f"plant.master_mass_kg={master_kg}")
    with single_threaded_blas():
        rho = LinearLoop(scenario, slave_mass_kg=m).spectral_radius
    assert abs(taken_kg - master_kg) > 0.1, "a decisive case"
    assert (rho < 1.0) is (taken_kg < master_kg)


def test_cruise_memory_follows_eq3_from_the_velocity_error_to_the_held_reference() -> None:
    # The reference c is held over phase 1, so F_bar - F = e^{-K0 T0 / m} (K0 (v_S - c)(kT) - F): the
    # paper's eq. (3) with the slave still moving. c is the master's velocity, corrected by the position
    # error, as phase 2 ended.
    force, k0, m, accel = 0.3, 1000.0, 2.0, 1.5
    scenario = paper("controller.method=cruise", f"controller.K0={k0}", f"plant.slave_mass_kg={m}",
                     _constant(force), "duration_s=1")
    h, period, n0 = scenario.tick_s, scenario.period_ticks, scenario.estimation_ticks
    decay = math.exp(-k0 * n0 * h / m)
    core = SlaveCore(scenario)
    starts, checked, moving = {}, 0, 0.0
    for tick, v_s, c, held in _accelerating_master(core, 20 * period, accel, h):
        if tick % period == 0:
            starts[tick] = (v_s, c)
            moving = max(moving, abs(v_s))
        if tick % period == n0:
            v0, c0 = starts[tick - n0]
            assert held == pytest.approx(force + decay * (k0 * (v0 - c0) - force), rel=1e-9, abs=1e-12)
            checked += 1
    assert checked == 20 and moving > 0.1  # the slave was never stopped


def test_cruise_reference_ends_phase_2_on_the_masters_velocity_plus_the_position_correction() -> None:
    scenario = paper("controller.method=cruise", 'environment={kind="none"}', "duration_s=1")
    ctrl, h = scenario.controller, scenario.tick_s
    gain = ctrl.cruise_correction / ctrl.period_s
    core = SlaveCore(scenario)
    for tick in range(3 * scenario.period_ticks):  # phase 2 of the third period ends here
        core.step(0.02 + 0.3 * tick * h, 0.3)
    x_s, v_s, c = core.drive.state
    x_m = 0.02 + 0.3 * 3 * scenario.period_ticks * h
    # c follows its target with the filter's lag, (target rate) / beta, where the target is v_M + gain e.
    lag = gain * abs(0.3 - v_s) * h / REFERENCE_RATE_PER_TICK
    assert c == pytest.approx(0.3 + gain * (x_m - x_s), abs=2 * lag + 1e-9)


def test_cruise_keeps_the_switching_estimate_and_tracks_every_mass_in_millimetres() -> None:
    # The estimate error obeys the same eq. (3); the slave is never stopped, so it follows the master.
    for mass in (0.1, 10.0):
        _, switching = _run(paper(f"plant.slave_mass_kg={mass}", SINE, "duration_s=4"))
        _, cruise = _run(paper("controller.method=cruise", f"plant.slave_mass_kg={mass}", SINE,
                               "duration_s=4"))
        assert cruise["stable"] and switching["stable"]
        assert cruise["estimate_rmse_N"] == pytest.approx(switching["estimate_rmse_N"], rel=0.02)
        assert cruise["tracking_rmse_m"] < 0.003 < switching["tracking_rmse_m"]


# ---------------------------------------------------------------------------------------------------------
# Every method through the linear analysis, and the switching method unchanged
# ---------------------------------------------------------------------------------------------------------


# K0 T0 / m = 5 leaves cruise's memory a signal (e^-5); cruise_tick needs a faster observer to be stable
# (its bias, -m x_M'' x / (e^x - 1), takes mass off the master: at x = K0 h / m = 1.7 more than it has).
@pytest.mark.parametrize(("method", "K0"), [("cruise", 3e3), ("cruise_tick", 3e4), ("dob", 1e5),
                                            ("force_sensor", 1e5)])
def test_the_linear_loop_reproduces_an_offline_run_of_every_method(method: str, K0: float) -> None:
    c = 1e-3
    scenario = paper(f"controller.method={method}", f"controller.K0={K0}", "plant.slave_mass_kg=3",
                     "controller.sensor_cutoff_rad_s=80", "link.master_to_slave.delay_ms=2",
                     "link.slave_to_master.delay_ms=3", f'operator.reference={{kind="step", final_m={c}}}',
                     'environment={kind="none"}', "duration_s=0.3")
    trace = run_offline(scenario).trace
    with single_threaded_blas():
        loop = LinearLoop(scenario)
    state = loop.initial_state(master=(-c, 0.0, 0.0), slave=(-c, 0.0))
    for j in range(loop.master_to_slave_ticks):
        state[loop.index[f"x_M[k-{j + 1}]"]] = -c
    states = loop.propagate(state, len(trace) - 1)
    register = loop.law.registers[0]
    applied = np.array([loop.applied_row(k) @ s for k, s in enumerate(states)])
    for name, linear, simulated in (
            ("x_S", states[:, loop.index["x_S"]] + c, trace.slave_position_m),
            ("v_S", states[:, loop.index["v_S"]], trace.slave_velocity_m_per_s),
            (register, states[:, loop.index[register]], trace.held_estimate_N),
            ("applied", applied, trace.displayed_force_N)):
        scale = float(np.max(np.abs(simulated)))
        np.testing.assert_allclose(linear, simulated, rtol=0, atol=1e-9 * scale + 1e-15, err_msg=name)
    if method != "force_sensor":  # with F_E = 0 the sensor reads nothing; the others carry a signal
        assert np.max(np.abs(trace.held_estimate_N)) > 1e-4


def test_switching_ignores_the_other_methods_keys() -> None:
    plain = summarize(run_offline(paper("duration_s=2")).trace, paper("duration_s=2"), "offline")
    keys = ("controller.method=switching", "controller.dob_cutoff_rad_s=50", "controller.sensor_noise_N=1",
            "controller.sensor_cutoff_rad_s=10", "controller.tracking_K2=30",
            "controller.cruise_correction=0.3", "duration_s=2")
    other = summarize(run_offline(paper(*keys)).trace, paper(*keys), "offline")
    assert json.dumps(other) == json.dumps(plain) and plain["method"] == "switching"
