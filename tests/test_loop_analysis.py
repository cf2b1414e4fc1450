"""The linear loop analysis (scenarios.stability) against the cores, long offline runs and physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import Scenario
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.cells import Evaluator
from scenarios.stability.gains import suggest_gains
from scenarios.stability.interval import analyse_interval
from scenarios.stability.loop import LinearLoop, delay_ticks
from scenarios.stability.margins import delay_margin
from tests.conftest import paper

#: A reference step this small keeps the operator's force (5000 N/m times the error) far from its 100 N
#: limit, so the offline runs stay in the linear region the analysis describes. With x_ref constant and
#: F_E = 0 the loop is translation invariant (the PD sees x_M - x_S, the observer and the tick mean only
#: velocities and displacements), so a step of c from rest is the homogeneous loop started at -c.
STEP_M = 1e-4


def linear_scenario(feedback: str, master_kg: float, slave_kg: float, K0: float, K2: float,
                    *extra: str) -> Scenario:
    """A scenario whose offline run is the homogeneous linear loop from x_M = x_S = -STEP_M."""
    return paper(
        f"controller.feedback={feedback}", f"plant.master_mass_kg={master_kg}",
        f"plant.slave_mass_kg={slave_kg}", f"controller.K0={K0}", f"controller.K2={K2}",
        f'operator.reference={{kind="step", final_m={STEP_M}}}', 'environment={kind="none"}',
        # "Diverged" means the deviation grew a hundredfold; F_H is then at most 50 N, still linear.
        f"limits.position_bound_m={100 * STEP_M}", *extra,
    )


def per_period_factor(scenario: Scenario, trace) -> float:
    """The simulated deviation's growth per period, fitted over the second half of the run."""
    deviation = np.maximum(np.abs(trace.master_position_m - STEP_M), np.abs(trace.slave_position_m - STEP_M))
    ticks = scenario.period_ticks
    periods = len(deviation) // ticks
    envelope = deviation[: periods * ticks].reshape(periods, ticks).max(axis=1)
    k = np.arange(periods)
    tail = slice(periods // 2, periods)
    return float(np.exp(np.polyfit(k[tail], np.log(envelope[tail]), 1)[0]))


# ---------------------------------------------------------------------------------------------------------
# The maps are the code's maps
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("feedback", "master_kg", "slave_kg", "K0", "K2", "delays"), [
    # K0 = 1e3 leaves the slave moving at the end of phase 1, so the memory carries a real signal.
    ("held", 1.0, 3.0, 1e3, 40.0, (0, 0)),
    ("held", 0.5, 3.0, 1e3, 5.0, (3, 2)),
    ("continuous", 0.7, 0.3, 1e5, 3.0, (0, 0)),
    ("continuous", 0.7, 0.3, 1e5, 3.0, (2, 5)),
])
def test_period_map_reproduces_an_offline_run(feedback, master_kg, slave_kg, K0, K2, delays) -> None:
    c = 1e-3
    tick_ms = 1.0
    scenario = paper(
        f"controller.feedback={feedback}", f"plant.master_mass_kg={master_kg}",
        f"plant.slave_mass_kg={slave_kg}", f"controller.K0={K0}", f"controller.K2={K2}", "duration_s=0.3",
        f'operator.reference={{kind="step", final_m={c}}}', 'environment={kind="none"}',
        f"link.master_to_slave.delay_ms={delays[0] * tick_ms}",
        f"link.slave_to_master.delay_ms={delays[1] * tick_ms}",
    )
    trace = run_offline(scenario).trace
    with single_threaded_blas():
        loop = LinearLoop(scenario)
    assert (loop.master_to_slave_ticks, loop.slave_to_master_ticks) == delays
    state = loop.initial_state(master=(-c, 0.0, 0.0), slave=(-c, 0.0))
    for j in range(loop.master_to_slave_ticks):
        state[loop.index[f"x_M[k-{j + 1}]"]] = -c  # before the first sample the slave tracks x = 0
    states = loop.propagate(state, len(trace) - 1)
    applied = np.array([loop.applied_row(k) @ s for k, s in enumerate(states)])
    pairs = {
        "x_M": (states[:, loop.index["x_M"]] + c, trace.master_position_m),
        "v_M": (states[:, loop.index["v_M"]], trace.master_velocity_m_per_s),
        "x_S": (states[:, loop.index["x_S"]] + c, trace.slave_position_m),
        "v_S": (states[:, loop.index["v_S"]], trace.slave_velocity_m_per_s),
        "F_bar": (states[:, loop.index["F_bar"]], trace.held_estimate_N),
        "applied": (applied, trace.displayed_force_N),
    }
    for name, (linear, simulated) in pairs.items():
        scale = float(np.max(np.abs(simulated)))
        np.testing.assert_allclose(linear, simulated, rtol=0, atol=1e-9 * scale + 1e-15, err_msg=name)
    if feedback == "held":
        assert np.max(np.abs(trace.held_estimate_N)) > 1e-3  # the memory path was exercised


