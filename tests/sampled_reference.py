"""An independent reference for the sampled-data loop: the same protocol, integrated by scipy's Radau.

It re-implements, from the paper's equations and the tick protocol in docs/method.md (not from the project's
code, matrices or mode logic), what the two station cores do at zero link delay: at each tick boundary
the slave reports its display force, the master applies it over the tick, and the slave tracks the
master's sample extrapolated over the tick. Each tick is integrated on its own, so the integrator restarts
at every tick boundary and so at every phase switch.

The loop is hybrid: the operator's force saturates at ±force_limit, a one-sided spring-damper wall
touches the slave or not, and an optional actuator limit clips the slave's control force. Within a tick
each of these is a *mode* with a smooth right-hand side; the switches are located as scipy events
(terminal, then the integration restarts in the new mode), so that the reference is exact to its
tolerance at every switch instead of relying on the step-size control to resolve a kink. Each switching
function is continuous and is watched only in the direction that leaves the current mode:

- operator: ``F_lin - F_max`` and ``F_lin + F_max``, with ``F_lin = Kd Td/T_PL e + Kd (1 - Td/T_PL) z``;
- wall (filling ``side (x - p) >= 0``): in contact while the penetration ``d = side (x - p)`` and the
  push ``k d + c side v`` are both positive (the wall never pulls), i.e. while
  ``phi = min(d, d + (c/k) side v) > 0``;
- actuator: ``u_lin - L`` and ``u_lin + L``, u_lin being the phase's law (``-K0 v_S`` or the PD law).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

#: Absolute tolerances per state (x_M, v_M, z, x_S, v_S): far below the states' scales, so rtol governs.
ATOL = np.array([1e-13, 1e-12, 1e-13, 1e-13, 1e-12])
#: More mode switches than this inside one tick means chattering: the reference refuses it.
MAX_SWITCHES_PER_TICK = 64


@dataclass(frozen=True)
class WallSpec:
    """A one-sided spring-damper: ``-k (x - p) - c v`` while in contact, never pulling."""

    position_m: float
    stiffness_N_per_m: float
    damping_Ns_per_m: float = 0.0
    side: float = 1.0  # +1: the wall fills x >= p ("above"); -1: x <= p ("below")

    def contact_function(self, x: float, v: float) -> float:
        """Positive exactly while the wall touches and pushes (a continuous function of the state)."""
        depth = self.side * (x - self.position_m)
        return min(depth, depth + self.damping_Ns_per_m / self.stiffness_N_per_m * self.side * v)

    def force(self, x: float, v: float) -> float:
        """The force while in contact."""
        return -self.stiffness_N_per_m * (x - self.position_m) - self.damping_Ns_per_m * v


@dataclass
class ReferenceRun:
    """The signals at the tick boundaries t_k, k = 0 ... N, and what happened in between."""

    signals: dict[str, np.ndarray]
    #: Every located switch: (time, what, new value), what in {"operator", "wall<i>", "actuator"}.
    switches: list[tuple[float, str, int]] = field(default_factory=list)
    #: Ticks in which the actuator was at its limit for some time, and in which a wall touched.
    saturated_ticks: set[int] = field(default_factory=set)
    contact_ticks: set[int] = field(default_factory=set)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]


def paper_reference_run(
    mass_kg: float,
    feedback: str,
    duration_s: float = 1.0,
    rate_hz: float = 1000.0,
    K0: float = 1e5,
    K1: float = 200.0,
    K2: float = 1.0,
    period_ticks: int = 10,
    estimation_ticks: int = 5,
    rtol: float = 1e-10,
    sine_amplitude_N: float = 0.5,
    sine_frequency_hz: float = 1.0,
    walls: Sequence[WallSpec] = (),
    slave_force_limit_N: float | None = None,
    master_mass_kg: float | None = None,
) -> ReferenceRun:
    """The paper example (Sec. 4), sampled at the tick boundaries.

    The slave has mass ``mass_kg`` (the master too, unless ``master_mass_kg`` is given); F_E is the sine
    ``sine_amplitude_N sin(2 pi sine_frequency_hz t)`` plus the ``walls``; the slave's control force is
    clipped to ±``slave_force_limit_N`` when it is given.
    """
    h = 1.0 / rate_hz
    m_s = mass_kg
    m_m = mass_kg if master_mass_kg is None else master_mass_kg
    kd, td, tpl, f_max = 500.0, 1.0, 0.1, 100.0
    direct, filtered = kd * td / tpl, kd * (1.0 - td / tpl)
    x_ref = 0.25
    limit = slave_force_limit_N
    omega = 2.0 * math.pi * sine_frequency_hz

    def operator_linear(y: np.ndarray) -> float:
        return direct * (x_ref - y[0]) + filtered * y[2]

    def control_linear(t: float, y: np.ndarray, phase: int, t_k: float, xm0: float, vm0: float) -> float:
        if phase == 1:
            return -K0 * y[4]
        return K1 * (xm0 + vm0 * (t - t_k) - y[3]) + K2 * (vm0 - y[4])

    def rhs(t, y, mode, phase, t_k, xm0, vm0, f_fb):
        op, contacts, act = mode
        xm, vm, z, xs, vs = y
        f_h = op * f_max if op else operator_linear(y)
        u = act * limit if act else control_linear(t, y, phase, t_k, xm0, vm0)
        f_e = sine_amplitude_N * math.sin(omega * t)
        for wall, touching in zip(walls, contacts, strict=True):
            if touching:
                f_e += wall.force(xs, vs)
        return [vm, (f_h + f_fb) / m_m, (x_ref - xm - z) / tpl, vs, (f_e + u) / m_s]

    def jac(t, y, mode, phase, t_k, xm0, vm0, f_fb):
        op, contacts, act = mode
        j = np.zeros((5, 5))
        j[0, 1] = j[3, 4] = 1.0
        if not op:
            j[1, 0], j[1, 2] = -direct / m_m, filtered / m_m
        j[2, 0] = j[2, 2] = -1.0 / tpl
        for wall, touching in zip(walls, contacts, strict=True):
            if touching:
                j[4, 3] -= wall.stiffness_N_per_m / m_s
                j[4, 4] -= wall.damping_Ns_per_m / m_s
        if not act:
            if phase == 1:
                j[4, 4] -= K0 / m_s
            else:
                j[4, 3] -= K1 / m_s
                j[4, 4] -= K2 / m_s
        return j

    def events_leaving(mode, phase, t_k, xm0, vm0):
        """The switching functions that end ``mode``, each as (scipy event, what changes, new value)."""
        op, contacts, act = mode
        found = []

        def add(function, direction, what, new):
            def event(t, y, *args):
                return function(t, y)
            event.terminal, event.direction = True, direction
            found.append((event, what, new))

        if op == 0:
            add(lambda t, y: operator_linear(y) - f_max, 1.0, "operator", 1)
            add(lambda t, y: operator_linear(y) + f_max, -1.0, "operator", -1)
        else:
            add(lambda t, y, s=op: operator_linear(y) - s * f_max, -op, "operator", 0)
        for i, (wall, touching) in enumerate(zip(walls, contacts, strict=True)):
            add(lambda t, y, w=wall: w.contact_function(y[3], y[4]), -1.0 if touching else 1.0,
                f"wall{i}", 0 if touching else 1)
        if limit is not None:
            def u_lin(t, y):
                return control_linear(t, y, phase, t_k, xm0, vm0)
            if act == 0:
                add(lambda t, y: u_lin(t, y) - limit, 1.0, "actuator", 1)
                add(lambda t, y: u_lin(t, y) + limit, -1.0, "actuator", -1)
            else:
                add(lambda t, y, s=act: u_lin(t, y) - s * limit, -act, "actuator", 0)
        return found

    def actuator_mode(t, y, phase, t_k, xm0, vm0) -> int:
        if limit is None:
            return 0
        u = control_linear(t, y, phase, t_k, xm0, vm0)
        return 1 if u > limit else -1 if u < -limit else 0

    ticks = round(duration_s * rate_hz)
    y = np.zeros(5)
    f0 = operator_linear(y)
    op_mode = 1 if f0 > f_max else -1 if f0 < -f_max else 0
    contacts = tuple(w.contact_function(0.0, 0.0) > 0 for w in walls)
    held = 0.0
    tick_mean = None
    run = ReferenceRun({k: np.zeros(ticks + 1) for k in ("x_M", "v_M", "x_S", "v_S", "held")})
    out = run.signals
    for k in range(ticks + 1):
        out["x_M"][k], out["v_M"][k], _, out["x_S"][k], out["v_S"][k] = y
        out["held"][k] = held
        if k == ticks:
            break
        display = tick_mean if (feedback == "continuous" and tick_mean is not None) else held
        phase = 1 if k % period_ticks < estimation_ticks else 2
        t_k, t_end = k * h, (k + 1) * h
        sample = (t_k, y[0], y[1])
        start = y
        t = t_k
        # The operator and the walls act on continuous states: their modes carry over the tick
        # boundary. The control law changes there (phase, master sample): its mode is found afresh.
        mode = (op_mode, contacts, actuator_mode(t, y, phase, *sample))
        for _ in range(MAX_SWITCHES_PER_TICK):
            if any(mode[1]):
                run.contact_ticks.add(k)
            if mode[2]:
                run.saturated_ticks.add(k)
            watched = events_leaving(mode, phase, *sample)
            sol = solve_ivp(
                rhs, (t, t_end), y, method="Radau", rtol=rtol, atol=ATOL, jac=jac,
                events=[e for e, _, _ in watched], args=(mode, phase, *sample, display),
            )
            if sol.status == -1:
                raise RuntimeError(f"Radau failed at t = {t}: {sol.message}")
            y, t = sol.y[:, -1], sol.t[-1]
            if sol.status == 0:
                break
            index = next(i for i, times in enumerate(sol.t_events) if times.size)
            _, what, new = watched[index]
            t, y = sol.t_events[index][0], sol.y_events[index][0]
            run.switches.append((t, what, new))
            op, walls_now, act = mode
            if what == "operator":
                op = new
            elif what == "actuator":
                act = new
            else:
                i = int(what[4:])
                walls_now = (*walls_now[:i], bool(new), *walls_now[i + 1:])
            mode = (op, walls_now, act)
            if t_end - t <= 1e-15:
                break
        else:
            raise RuntimeError(f"more than {MAX_SWITCHES_PER_TICK} switches in tick {k}: chattering")
        op_mode, contacts = mode[0], mode[1]
        tick_mean = K0 * (y[3] - start[3]) / h if phase == 1 else None
        if k % period_ticks == estimation_ticks - 1:
            held = K0 * y[4]
    return run
