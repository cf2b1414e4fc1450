"""A gain suggestion: the PD gains that minimise the worst spectral radius over the mass range.

The gains searched are the tracking PD's: K1 and the damping, which is ``K2`` for the switching methods
(phase 2) and ``tracking_K2`` for the always-on ones (:func:`damping`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.config import SWITCHING_METHODS, Controller, Scenario
from master_station.core import MasterCore
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.loop import LinearLoop, master_tick_map, with_changes

#: Masses (log-spaced, ends included) over which a candidate gain's worst spectral radius is taken.
SUGGESTION_MASSES = 9


@dataclass(frozen=True)
class GainSuggestion:
    """The gains that minimise the worst-case spectral radius over the mass range: a suggestion only.

    Attributes
    ----------
    feedback : str
        The variant.
    damping_key : str
        The key of the damping searched (``K2`` or ``tracking_K2``).
    K1, K2 : float
        The suggested gains, K2 the damping (K1 is the scenario's unless ``vary_k1``).
    worst_spectral_radius : float
        max over the suggestion's mass grid of rho with the suggested gains.
    current_worst_spectral_radius : float
        The same with the scenario's gains.
    worst_mass_kg : float
        Where the suggested gains' worst rho is.
    actuator_limit_N : float or None
        The slave's actuator limit used to bound the gains, if any.
    k1_min, k1_max, k2_max : float
        The range searched: K1 in [k1_min, k1_max], the damping in [0, k2_max] (from the actuator
        limit, or the default range).
    span_m, peak_m_per_s : float
        The reference's span and the master's peak speed in its own run, which turn gains into a force.
    force_N : float
        The PD force the suggested gains ask for at an error of the span moving at the peak speed,
        K1 span + K2 v_peak.
    at_edge : str
        Which end of the range the suggestion lies on ("" when inside it).
    evaluations : int
        Candidate gain sets evaluated.
    note : str
        What the search assumed.
    """

    feedback: str
    damping_key: str
    K1: float
    K2: float
    worst_spectral_radius: float
    current_worst_spectral_radius: float
    worst_mass_kg: float
    actuator_limit_N: float | None
    k1_min: float
    k1_max: float
    k2_max: float
    span_m: float
    peak_m_per_s: float
    force_N: float
    at_edge: str
    evaluations: int
    note: str

    @property
    def margin(self) -> float:
        """1 - worst spectral radius: the per-period decay margin of the slowest mode."""
        return 1.0 - self.worst_spectral_radius


#: How long the master's own response is simulated to find the reference's span and the master's peak speed.
RESPONSE_WINDOW_S = 5.0


def damping(controller: Controller) -> tuple[str, float]:
    """The tracking PD's damping: its key, ``K2`` (phase 2) or ``tracking_K2`` (always-on methods), and value.

    Parameters
    ----------
    controller : Controller
        The controller.

    Returns
    -------
    (str, float)
        The ``[controller]`` key, and the damping in force in N s/m.
    """
    if controller.method in SWITCHING_METHODS:
        return "K2", controller.K2
    return "tracking_K2", controller.tracking_damping_Ns_per_m


def master_response(scenario: Scenario) -> tuple[float, float]:
    """(span of x_ref, peak |v_M|) over the master core's own run with no feedback force (saturation on).

    The span includes 0, where both robots start at rest.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.

    Returns
    -------
    (float, float)
        The span in metres and the peak speed in m/s, over the first few seconds.
    """
    master = MasterCore(scenario)
    ticks = round(min(scenario.duration_s, RESPONSE_WINDOW_S) / scenario.tick_s)
    low, high = min(0.0, master.reference_m), max(0.0, master.reference_m)
    peak = 0.0
    for _ in range(ticks):
        master.step(0.0)
        low, high = min(low, master.reference_m), max(high, master.reference_m)
        peak = max(peak, abs(master.state[1]))
    return high - low, peak


def suggest_gains(
    scenario: Scenario,
    feedback: str | None = None,
    *,
    vary_k1: bool = False,
    actuator_limit_N: float | None = None,
    k2_max: float | None = None,
    masses: int = SUGGESTION_MASSES,
) -> GainSuggestion:
    """Search K2 (and K1) for the smallest worst-case spectral radius over the mass range.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    feedback : str, optional
        The variant; default the scenario's.
    vary_k1 : bool
        Search K1 too: first K1 (log-spaced, at the current K2), then K2 at the best K1.
    actuator_limit_N : float, optional
        The slave's actuator limit; default ``plant.slave_force_limit_N``. With a limit, the gains are
        restricted so that the PD force for a tracking error the size of the reference's span, moving at
        the master's peak speed (both from the master core's own run with no feedback force, over the
        first few seconds), stays within the limit (K1 span + K2 v_peak <= limit): beyond it the actuator
        saturates and the linear analysis says nothing.
    k2_max : float, optional
        The largest K2 searched without a limit; default max(100, 10 K2) N s/m.
    masses : int
        Log-spaced masses over which the worst case is taken.

    Returns
    -------
    GainSuggestion
        The suggestion. Nothing is applied: the caller decides.
    """
    import scipy.optimize

    feedback = feedback or scenario.controller.feedback
    ctrl = scenario.controller
    key, k2_now = damping(ctrl)
    limit = actuator_limit_N if actuator_limit_N is not None else scenario.plant.slave_force_limit_N
    lo_kg, hi_kg = ctrl.mass_range_kg
    grid = np.geomspace(lo_kg, hi_kg, masses) if hi_kg > lo_kg else np.array([lo_kg])
    base = with_changes(scenario, feedback=feedback)
    span, peak = master_response(base)
    with single_threaded_blas():
        master = master_tick_map(base)
        cache: dict[tuple[float, float], tuple[float, float]] = {}

        def worst(k1: float, k2: float) -> tuple[float, float]:
            cache_key = (round(k1, 12), round(k2, 12))
            if cache_key not in cache:
                sc = with_changes(base, K1=k1, **{key: k2})
                radii = [LinearLoop(sc, slave_mass_kg=m, master_map=master).spectral_radius for m in grid]
                i = int(np.argmax(radii))
                cache[cache_key] = (float(radii[i]), float(grid[i]))
            return cache[cache_key]

        k1_max = ctrl.K1 * 10.0 if vary_k1 else ctrl.K1
        if limit is not None and span > 0:
            k1_max = min(k1_max, limit / span)
        k1_min = max(k1_max / 100, 1e-3) if vary_k1 else ctrl.K1
        k1_values = [ctrl.K1] if not vary_k1 else sorted(set(np.geomspace(k1_min, k1_max, 7))
                                                         | {min(ctrl.K1, k1_max)})

        def k2_cap(k1: float) -> float:
            cap = k2_max if k2_max is not None else max(100.0, 10.0 * k2_now)
            if limit is not None and peak > 0:
                cap = min(cap, max(limit - k1 * span, 0.0) / peak)
            return cap

        # Coordinate search: K1 first (at the current damping, within the limit), then K2 at the best K1.
        best = (math.inf, ctrl.K1, k2_now)
        for k1 in k1_values:
            k2 = min(k2_now, k2_cap(k1))
            value = worst(k1, k2)[0]
            if value < best[0]:
                best = (value, k1, k2)
        k1_best = best[1]
        cap = k2_cap(k1_best)
        candidates = [0.0, *np.geomspace(max(cap / 1000, 1e-6), cap, 12)] if cap > 0 else [0.0]
        for k2 in candidates:
            value = worst(k1_best, float(k2))[0]
            if value < best[0]:
                best = (value, k1_best, float(k2))
        k2_best = best[2]
        values = [v for v, _ in cache.values()]
        flat = max(values) - min(values) <= 1e-9 * max(1.0 - min(values), 1e-300)
        if cap > 0 and not flat:
            # Refine K2 on a log scale around the best candidate.
            lo = math.log(max(k2_best / 3.0, cap / 1e4))
            hi = math.log(min(max(k2_best, cap / 1e4) * 3.0, cap))
            if hi > lo:
                result = scipy.optimize.minimize_scalar(
                    lambda u: worst(k1_best, math.exp(u))[0], bounds=(lo, hi), method="bounded",
                    options={"xatol": 1e-3, "maxiter": 20},
                )
                if result.fun < best[0]:
                    best = (float(result.fun), k1_best, float(math.exp(result.x)))
        value, k1_best, k2_best = best
        current = worst(ctrl.K1, k2_now)
        at = worst(k1_best, k2_best)[1]
    edges = [name for name, hit in (("the largest K1", vary_k1 and k1_best >= k1_max * (1 - 1e-9)),
                                    ("the smallest K1", vary_k1 and k1_best <= k1_min * (1 + 1e-9)),
                                    (f"the largest {key}", k2_best >= cap * (1 - 1e-9) and cap > 0))
             if hit]
    if limit is None:
        note = ("no actuator limit configured (plant.slave_force_limit_N): gains bounded only by the search "
                "range")
    else:
        note = (f"gains bounded by the actuator limit {limit:g} N: K1 {span:.3g} m + {key} {peak:.3g} m/s <= "
                "limit (the reference's span and the master's peak speed in its own run)")
    return GainSuggestion(
        feedback=feedback, damping_key=key, K1=float(k1_best), K2=float(k2_best),
        worst_spectral_radius=float(value), current_worst_spectral_radius=float(current[0]),
        worst_mass_kg=float(at), actuator_limit_N=limit, k1_min=float(k1_min), k1_max=float(k1_max),
        k2_max=float(cap), span_m=float(span), peak_m_per_s=float(peak),
        force_N=float(k1_best * span + k2_best * peak), at_edge=" and ".join(edges), evaluations=len(cache),
        note=note,
    )