def test_delay_is_counted_in_whole_ticks() -> None:
    assert delay_ticks(0.0, 1000.0) == 0
    assert delay_ticks(17.0, 1000.0) == 17
    # A message due between two boundaries is used at the next one.
    assert delay_ticks(17.2, 1000.0) == 18
    assert delay_ticks(0.4, 1000.0) == 1
    assert delay_ticks(10.0, 500.0) == 5


# ---------------------------------------------------------------------------------------------------------
# Agreement with long simulations
# ---------------------------------------------------------------------------------------------------------

#: (feedback, master kg, slave kg, K0, K2): four gain/mass pairs, each on both sides of its stability
#: boundary, chosen with |rho - 1| > 2.5e-3 so that 10 s decide. The held variant needs a slow observer
#: (K0 T0 / m of a few units) to be unstable at all: with the paper's K0 the memory carries nothing back.
AGREEMENT_CASES = [
    ("continuous", 0.1, 0.1, 1e5, 4.0), ("continuous", 0.1, 0.1, 1e5, 8.0),
    ("continuous", 1.0, 1.0, 1e5, 15.0), ("continuous", 1.0, 1.0, 1e5, 30.0),
    ("held", 1.0, 3.0, 1e3, 30.0), ("held", 1.0, 3.0, 1e3, 90.0),
    ("held", 1.0, 1.0, 300.0, 40.0), ("held", 1.0, 1.0, 300.0, 100.0),
]


@pytest.mark.parametrize(("feedback", "master_kg", "slave_kg", "K0", "K2"), AGREEMENT_CASES)
def test_spectral_radius_predicts_long_offline_runs(feedback, master_kg, slave_kg, K0, K2) -> None:
    scenario = linear_scenario(feedback, master_kg, slave_kg, K0, K2)
    with single_threaded_blas():
        rho = LinearLoop(scenario).spectral_radius
    assert abs(rho - 1.0) > 2.5e-3, "the case must be decisive"
    run = run_offline(scenario)
    summary = summarize(run.trace, scenario, "offline")
    # The verdict: a loop called unstable leaves the bound, one called stable does not.
    assert summary["stable"] == (rho < 1.0)
    if rho > 1.0:
        assert summary["diverged_at_s"] < scenario.duration_s
    else:
        assert summary["completed"]
    # And the rate: the simulated deviation grows or decays by rho per period.
    assert per_period_factor(scenario, run.trace) == pytest.approx(rho, abs=1.5e-3)


def test_both_feedback_variants_are_covered_on_both_sides() -> None:
    with single_threaded_blas():
        sides = {(case[0], LinearLoop(linear_scenario(*case)).spectral_radius < 1.0)
                 for case in AGREEMENT_CASES}
    assert sides == {("held", False), ("held", True), ("continuous", False), ("continuous", True)}


# ---------------------------------------------------------------------------------------------------------
# The design notes' claims, and physics
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("mass_kg", [0.1, 1.0, 10.0])
def test_held_is_stable_for_every_damping(mass_kg: float) -> None:
    with single_threaded_blas():
        for k2 in (0.0, 1.0, 10.0, 100.0, 1000.0):
            scenario = paper(f"plant.master_mass_kg={mass_kg}", f"plant.slave_mass_kg={mass_kg}",
                             f"controller.K2={k2}")
            assert LinearLoop(scenario).spectral_radius < 1.0


def test_continuous_linear_boundary_at_light_mass_lies_between_5_and_6() -> None:
    # Linearised, the boundary with m = 0.1 kg (both robots) is 5 ... 6 (docs/method.md's 5.4 N s/m).
    with single_threaded_blas():
        rho = {k2: LinearLoop(paper("controller.feedback=continuous", "plant.master_mass_kg=0.1",
                                    "plant.slave_mass_kg=0.1", f"controller.K2={k2}")).spectral_radius
               for k2 in (3.0, 5.0, 6.0)}
    assert rho[3.0] < 1.0 and rho[5.0] < 1.0 < rho[6.0]


