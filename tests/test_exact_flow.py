"""The exact integrator against closed-form solutions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.exact_flow import AFFINE, CONSTANT, CUBIC, ModalFlow, TickPieces


def rigid_mass(mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """A free mass, m x'' = F, on the state (x, v) and the input F."""
    return np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0 / mass_kg]])


def test_constant_force_on_free_mass_gives_parabola() -> None:
    mass_kg, force_N, tick_s = 2.5, 3.0, 1e-3
    a, b = rigid_mass(mass_kg)
    flow = ModalFlow([(a, b)], (CONSTANT,), tick_s)
    state = (0.0, 0.0)
    for k in range(1, 2001):
        state = flow.step(0, state, (force_N,))
        t = k * tick_s
        assert state[0] == pytest.approx(force_N * t**2 / (2 * mass_kg), rel=1e-12)
        assert state[1] == pytest.approx(force_N * t / mass_kg, rel=1e-12)


def test_cubic_input_is_integrated_exactly() -> None:
    # F(t) = t^3 on a free unit mass: x(t) = t^5 / 20, whatever the tick.
    tick_s = 0.01
    a, b = rigid_mass(1.0)
    flow = ModalFlow([(a, b)], (CUBIC,), tick_s)
    state = (0.0, 0.0)
    for k in range(100):
        nodes = [((k + s) * tick_s) ** 3 for s in (0.0, 0.25, 0.75, 1.0)]
        state = flow.step(0, state, nodes)
    t = 100 * tick_s
    assert state[0] == pytest.approx(t**5 / 20, rel=1e-11)
    assert state[1] == pytest.approx(t**4 / 4, rel=1e-11)


def test_affine_input_matches_its_cubic_form() -> None:
    a, b = rigid_mass(1.0)
    affine = ModalFlow([(a, b)], (AFFINE,), 1e-3)
    cubic = ModalFlow([(a, b)], (CUBIC,), 1e-3)
    w0, w1 = 0.7, -1.9
    nodes = [w0 + (w1 - w0) * s for s in (0.0, 0.25, 0.75, 1.0)]
    np.testing.assert_allclose(affine.step(0, (0.1, 0.2), (w0, w1)), cubic.step(0, (0.1, 0.2), nodes),
                               rtol=1e-13)


def _bounce_flow(mass_kg: float, stiffness: float, wall_m: float, tick_s: float,
                 kind: type[ModalFlow] = ModalFlow) -> ModalFlow:
    free = (np.array([[0.0, 1.0], [0.0, 0.0]]), np.zeros((2, 1)))
    contact = (np.array([[0.0, 1.0], [-stiffness / mass_kg, 0.0]]),
               np.array([[0.0], [stiffness * wall_m / mass_kg]]))
    return kind([free, contact], (CONSTANT,), tick_s)


def test_contact_inside_a_tick_is_located() -> None:
    # A mass at 1 m/s hits a spring wall in the middle of a tick; the bounce is a half sine.
    mass_kg, stiffness, wall_m, tick_s, v0 = 0.1, 1e3, 0.00037, 1e-3, 1.0
    flow = _bounce_flow(mass_kg, stiffness, wall_m, tick_s)

    def mode_of(state, inputs):
        return 1 if state[0] > wall_m else 0

    omega = math.sqrt(stiffness / mass_kg)
    t_contact, t_release = wall_m / v0, wall_m / v0 + math.pi / omega
    state = (0.0, v0)
    resolution_s = tick_s / flow.units
    for k in range(1, 30):
        state = flow.advance(state, [(flow.units, (1.0,))], mode_of)
        t = k * tick_s
        if t < t_contact:
            expected = (v0 * t, v0)
        elif t < t_release:
            phase = omega * (t - t_contact)
            expected = (wall_m + v0 / omega * math.sin(phase), v0 * math.cos(phase))
        else:
            expected = (wall_m - v0 * (t - t_release), -v0)
        # Each switching instant is resolved to one unit of tick / 2**levels; at 1 m/s that is the error.
        assert state[0] == pytest.approx(expected[0], abs=4 * v0 * resolution_s)
        assert state[1] == pytest.approx(expected[1], abs=4 * omega * v0 * resolution_s)


def test_a_switch_is_located_by_one_bisection() -> None:
    # A chunk found to end in another mode bounds the search: locating the contact takes one trial per
    # level, and the rest of the tick one chunk per set bit of its length, so at most 2 (levels + 1)
    # trials, where restarting each chunk from the largest took about levels**2 / 2. The real-time tick
    # that locates a switch must fit in the period, so its cost is part of the behaviour.
    mass_kg, stiffness, tick_s, v0 = 0.1, 1e3, 1e-3, 1.0
    trials = []

    class Counting(ModalFlow):
        def propagate(self, *args, **kwargs):  # type: ignore[no-untyped-def]
            trials.append(args[1])
            return super().propagate(*args, **kwargs)

    for wall_m in (0.00037, 0.000999, 0.0000011, 0.000123456):
        flow = _bounce_flow(mass_kg, stiffness, wall_m, tick_s, Counting)
        trials.clear()
        state = flow.advance((0.0, v0), [(flow.units, (1.0,))],
                             lambda s, w, wall_m=wall_m: 1 if s[0] > wall_m else 0)
        assert len(trials) <= 2 * (flow.levels + 1), wall_m
        # The contact was found: the tick ends in the wall, short of where the free mass would be.
        assert wall_m < state[0] < v0 * tick_s


def test_breakpoint_inside_a_tick() -> None:
    # A force step at 0.3 ticks: x = F (t - t_b)^2 / 2m afterwards.
    tick_s, t_b, force_N, mass_kg = 1e-3, 0.3e-3, 1.0, 1.0
    a, b = rigid_mass(mass_kg)
    flow = ModalFlow([(a, b)], (CUBIC,), tick_s)
    pieces = TickPieces([t_b], tick_s, flow.units)

    def force(t: float, left: bool = False) -> float:
        return force_N if (t > t_b if left else t >= t_b) else 0.0

    state = (0.0, 0.0)
    for k in range(5):
        segments = []
        for units, t_a, t_e in pieces.pieces(k):
            span = t_e - t_a
            segments.append((units, (force(t_a), force(t_a + 0.25 * span), force(t_a + 0.75 * span),
                                     force(t_e, left=True))))
        assert len(segments) == (2 if k == 0 else 1)
        state = flow.advance(state, segments, lambda s, w: 0)
        t = (k + 1) * tick_s
        # The step is placed on the nearest unit (tick / 2**levels): at most half a unit early or late.
        shift_s = 0.5 * tick_s / flow.units
        bound = force_N / mass_kg * (t - t_b) * shift_s + 1e-15
        assert state[0] == pytest.approx(force_N * (t - t_b) ** 2 / (2 * mass_kg), abs=bound)
