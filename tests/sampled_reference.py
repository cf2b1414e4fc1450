"""An independent reference for the sampled-data loop: the same protocol, integrated by scipy's Radau.

It re-implements, from the paper's equations and the tick protocol in the README (not from the project's
code), what the two station cores do at zero link delay: at each tick boundary the slave reports its
display force, the master applies it over the tick, and the slave tracks the master's sample extrapolated
over the tick. Each tick is one solve_ivp call, so the integrator restarts at every tick boundary and so
at every phase switch.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

#: Absolute tolerances per state (x_M, v_M, z, x_S, v_S): far below the states' scales, so rtol governs.
ATOL = np.array([1e-13, 1e-12, 1e-13, 1e-13, 1e-12])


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
) -> dict[str, np.ndarray]:
    """The paper example (Sec. 4) with identical masses, sampled at the tick boundaries."""
    h = 1.0 / rate_hz
    kd, td, tpl, f_max = 500.0, 1.0, 0.1, 100.0
    x_ref = 0.25

    def environment(t: float) -> float:
        return 0.5 * math.sin(2.0 * math.pi * t)

    def rhs(t, y, phase, t_k, xm0, vm0, f_fb):
        xm, vm, z, xs, vs = y
        e = x_ref - xm
        f_h = min(max(kd * td / tpl * e + kd * (1 - td / tpl) * z, -f_max), f_max)
        u = -K0 * vs if phase == 1 else K1 * (xm0 + vm0 * (t - t_k) - xs) + K2 * (vm0 - vs)
        return [vm, (f_h + f_fb) / mass_kg, (e - z) / tpl, vs, (environment(t) + u) / mass_kg]

    def jac(t, y, phase, t_k, xm0, vm0, f_fb):
        xm, _, z, _, _ = y
        linear = abs(kd * td / tpl * (x_ref - xm) + kd * (1 - td / tpl) * z) <= f_max
        j = np.zeros((5, 5))
        j[0, 1] = j[3, 4] = 1.0
        if linear:
            j[1, 0] = -kd * td / tpl / mass_kg
            j[1, 2] = kd * (1 - td / tpl) / mass_kg
        j[2, 0] = j[2, 2] = -1.0 / tpl
        if phase == 1:
            j[4, 4] = -K0 / mass_kg
        else:
            j[4, 3], j[4, 4] = -K1 / mass_kg, -K2 / mass_kg
        return j

    ticks = round(duration_s * rate_hz)
    y = np.zeros(5)
    held = 0.0
    tick_mean = None
    out = {k: np.zeros(ticks + 1) for k in ("x_M", "v_M", "x_S", "v_S", "held")}
    for k in range(ticks + 1):
        out["x_M"][k], out["v_M"][k], _, out["x_S"][k], out["v_S"][k] = y
        out["held"][k] = held
        if k == ticks:
            break
        display = tick_mean if (feedback == "continuous" and tick_mean is not None) else held
        phase = 1 if k % period_ticks < estimation_ticks else 2
        t_k = k * h
        sol = solve_ivp(
            rhs, (t_k, t_k + h), y, method="Radau", rtol=rtol, atol=ATOL, jac=jac,
            args=(phase, t_k, y[0], y[1], display),
        )
        new = sol.y[:, -1]
        tick_mean = K0 * (new[3] - y[3]) / h if phase == 1 else None
        y = new
        if k % period_ticks == estimation_ticks - 1:
            held = K0 * y[4]
    return out