def test_paper_step_saturates_the_operator_and_diverges_where_the_linear_loop_is_stable() -> None:
    # docs/method.md's "about 3" is what the paper's 0.25 m step shows: the operator saturates at
    # 100 N, its restoring action is lost, and the tick-mean spikes take over. The linear verdict does not
    # cover that (docs/stability.md says so).
    scenario = paper("controller.feedback=continuous", "plant.master_mass_kg=0.1", "plant.slave_mass_kg=0.1",
                     "controller.K2=4")
    with single_threaded_blas():
        assert LinearLoop(scenario).spectral_radius < 1.0
    summary = summarize(run_offline(scenario).trace, scenario, "offline")
    assert summary["stable"] is False


def test_the_slowest_mode_is_the_heavy_slave_creeping_after_the_master() -> None:
    # Each period the slave starts from rest (the brake stopped it), is pulled by K1 e for tau = T - T0,
    # covering K1 e tau^2 / (2 m), then coasts K1 e tau / K0 while the brake stops it again. The error
    # therefore shrinks by 1 - K1 tau^2 / (2 m) - K1 tau / K0 per period: docs/method.md's "heavy loads
    # track slowly". The operator-master pole (e^{-T/1 s}, H's zero at -1/s) is faster.
    scenario = paper()
    ctrl = scenario.controller
    tau = ctrl.period_s - ctrl.estimation_s
    with single_threaded_blas():
        rho = LinearLoop(scenario, slave_mass_kg=10.0).spectral_radius
    expected = 1.0 - ctrl.K1 * tau**2 / (2 * 10.0) - ctrl.K1 * tau / ctrl.K0
    assert 1.0 - rho == pytest.approx(1.0 - expected, rel=0.02)
    assert rho > math.exp(-ctrl.period_s / scenario.operator.lead_s)


# ---------------------------------------------------------------------------------------------------------
# The mass interval
# ---------------------------------------------------------------------------------------------------------


def test_remainder_bound_dominates_the_true_remainder_off_the_grid() -> None:
    rng = np.random.default_rng(5)
    cases = [(paper(), "held", (0, 0)), (paper(), "continuous", (0, 0)),
             (paper("controller.K0=1e3", "controller.K2=40"), "held", (0, 0)),
             (paper("plant.master_mass_kg=0.1", "controller.K2=3"), "continuous", (0, 0)),
             (paper(), "continuous", (4, 3))]
    with single_threaded_blas():
        for scenario, feedback, delays in cases:
            evaluator = Evaluator(scenario, feedback, delays)
            for mass in (0.1, 0.7, 10.0):
                point = evaluator.point(1.0 / mass)
                g = point.gamma
                for rel in (3e-3, 3e-2):
                    bound = point.remainder_bound(g * (1 - rel), g * (1 + rel))
                    for other in rng.uniform(g * (1 - rel), g * (1 + rel), 2):
                        m = evaluator.loop(1.0 / other).period_map
                        d = point.scale
                        m = (1.0 / d)[:, None] * m * d[None, :]
                        r = m - point.m_scaled_period - (other - g) * point.m_prime_scaled_period
                        l0 = point.factor0
                        r_metric = l0.T @ np.linalg.solve(l0.T, r.T).T
                        assert np.linalg.norm(r_metric, 2) <= bound, (feedback, mass, rel)


def test_paper_example_is_certified_and_the_bound_holds_between_grid_points() -> None:
    scenario = paper()
    result = analyse_interval(scenario, "held", grid=16)
    assert result.verdict == "certified"
    assert result.worst_mass_kg == pytest.approx(10.0)
    assert result.max_spectral_radius <= result.spectral_radius_bound < 1.0
    rng = np.random.default_rng(3)
    lyap = result.lyapunov
    with single_threaded_blas():
        for mass in np.exp(rng.uniform(math.log(0.1), math.log(10.0), 12)):
            m = LinearLoop(scenario, slave_mass_kg=mass).period_map
            assert np.max(np.abs(np.linalg.eigvals(m))) <= result.spectral_radius_bound
            if lyap.kind == "common" and lyap.covers_interval:
                d = lyap.scaling
                m = (1.0 / d)[:, None] * m * d[None, :]
                assert np.linalg.eigvalsh(m.T @ lyap.matrix @ m - lyap.matrix)[-1] < 0.0


