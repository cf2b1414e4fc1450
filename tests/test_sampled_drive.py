"""The sampled drive: convergence to the ideal drive, the sampled brake's stability limit, the encoder's
bounds on the estimate, the computation delay, and bad input."""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys

import msgspec
import numpy as np
import pytest

from common.control_law import ESTIMATION
from common.controller import control_law
from common.phase_fit import PhaseFit
from common.scenario_file import ConfigError, load_scenario
from scenarios.stability.interval import analyse_interval
from scenarios.stability.loop import LinearLoop, with_changes
from scenarios.stability.sampled import encoder_bounds, largest_stable_K0, lowest_stable_rate
from scenarios.stability.sensitivity import SampledMassSensitivity
from scenarios.stability.slave_model import slave_model
from slave_station.core import SlaveCore
from slave_station.drive import ForceLaw
from slave_station.robot import SimulatedRobot
from slave_station.sampled_drive import SampledDrive
from tests.conftest import PAPER, ROOT

CLI = [sys.executable, "-m", "scenarios.cli"]

#: A slave at rest under a constant push, tracking a master at rest: the estimate's truth is 1 N.
PUSH_N = 1.0
CONSTANT = ROOT / "scenarios" / "constant_force.toml"
AT_REST = [f"environment.force_N={PUSH_N}", "controller.K0=1000", "plant.slave_mass_kg=0.1"]


def at_rest(*overrides: str):
    return load_scenario(CONSTANT, [*AT_REST, *overrides])


def simulate(scenario, ticks: int) -> tuple[np.ndarray, np.ndarray]:
    """The slave core alone, tracking a master held at 0: x_S and the held estimate at every boundary."""
    core = SlaveCore(scenario)
    positions, estimates = [], []
    for _ in range(ticks):
        core.step(0.0, 0.0)
        positions.append(core.state[0])
        estimates.append(core.held_estimate_N)
    return np.array(positions), np.array(estimates)


def memories(scenario, periods: int) -> np.ndarray:
    """The memory F_bar after each period's phase 1, from the second period on."""
    _, estimates = simulate(scenario, periods * scenario.period_ticks)
    ends = np.arange(1, periods) * scenario.period_ticks + scenario.estimation_ticks - 1
    return estimates[ends]


def test_the_sampled_loop_converges_to_the_ideal_one_at_first_order() -> None:
    # A zero-order hold and a backward difference are first-order in h_d: doubling the rate halves the gap.
    ideal_x, ideal_f = simulate(at_rest(), 60)
    gaps = []
    for rate_hz in (25_000, 50_000, 100_000, 200_000):
        x, f = simulate(at_rest("drive.kind=sampled", f"drive.rate_hz={rate_hz}"), 60)
        gaps.append(np.max(np.abs(x - ideal_x)))
        # A constant push: both brakes settle to v = F_E / K0, and both memories to F_E exactly.
        assert np.max(np.abs(f[-20:] - ideal_f[-20:])) < 1e-9 * PUSH_N
    ratios = [a / b for a, b in itertools.pairwise(gaps)]
    assert all(1.8 < r < 2.2 for r in ratios), (gaps, ratios)


def test_a_fast_drive_gives_the_ideal_loop_spectral_radius() -> None:
    ideal = LinearLoop(load_scenario(PAPER, ["plant.slave_mass_kg=0.1"])).spectral_radius
    fast = LinearLoop(load_scenario(PAPER, ["plant.slave_mass_kg=0.1", "drive.kind=sampled",
                                            "drive.rate_hz=1000000"])).spectral_radius
    assert abs(fast - ideal) < 1e-6


