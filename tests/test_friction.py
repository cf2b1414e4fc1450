"""Friction and weight on a joint, integrated exactly: closed forms of a block with Coulomb friction.

Each case runs a joint with no control force (the slave's drive under a zero law, or the master under an
operator too weak to matter) and compares it with the solution of ``m v' = F - F_C sign v - c v - W``
written out by hand.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.config import Scenario
from common.plant import Friction, JointFriction, LinearControl
from master_station.core import MasterCore
from slave_station.drive import ForceLaw, IdealDrive
from tests.conftest import paper

ZERO_LAW = {0: ForceLaw(LinearControl(force_state=(0.0, 0.0), force_input=(0.0,) * 4), None)}
#: Seconds of the tick grid; 1 ms ticks.
TICK_S = 1e-3
#: The event location's resolution at 1 kHz (tick / 2**16) bounds a switch's timing error, and so the
#: position error, to about a / 2 (15 ns)^2 + v 15 ns: far below this.
POSITION_TOLERANCE_M = 1e-9


def joint(*overrides: str) -> Scenario:
    """The paper example with no environment force, the given plant and environment overrides."""
    return paper("environment={kind = \"none\"}", *overrides)


def slave_run(scenario: Scenario, seconds: float, start: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """(t, x, v) at every tick boundary of the slave joint under no control force."""
    drive = IdealDrive(scenario, ZERO_LAW)
    drive.state = start
    rows = [(0.0, *start)]
    for k in range(round(seconds / TICK_S)):
        drive.advance(k, 0, 0.0, 0.0)
        rows.append(((k + 1) * TICK_S, drive.state[0], drive.state[1]))
    return np.array(rows)


def test_a_block_on_a_slope_steeper_than_its_stiction_slides_down_at_the_closed_form_rate() -> None:
    # m = 2 kg, W = 3 N down the slope, F_C = 1 N, F_S = 1.5 N, c = 0.5 N s/m: it breaks away at once and
    # m v' = -(W - F_C) - c v, so v = -(W - F_C)/c (1 - e^(-c t / m)).
    scenario = joint("plant.slave_mass_kg=2.0", "plant.slave_gravity_N=3.0",
                     "plant.slave_coulomb_friction_N=1.0", "plant.slave_static_friction_N=1.5",
                     "plant.slave_viscous_friction_Ns_per_m=0.5")
    run = slave_run(scenario, 2.0)
    t = run[:, 0]
    terminal, rate = -(3.0 - 1.0) / 0.5, 0.5 / 2.0
    velocity = terminal * (1.0 - np.exp(-rate * t))
    position = terminal * (t - (1.0 - np.exp(-rate * t)) / rate)
    assert np.max(np.abs(run[:, 2] - velocity)) < 1e-9
    assert np.max(np.abs(run[:, 1] - position)) < POSITION_TOLERANCE_M


def test_a_block_on_a_slope_within_its_stiction_stays_exactly_where_it_is() -> None:
    scenario = joint("plant.slave_gravity_N=1.2", "plant.slave_coulomb_friction_N=1.0",
                     "plant.slave_static_friction_N=1.5")
    run = slave_run(scenario, 1.0, start=(0.25, 0.0))
    assert np.all(run[:, 1] == 0.25) and np.all(run[:, 2] == 0.0)


@pytest.mark.parametrize("viscous", [0.0, 0.8])
def test_a_sliding_block_decays_to_rest_at_the_closed_form_time_and_place_and_stays(viscous: float) -> None:
    # From v0 = 1 m/s with m = 1 kg, F_C = 0.5 N: m v' = -F_C - c v until v = 0, then stuck (no force).
    v0, coulomb = 1.0, 0.5
    scenario = joint(f"plant.slave_coulomb_friction_N={coulomb}", "plant.slave_static_friction_N=0.7",
                     f"plant.slave_viscous_friction_Ns_per_m={viscous}")
    if viscous == 0.0:
        stop_s, rest_m = v0 / coulomb, v0**2 / (2 * coulomb)
    else:
        stop_s = math.log(1.0 + viscous * v0 / coulomb) / viscous
        rest_m = ((v0 + coulomb / viscous) * (1.0 - math.exp(-viscous * stop_s)) / viscous
                  - coulomb / viscous * stop_s)
    run = slave_run(scenario, stop_s + 1.0, start=(0.0, v0))
    t, x, v = run.T
    sliding = t < stop_s - TICK_S
    if viscous == 0.0:
        assert np.max(np.abs(v[sliding] - (v0 - coulomb * t[sliding]))) < 1e-9
    at_rest = t > stop_s + TICK_S
    assert np.all(v[at_rest] == 0.0), "a joint that has stopped without a force on it stays stopped"
    assert np.max(np.abs(x[at_rest] - rest_m)) < POSITION_TOLERANCE_M
    assert np.all(v[sliding] > 0.0)


def test_stick_slip_onset_a_sine_force_breaks_the_joint_away_when_it_exceeds_the_stiction() -> None:
    # F = A sin(w t) with A = 1 N at 1 Hz, F_S = 0.6 N, F_C = 0.3 N, m = 1 kg: stuck until
    # t* = asin(F_S / A) / w, then v = A/(m w) (cos w t* - cos w t) - F_C (t - t*) / m.
    amplitude, omega, static, coulomb = 1.0, 2 * math.pi, 0.6, 0.3
    scenario = joint(f"environment={{kind = \"sine\", amplitude_N = {amplitude}, frequency_hz = 1.0}}",
                     f"plant.slave_coulomb_friction_N={coulomb}", f"plant.slave_static_friction_N={static}")
    run = slave_run(scenario, 0.3)
    t, x, v = run.T
    onset = math.asin(static / amplitude) / omega
    before, after = t < onset - TICK_S, t > onset
    assert np.all(x[before] == 0.0) and np.all(v[before] == 0.0)
    expected_v = (amplitude / omega * (math.cos(omega * onset) - np.cos(omega * t[after]))
                  - coulomb * (t[after] - onset))
    expected_x = (amplitude / omega * (math.cos(omega * onset) * (t[after] - onset)
                                       - (np.sin(omega * t[after]) - math.sin(omega * onset)) / omega)
                  - coulomb * (t[after] - onset) ** 2 / 2)
    assert np.all(v[after] > 0.0)
    assert np.max(np.abs(v[after] - expected_v)) < 1e-7  # the onset located to tick / 2**16
    assert np.max(np.abs(x[after] - expected_x)) < POSITION_TOLERANCE_M


def test_the_master_joint_slides_to_rest_under_its_own_friction() -> None:
    # An operator of 1e-9 N/m: the master coasts from 1 m/s against F_C = 0.5 N and its weight W = 0.2 N
    # (both against the motion): it stops at t = 1 / 0.7 s, 1 / 1.4 m on, and |W| < F_S holds it there.
    scenario = paper("operator.gain_N_per_m=1e-9", "plant.master_coulomb_friction_N=0.5",
                     "plant.master_static_friction_N=0.6", "plant.master_gravity_N=0.2")
    core = MasterCore(scenario)
    core.state = (0.0, 1.0, 0.0)
    positions, velocities = [], []
    for _ in range(2000):
        core.step(0.0)
        positions.append(core.state[0])
        velocities.append(core.state[1])
    t = np.arange(1, 2001) * TICK_S
    stop_s = 1.0 / 0.7
    at_rest = t > stop_s + TICK_S
    assert np.all(np.array(velocities)[at_rest] == 0.0)
    assert np.max(np.abs(np.array(positions)[at_rest] - 1.0 / 1.4)) < 1e-6  # the operator's 1e-9 N aside


def test_the_modes_of_a_joint() -> None:
    friction = JointFriction(coulomb_N=0.2, static_N=0.3, viscous_Ns_per_m=1.0, gravity_N=0.1)
    assert friction.direction(1e-12, -5.0) == Friction.FORWARD  # sliding: the velocity decides
    assert friction.direction(-1e-12, 5.0) == Friction.BACKWARD
    assert friction.direction(0.0, 0.35) == Friction.STUCK  # 0.35 - W = 0.25 <= F_S
    assert friction.direction(0.0, 0.45) == Friction.FORWARD
    assert friction.direction(0.0, -0.25) == Friction.BACKWARD  # -0.25 - W = -0.35
    # A slide that ends sticks unless the force at rest breaks it away again.
    assert friction.settled(Friction.FORWARD, -1e-9, 0.1) == 0.0
    assert friction.settled(Friction.FORWARD, -1e-9, -1.0) == -1e-9
    assert friction.settled(Friction.FORWARD, 1e-9, 0.1) == 1e-9  # not crossed: unchanged
    assert JointFriction(viscous_Ns_per_m=1.0).modes == (Friction.FORWARD,)
