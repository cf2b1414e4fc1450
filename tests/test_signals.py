"""Reference profiles and environment forces."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.signals import (
    Constant,
    Jump,
    MinimumJerkPath,
    Ramp,
    Signal,
    Sine,
    Total,
    environment_time_signal,
)
from tests.conftest import paper


def test_minimum_jerk_passes_waypoints_at_rest() -> None:
    path = MinimumJerkPath(((0.0, 0.0), (1.0, 0.2), (3.0, -0.1)))
    for t, x in path.points:
        assert path.value(t) == pytest.approx(x)
    h = 1e-6
    for t, _ in path.points[1:-1]:
        velocity = (path.value(t + h) - path.value(t - h)) / (2 * h)
        assert abs(velocity) < 1e-6
    # Half-way through a segment a minimum-jerk move is half-way and at its peak speed 15/8 d/T.
    assert path.value(0.5) == pytest.approx(0.1)
    speed = (path.value(0.5 + h) - path.value(0.5 - h)) / (2 * h)
    assert speed == pytest.approx(15 / 8 * 0.2 / 1.0, rel=1e-6)
    assert path.value(-1.0) == 0.0 and path.value(5.0) == -0.1


def test_jump_is_right_continuous_with_a_left_limit() -> None:
    step = Jump(1.0, 3.0, 0.5)
    assert step.value(0.5) == 3.0 and step.left_value(0.5) == 1.0 and step.left_value(0.6) == 3.0
    assert step.breakpoints == (0.5,)


def test_ramp_sine_and_sum() -> None:
    ramp = Ramp(0.0, 1.0, 1.0, 2.0)
    assert [ramp.value(t) for t in (0.0, 1.0, 2.0, 3.0, 4.0)] == [0.0, 0.0, 0.5, 1.0, 1.0]
    sine = Sine(2.0, 0.25, offset=1.0)
    assert sine.value(1.0) == pytest.approx(3.0)
    total = Total((ramp, Jump(0.0, 1.0, 0.2)))
    assert total.breakpoints == (0.2, 1.0, 3.0)
    assert total.value(2.0) == pytest.approx(1.5)


def test_environment_sum_separates_walls_from_time_terms() -> None:
    scenario = paper('environment={kind="sum", terms=[{kind="constant", force_N=1.0}, '
                     '{kind="sine", amplitude_N=0.5, frequency_hz=2.0}, {kind="wall", position_m=0.3}]}')
    signal = environment_time_signal(scenario.environment)
    t = np.linspace(0, 1, 7)
    np.testing.assert_allclose([signal.value(x) for x in t], 1.0 + 0.5 * np.sin(2 * np.pi * 2.0 * t))


_SIGNALS = [
    Constant(-0.0), Jump(1.0, -2.5, 0.3), Ramp(0.1, -0.4, 0.2, 0.7), Sine(0.5, 3.7, 0.1, 0.4),
    MinimumJerkPath(((0.0, 0.0), (0.25, 0.2), (0.6, -0.1), (1.0, -0.1))), MinimumJerkPath(((0.5, 0.3),)),
    Total((Sine(0.5, 1.0), Jump(0.0, 1.0, 0.5), Constant(-0.0))), Ramp(-0.0, 1.0, 0.0, 1.0),
    Total((Constant(0.1), Constant(0.2), Constant(0.3))),  # additions that round
]


@pytest.mark.parametrize("signal", _SIGNALS, ids=lambda s: type(s).__name__)
@given(st.lists(st.floats(-1.0, 2.0, allow_subnormal=False), min_size=1, max_size=50))
def test_many_times_at_once_give_each_times_value_bit_for_bit(signal: Signal, times: list[float]) -> None:
    # The batch engine's tables must be the single-run engine's numbers: every breakpoint, a hair either
    # side of it, and arbitrary times, compared as bits (so that -0.0 and 0.0 differ too).
    near = [math.nextafter(b, direction) for b in signal.breakpoints for direction in (-math.inf, math.inf)]
    t_s = np.array([*times, -0.0, *signal.breakpoints, *near])
    for many, one in ((signal.values, signal.value), (signal.left_values, signal.left_value)):
        expected = np.array([one(t) for t in t_s.tolist()])
        assert many(t_s).tobytes() == expected.tobytes(), (many(t_s), expected)