def test_the_paper_gain_on_a_1_kHz_drive_diverges_and_certify_names_the_rate_it_needs(tmp_path) -> None:
    sets = ["--set", "drive.kind=sampled", "--set", "drive.rate_hz=1000", "--set", "plant.slave_mass_kg=0.1"]
    ran = subprocess.run([*CLI, "run", str(PAPER), "--mode", "offline", "--out", str(tmp_path / "r"),
                          "--set", "duration_s=0.5", *sets], cwd=ROOT, capture_output=True, text=True,
                         timeout=300)
    assert ran.returncode == 1, ran.stderr
    assert json.loads((tmp_path / "r" / "summary.json").read_text())["stable"] is False
    report = tmp_path / "certify.json"
    certified = subprocess.run([*CLI, "certify", str(PAPER), "--quiet", "--json", str(report), *sets],
                               cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert certified.returncode == 1, certified.stderr
    doc = json.loads(report.read_text())
    assert doc["stable"] is False
    # The sampled brake u = -K0 (x_j - x_j-1) / h_d is stable for K0 h_d / m < 2: 500 kHz at 0.1 kg.
    assert 450e3 <= doc["lowest_stable_rate_hz"] <= 550e3
    assert 180.0 <= doc["largest_stable_K0_Ns_per_m"] <= 220.0


def _grows(scenario, periods: int = 60) -> bool:
    """Whether the loop amplifies a perturbation over the periods (it is unstable).

    A constant push excites only some of the loop's modes, so the unstable one is seeded by a tiny noise
    on the readings: what the noise adds to the motion stays of its size in a stable loop and grows
    period after period in an unstable one.
    """
    noisy = msgspec.structs.replace(scenario, drive=msgspec.structs.replace(scenario.drive,
                                                                             position_noise_m=1e-12))
    ticks = periods * scenario.period_ticks
    added = np.abs(simulate(noisy, ticks)[0] - simulate(scenario, ticks)[0])
    p = scenario.period_ticks
    early, late = np.max(added[5 * p : 15 * p]), np.max(added[-10 * p :])
    return bool(late > 100.0 * early)


def test_the_lowest_stable_rate_that_certify_finds_agrees_with_runs_on_both_sides() -> None:
    scenario = at_rest("drive.kind=sampled", "drive.rate_hz=20000", "controller.mass_range_kg=[0.1, 0.1]")
    rate = lowest_stable_rate(scenario, [0.1])
    assert rate is not None and 0.8 < rate / (1000 / (2 * 0.1)) < 1.2  # K0 h_d / m < 2: K0 / (2 m)
    samples = round(rate / 1000.0)
    stable = at_rest("drive.kind=sampled", f"drive.rate_hz={samples * 1000}")
    unstable = at_rest("drive.kind=sampled", f"drive.rate_hz={(samples - 1) * 1000}")
    assert not _grows(stable)
    assert _grows(unstable)


def test_a_computation_delay_lowers_the_stable_gain_as_the_analysis_says() -> None:
    # With one sample of delay the brake's characteristic polynomial is z^3 - z^2 + (k/2) z + k/2,
    # k = K0 h / m: Jury's test gives k < 2 (sqrt 2 - 1) = 0.83, against k < 2 without the delay.
    base = ["drive.kind=sampled", "drive.rate_hz=10000", "controller.mass_range_kg=[0.1, 0.1]"]
    plain = largest_stable_K0(at_rest(*base), [0.1])
    delayed = largest_stable_K0(at_rest(*base, "drive.computation_delay_samples=1"), [0.1])
    assert plain is not None and delayed is not None
    assert 0.85 * 2.0 < plain * 1e-4 / 0.1 <= 2.0
    assert 0.85 * 2 * (math.sqrt(2) - 1) < delayed * 1e-4 / 0.1 <= 2 * (math.sqrt(2) - 1)
    # Runs on both sides of the delayed boundary.
    assert not _grows(at_rest(*base, "drive.computation_delay_samples=1", f"controller.K0={0.9 * delayed}"))
    assert _grows(at_rest(*base, "drive.computation_delay_samples=1", f"controller.K0={1.15 * delayed}"))


@pytest.mark.parametrize("resolution_m", [1e-6, 1e-7])
def test_a_constant_force_is_estimated_within_the_quantisation_bound(resolution_m: float) -> None:
    scenario = at_rest("drive.kind=sampled", "drive.rate_hz=20000",
                       f"drive.encoder_resolution_m={resolution_m}", "controller.mass_range_kg=[0.1, 0.1]")
    bound = encoder_bounds(scenario, [0.1])["quantisation_bound_N"]
    errors = np.abs(memories(scenario, 60) - PUSH_N)
    assert np.max(errors) <= bound
    # The bound is of the size of what quantisation does: a tenth of it is exceeded.
    assert np.max(errors) > 0.1 * bound, (np.max(errors), bound)


def test_position_noise_gives_the_predicted_rms_error_of_the_estimate() -> None:
    sigma_m = 1e-7
    scenario = at_rest("drive.kind=sampled", "drive.rate_hz=20000", f"drive.position_noise_m={sigma_m}",
                       "controller.mass_range_kg=[0.1, 0.1]", "seed=7")
    predicted = encoder_bounds(scenario, [0.1])["noise_rms_N"]
    errors = memories(scenario, 400) - PUSH_N
    measured = float(np.sqrt(np.mean(errors**2)))
    # The memories of successive periods are all but independent (phase 1 forgets in K0 T0 / m = 50 time
    # constants), so the mean square's standard error is sqrt(2 / n) of it, the RMS's half of that.
    standard_error = predicted / math.sqrt(2 * len(errors))
    assert abs(measured - predicted) < 3 * standard_error, (measured, predicted)


def test_noise_is_seeded() -> None:
    base = ["drive.kind=sampled", "drive.rate_hz=5000", "drive.position_noise_m=1e-6"]
    first = memories(at_rest(*base, "seed=1"), 5)
    assert np.array_equal(first, memories(at_rest(*base, "seed=1"), 5))
    assert not np.array_equal(first, memories(at_rest(*base, "seed=2"), 5))


@pytest.mark.parametrize(("overrides", "key", "reason"), [
    (["drive.kind=sampled", "drive.rate_hz=1500"], "drive.rate_hz", "not a whole multiple"),
    (["drive.kind=sampled", "drive.rate_hz=2000000"], "drive.rate_hz", "at most 1000"),
    (["drive.kind=sampled", "drive.encoder_resolution_m=-1e-6"], "drive.encoder_resolution_m", ">= 0"),
    (["drive.kind=sampled", "drive.position_noise_m=-1"], "drive.position_noise_m", ">= 0"),
    (["drive.kind=sampled", "drive.velocity_filter_hz=600"], "drive.velocity_filter_hz", "Nyquist"),
    (["drive.kind=sampled", "drive.computation_delay_samples=2"], "drive.computation_delay_samples", ""),
    (["drive.encoder_resolution_m=1e-6"], "drive.encoder_resolution_m", "sampled drive only"),
    (["drive.kind=continuous"], "drive.kind", ""),
    (["drive.kind=sampled", "drive.rate_hz=1e300"], "drive.rate_hz", "1e+297 samples a tick"),
    (["drive.kind=sampled", "drive.computation_delay_samples=1"], "safety.hold_damping_Ns_per_m",
     "82.84 N·s/m"),  # 2 (sqrt 2 - 1) m_min / h_d for the hold's 89 N s/m at 1 kHz
    (["drive.kind=sampled", "controller.method=switching_fit", "controller.estimation_s=0.004"],
     "controller.estimation_s", "at least 5"),
])
def test_bad_drive_settings_name_the_key_and_the_reason(overrides, key, reason) -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(PAPER, overrides)
    assert raised.value.key == key, raised.value
    assert reason in raised.value.reason, raised.value.reason


def test_bad_drive_settings_exit_2_from_the_command_line(tmp_path) -> None:
    done = subprocess.run([*CLI, "run", str(PAPER), "--mode", "offline", "--out", str(tmp_path),
                           "--set", "drive.kind=sampled", "--set", "drive.rate_hz=1500"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "drive.rate_hz" in done.stderr and "whole multiple" in done.stderr
    assert "Traceback" not in done.stderr


def test_the_deployment_study_prints_its_table_and_draws_its_figure(tmp_path) -> None:
    figure = tmp_path / "study.png"
    done = subprocess.run([sys.executable, "-m", "benchmarks.drive_study", "--duration-s", "0.1", "--rates",
                           "20000", "--encoders", "1e-6", "--jobs", "1", "--out", str(figure)],
                          cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith("| 20 kHz")]
    assert [row.split("|")[3].strip() for row in rows] == ["switching", "switching_fit"]
    assert figure.stat().st_size > 0


def _braked_trajectory(mass_kg: float, force_N: float, k0: float, samples: int, sample_s: float,
                       v0: float) -> tuple[list[float], list[float]]:
    """A joint under F_E and a sampled brake u_j = -K0 (x_j - x_j-1) / h, held exactly: readings, forces."""
    x, v, previous = 0.0, v0, -v0 * sample_s
    readings, forces = [], []
    for _ in range(samples):
        u = -k0 * (x - previous) / sample_s
        readings.append(x)
        forces.append(u)
        acceleration = (force_N + u) / mass_kg
        previous, x, v = x, x + v * sample_s + 0.5 * acceleration * sample_s**2, v + acceleration * sample_s
    return [*readings, x], forces


@pytest.mark.parametrize("mass_kg", [0.1, 1.0, 10.0])
def test_the_phase_fit_recovers_the_force_and_the_mass_of_an_unconverged_brake(mass_kg: float) -> None:
    # At 10 kg K0 T0 / m = 0.5: the brake is far from converged, and the paper's estimate K0 v is not F_E.
    readings, forces = _braked_trajectory(mass_kg, 1.5, 1000.0, 50, 1e-4, v0=0.02)
    fit = PhaseFit(1e-4, (0.1, 10.0))
    for y, u in zip(readings[:-1], forces, strict=True):
        fit.sample(y, u)
    assert fit.fit(readings[-1]) == pytest.approx(1.5, rel=1e-7)
    if mass_kg > 0.1:  # a light load has converged to a straight line, which does not tell its mass
        assert fit.mass_kg == pytest.approx(mass_kg, rel=1e-6)


def test_the_phase_fit_of_a_straight_line_gives_the_force_whatever_the_mass() -> None:
    # Braked to its final velocity F_E / K0 the joint moves on a line, and u = -F_E: only a = b F_E is seen.
    fit = PhaseFit(1e-4, (0.1, 10.0))
    for j in range(40):
        fit.sample(j * 1e-4 * 2.0 / 1000.0, -2.0)
    assert fit.fit(40 * 1e-4 * 2.0 / 1000.0) == pytest.approx(2.0, rel=1e-9)


def test_switching_fit_estimates_a_heavy_load_where_the_paper_estimate_has_not_converged() -> None:
    base = ["drive.kind=sampled", "drive.rate_hz=10000", "plant.slave_mass_kg=10", "controller.K0=1000"]
    plain = memories(at_rest(*base), 8)[-1]
    fitted = memories(at_rest(*base, "controller.method=switching_fit"), 8)[-1]
    # K0 T0 / m = 0.5: the brake leaves exp(-0.5) = 61 % of its initial error in the paper's estimate,
    # which the slow PD (sqrt(K1 / m) = 4.5 rad/s) leaves large; the fit does not need the brake to converge.
    assert abs(plain - PUSH_N) > 0.3 * PUSH_N
    assert fitted == pytest.approx(PUSH_N, rel=1e-3)


def test_switching_fit_needs_a_sampled_drive() -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(PAPER, ["controller.method=switching_fit"])
    assert raised.value.key == "controller.method" and "sampled drive" in raised.value.reason


def test_certify_refuses_switching_fit_and_says_what_to_certify() -> None:
    done = subprocess.run([*CLI, "certify", str(PAPER), "--quiet", "--set", "controller.method=switching_fit",
                           "--set", "drive.kind=sampled", "--set", "drive.rate_hz=10000"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "least-squares fit" in done.stderr and "'switching'" in done.stderr


@pytest.mark.parametrize("overrides", [
    [],
    ["environment={kind = \"step\", force_N = 1.0, at_s = 0.103}", "controller.method=switching_fit"],
    ["environment={kind = \"step\", force_N = 1.0, at_s = 0.1000000051}"],
    ["controller.method=cruise"],
    ["drive.computation_delay_samples=1", "drive.velocity_filter_hz=2000"],
    ["plant.slave_force_limit_N=0.3", "drive.position_noise_m=1e-7"],
    ["plant.slave_viscous_friction_Ns_per_m=2", "plant.slave_gravity_N=0.5"],
], ids=["switching", "fit_with_a_step_force", "step_force_a_hair_into_a_tick", "cruise", "delay_and_filter",
        "saturated_and_noisy", "viscous_and_weight"])
def test_the_compiled_ticks_agree_with_the_sample_by_sample_drive(overrides) -> None:
    # The compiled loop takes each sample's F_t from the tick's cubic, the other path from the sample's
    # own: for the paper's 1 Hz sine the two agree far below anything physical.
    scenario = load_scenario(PAPER, ["drive.kind=sampled", "drive.rate_hz=20000", "controller.K0=1000",
                                     *overrides])
    law = control_law(scenario)
    laws = {mode: ForceLaw(law.control(mode), scenario.plant.slave_force_limit_N) for mode in law.modes}
    fits = [PhaseFit(scenario.drive.sample_s, scenario.controller.mass_range_kg) for _ in range(2)]
    compiled = SampledDrive(scenario, laws, phase_fit=fits[0])
    stepped = SampledDrive(scenario, laws, robot=SimulatedRobot(scenario), phase_fit=fits[1])
    assert compiled._compiled is not None and stepped._compiled is None
    for tick in range(300):
        master = (0.25 * (1.0 - math.exp(-tick / 100.0)), 2.5e-3 * math.exp(-tick / 100.0) * 1e3 / 100.0)
        for drive in (compiled, stepped):
            drive.advance(tick, law.mode(tick), *master)
        for a, b in zip(compiled.state + compiled.sensed_state, stepped.state + stepped.sensed_state,
                        strict=True):
            assert a == pytest.approx(b, rel=1e-9, abs=1e-12)
        if law.mode(tick) == ESTIMATION:  # both fits have seen the same samples
            assert fits[0].fit(compiled.sensed_state[0]) == pytest.approx(
                fits[1].fit(stepped.sensed_state[0]), rel=1e-7, abs=1e-9)


def test_the_sampled_tick_derivative_in_the_mass_and_its_second_derivative_bound() -> None:
    scenario = load_scenario(PAPER, ["drive.kind=sampled", "drive.rate_hz=10000", "controller.K0=1000"])
    law = control_law(scenario)
    step = 1e-6

    def blocks(gamma: float) -> dict[int, np.ndarray]:
        return slave_model(with_changes(scenario, slave_mass_kg=1.0 / gamma), law).blocks

    for mode in law.modes:
        model = SampledMassSensitivity(scenario, law, mode)
        for gamma in (0.2, 1.0, 5.0):
            block, derivative = model.block_and_derivative(gamma)
            assert np.allclose(block, blocks(gamma)[mode], rtol=1e-9, atol=1e-9 * np.max(np.abs(block)))
            central = ((blocks(gamma * (1 + step))[mode] - blocks(gamma * (1 - step))[mode])
                       / (2 * gamma * step))
            assert np.allclose(derivative, central, rtol=1e-4, atol=1e-6 * np.max(np.abs(derivative)))
            # The bound over a cell holds the second derivative anywhere in it (by differences of S').
            low, high = 0.9 * gamma, 1.1 * gamma
            bound = model.second_derivative_bound(low, high, model.balance_weights(gamma))
            for inside in np.linspace(low, high, 5)[1:-1]:
                h = 1e-4 * inside
                second = (model.block_and_derivative(inside + h)[1]
                          - model.block_and_derivative(inside - h)[1]) / (2 * h)
                assert np.all(np.abs(second) <= bound * (1 + 1e-6) + 1e-9 * np.max(bound))


def test_certify_proves_the_sampled_loop_between_the_masses_and_finds_it_unstable_where_it_is() -> None:
    stable = load_scenario(PAPER, ["drive.kind=sampled", "drive.rate_hz=10000", "controller.K0=1000",
                                   "controller.mass_range_kg=[0.8, 1.25]"])
    assert analyse_interval(stable, lyapunov=False, max_points=5000).verdict == "certified"
    # Past the brake's limit at the light end (K0 h_d / m = 2.5 at 0.4 kg): unstable there.
    unstable = load_scenario(PAPER, ["drive.kind=sampled", "drive.rate_hz=10000", "controller.K0=10000",
                                     "controller.mass_range_kg=[0.4, 2.0]", "plant.slave_mass_kg=1"])
    result = analyse_interval(unstable, lyapunov=False)
    assert result.verdict == "unstable" and result.worst_mass_kg == pytest.approx(0.4)


def test_the_python_api_certifies_a_sampled_drive() -> None:
    from scenarios import certify

    result = certify(load_scenario(PAPER, ["drive.kind=sampled", "drive.rate_hz=1000",
                                           "plant.slave_mass_kg=0.1"]))
    assert result.verdict == "unstable" and not result.certified
    assert math.isnan(result.tracking_time_constant_s)
    assert 450e3 <= result.document["lowest_stable_rate_hz"] <= 550e3