def test_an_unstable_band_between_two_stable_grid_masses_is_found() -> None:
    # Held with a slow observer and K2 = 60: stable at 1 and 10 kg, unstable around 3-5 kg.
    scenario = paper("controller.K0=1e3", "controller.K2=60", "controller.mass_range_kg=[1.0, 10.0]")
    with single_threaded_blas():
        ends = [LinearLoop(scenario, slave_mass_kg=m).spectral_radius for m in (1.0, 10.0)]
    assert max(ends) < 1.0
    result = analyse_interval(scenario, grid=2)
    assert result.verdict == "unstable"
    assert 1.0 < result.worst_mass_kg < 10.0 and result.max_spectral_radius > 1.0
    assert result.lyapunov.kind == "none"


# ---------------------------------------------------------------------------------------------------------
# Delay margin
# ---------------------------------------------------------------------------------------------------------


def test_delay_margin_matches_offline_runs_just_below_and_above() -> None:
    base = ("continuous", 0.1, 0.1, 1e5, 3.5)
    scenario = linear_scenario(*base)
    margins = {d: delay_margin(scenario, d, max_ticks=40) for d in ("master_to_slave", "slave_to_master")}
    margin = margins["master_to_slave"].margin_ticks
    assert margin is not None and margin > 0
    # The master is time invariant, so a delay moves from one direction to the other by shifting its
    # clock: the two directions have the same spectrum.
    assert margins["slave_to_master"].margin_ticks == margin
    np.testing.assert_allclose(margins["slave_to_master"].spectral_radii,
                               margins["master_to_slave"].spectral_radii, rtol=1e-9)
    tick_ms = scenario.tick_s * 1e3
    runs = [("master_to_slave", margin, True), ("master_to_slave", margin + 1, False),
            ("slave_to_master", margin + 1, False)]
    for direction, ticks, stable in runs:
        delayed = linear_scenario(*base, f"link.{direction}.delay_ms={ticks * tick_ms}")
        run = run_offline(delayed)
        summary = summarize(run.trace, delayed, "offline")
        assert summary["stable"] is stable, (direction, ticks)
        factor = per_period_factor(delayed, run.trace)
        assert (factor < 1.0) is stable
        assert factor == pytest.approx(margins[direction].spectral_radii[ticks], abs=2e-3)


# ---------------------------------------------------------------------------------------------------------
# Gain suggestion
# ---------------------------------------------------------------------------------------------------------


def test_gain_suggestion_respects_the_actuator_limit_and_improves_the_margin() -> None:
    scenario = paper("plant.slave_force_limit_N=100")
    suggestion = suggest_gains(scenario, vary_k1=True, masses=5)
    span = 0.25
    assert suggestion.K1 * span <= 100.0 + 1e-9
    # The slow heavy-slave mode shrinks with K1 (1 - K1 tau^2 / 2m), so the margin widens.
    assert suggestion.margin > 1.2 * (1.0 - suggestion.current_worst_spectral_radius)
    assert suggestion.actuator_limit_N == 100.0
    assert scenario.controller.K1 == 200.0  # a suggestion, never applied


def _metric_norm(point, loop: LinearLoop) -> float:
    """||M(gamma)|| in the grid point's metric 0, the norm that cell_margin bounds."""
    scaled = (1.0 / point.scale)[:, None] * loop.period_map * point.scale[None, :]
    return float(np.linalg.norm(point.factor0.T @ scaled @ np.linalg.inv(point.factor0).T, 2))


@pytest.mark.parametrize(("feedback", "mass_kg", "width"), [("held", 0.5, 2.0), ("continuous", 0.1, 4.0)])
def test_the_cell_margin_bounds_the_period_maps_norm_only_with_its_remainder_term(
        feedback: str, mass_kg: float, width: float) -> None:
    # A cell from the grid mass to width times it, wide enough for the curvature in 1/m to matter.
    evaluator = Evaluator(paper(), feedback, (0, 0))
    gamma = 1.0 / mass_kg
    point = evaluator.point(gamma)
    low, high = gamma / width, gamma
    true = max(_metric_norm(point, evaluator.loop(1.0 / g)) for g in np.geomspace(low, high, 17)) - 1.0
    assert point.cell_margin(low, high) >= true
    # The first-order part alone, ||M_j + delta M'_j|| at the cell's ends, falls short of the true norm:
    # without the remainder term the bound would fail (for the continuous variant it would even certify a
    # cell on which the map does not contract in this metric).
    linear = max(float(np.linalg.norm(point.m_hat + (g - gamma) * point.m_prime_hat, 2)) for g in (low, high))
    assert linear - 1.0 < true
