"""``certify`` for a sampled drive: its loop over the masses, the gain and rate it allows, the encoder's cost.

The loop is :class:`scenarios.stability.loop.LinearLoop` with the sampled drive's slave
(:mod:`scenarios.stability.slave_model`): every tick map a product of the drive's zero-order-hold sample
maps, exact, and the same step code as the drive runs. Without quantisation and noise it is linear and
periodic, and its period map's spectral radius decides stability at each mass. The analysis reports:

- the verdict over the whole of ``controller.mass_range_kg``, by the same analysis as the ideal drive's
  (:func:`scenarios.stability.interval.analyse_interval`: a grid, and between its masses the rigorous cell
  argument, with the sampled tick's derivatives in the mass from
  :class:`scenarios.stability.sensitivity.SampledMassSensitivity`);
- the largest K0 stable at every grid mass at this drive rate, and the lowest drive rate (a whole number
  of samples a tick) at which the configured K0 is, both by bisection (stability is taken to be lost once
  as K0 grows and as the rate falls, as it is for the phase-1 brake, stable for roughly ``K0 h_d / m <
  2``);
- the encoder's effect on the held estimate. A reading is ``y = x + e``: the quantiser's error e lies in
  (-q, 0] (``q floor(x / q)``) and noise adds n of standard deviation sigma. Both enter the linear loop as
  disturbances of the readings, so the memory at the end of phase 1 deviates from its value without them
  by ``sum_i g_i e_i``, g the loop's response from each reading to the memory (computed backwards through
  the tick maps until it has died away). Hence the bounds ``|dF| <= (q / 2) (|sum g| + sum |g|)``
  (e = -q/2 + e', |e'| <= q/2) and, for white noise, ``RMS dF = sigma sqrt(sum g^2)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np

from common.config import MAX_SAMPLES_PER_TICK, SWITCHING_METHODS, Scenario
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.interval import DEFAULT_GRID, DEFAULT_TIME_BUDGET_S, analyse_interval
from scenarios.stability.loop import LinearLoop, with_changes

#: Log-spaced masses of the gain and rate searches, by default.
DEFAULT_MASSES = 9
#: The most masses the interval analysis may evaluate on a sampled drive. Its tick maps vary faster with
#: the mass than the ideal drive's (a product of tens of samples), so its cells are smaller: the paper
#: example on a 20 kHz drive with K0 = 2000 N s/m is proven with about 9,100 masses in about 65 s (and
#: 90 MB: a mass whose cells are decided keeps only its radius). The time budget usually ends it first.
SAMPLED_MAX_POINTS = 30_000
#: The search of the largest stable K0 stops at this multiple of the configured one.
K0_CAP = 1e6
#: Bisection steps of the largest stable K0 (a relative bracket of about 2^-20).
K0_STEPS = 20
#: The response to the readings is summed back until a whole period adds less than this share of it.
RESPONSE_TOLERANCE = 1e-9
#: At most this many periods back.
RESPONSE_PERIODS = 200


def _masses(scenario: Scenario, count: int) -> list[float]:
    """Log-spaced masses over the design range, both ends included."""
    low, high = scenario.controller.mass_range_kg
    if low == high:
        return [low]
    return [float(m) for m in np.geomspace(low, high, count)]


def _with_drive(scenario: Scenario, **drive: float) -> Scenario:
    """The scenario with other ``[drive]`` values."""
    return msgspec.structs.replace(scenario, drive=msgspec.structs.replace(scenario.drive, **drive))


def worst_radius(scenario: Scenario, masses: list[float]) -> float:
    """The largest spectral radius of the loop's period map over the masses.

    Parameters
    ----------
    scenario : Scenario
        The scenario (a sampled drive).
    masses : list of float
        The slave masses.

    Returns
    -------
    float
        rho.
    """
    return max(LinearLoop(scenario, slave_mass_kg=m).spectral_radius for m in masses)


def largest_stable_K0(scenario: Scenario, masses: list[float]) -> float | None:
    """The largest K0 for which the loop is stable at every mass, at the scenario's drive rate.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    masses : list of float
        The masses.

    Returns
    -------
    float or None
        K0 in N s/m to the bisection's resolution; None when no K0 down to 1e-6 of the configured one is.
    """
    def stable(k0: float) -> bool:
        return worst_radius(with_changes(scenario, K0=k0), masses) < 1.0

    k0 = scenario.controller.K0
    low, high = (k0, None) if stable(k0) else (None, k0)
    while low is None:
        high /= 4.0
        if high < scenario.controller.K0 * 1e-6:
            return None
        low, high = (high, high * 4.0) if stable(high) else (None, high)
    while high is None:
        low *= 4.0
        if low > scenario.controller.K0 * K0_CAP:
            return low
        low, high = (low, None) if stable(low) else (low / 4.0, low)
    for _ in range(K0_STEPS):
        middle = math.sqrt(low * high)
        low, high = (middle, high) if stable(middle) else (low, middle)
    return low


def lowest_stable_rate(scenario: Scenario, masses: list[float]) -> float | None:
    """The lowest drive rate, a whole number of samples a tick, at which the configured gains are stable.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    masses : list of float
        The masses.

    Returns
    -------
    float or None
        The rate in Hz; None when even :data:`common.config.MAX_SAMPLES_PER_TICK` samples a tick are not.
    """
    tick_rate = scenario.timing.rate_hz

    def stable(samples: int) -> bool:
        return worst_radius(_with_drive(scenario, rate_hz=samples * tick_rate), masses) < 1.0

    if not stable(MAX_SAMPLES_PER_TICK):
        return None
    if stable(1):
        return tick_rate
    low, high = 1, MAX_SAMPLES_PER_TICK  # unstable at low, stable at high
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (low, middle) if stable(middle) else (middle, high)
    return high * tick_rate


def estimate_response(scenario: Scenario, mass_kg: float) -> np.ndarray:
    """The held estimate's response g to the errors of the readings before it (see the module).

    Parameters
    ----------
    scenario : Scenario
        The scenario (a sampled drive, a stable loop).
    mass_kg : float
        The slave's mass.

    Returns
    -------
    ndarray
        g_i for the readings back from the estimate's boundary (the end of phase 1 for a switching law,
        any boundary for an always-on one), newest first.
    """
    loop = LinearLoop(scenario, slave_mass_kg=mass_kg)
    boundary = getattr(loop.law, "estimation_ticks", 1)
    row = np.zeros(loop.size)
    row[loop.index[loop.law.registers[0]]] = 1.0
    responses, total = [], 0.0
    period = loop.period_ticks
    for back in range(RESPONSE_PERIODS * period):
        tick = (boundary - 1 - back) % period
        g = row @ loop.disturbance_map(tick)
        responses.append(g[::-1])
        total += float(np.abs(g).sum())
        row = row @ loop.tick_map(tick)
        if (back + 1) % period == 0 and back >= 3 * period:
            recent = sum(float(np.abs(r).sum()) for r in responses[-period:])
            if recent <= RESPONSE_TOLERANCE * total:
                break
    return np.concatenate(responses)


def encoder_bounds(scenario: Scenario, masses: list[float]) -> dict[str, Any]:
    """The estimate's error from quantisation (a bound) and noise (an RMS), the worst over the masses.

    Parameters
    ----------
    scenario : Scenario
        The scenario (a sampled drive, a stable loop).
    masses : list of float
        The masses.

    Returns
    -------
    dict
        ``per_mass``: for each mass the gains ``l1`` (sum |g|), ``dc`` (sum g) and ``l2`` (sqrt sum g^2);
        ``quantisation_bound_N`` and ``noise_rms_N`` for the drive's resolution and noise, the worst mass.
    """
    drive = scenario.drive
    per_mass = []
    for mass in masses:
        g = estimate_response(scenario, mass)
        l1, dc, l2 = float(np.abs(g).sum()), float(g.sum()), float(math.sqrt(float(g @ g)))
        per_mass.append({
            "mass_kg": mass, "l1_N_per_m": l1, "dc_N_per_m": dc, "l2_N_per_m": l2,
            "quantisation_bound_N": drive.encoder_resolution_m / 2.0 * (abs(dc) + l1),
            "noise_rms_N": drive.position_noise_m * l2,
        })
    return {
        "per_mass": per_mass,
        "quantisation_bound_N": max(p["quantisation_bound_N"] for p in per_mass),
        "noise_rms_N": max(p["noise_rms_N"] for p in per_mass),
    }


def certify_sampled(scenario: Scenario, masses: int = DEFAULT_MASSES, grid: int = DEFAULT_GRID,
                    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
                    progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The sampled drive's analysis (see the module), as a JSON document.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario, ``drive.kind = "sampled"``.
    masses : int
        Log-spaced masses of the gain and rate searches.
    grid : int
        Initial masses of the analysis over the whole interval.
    time_budget_s : float
        Its wall-time budget.
    progress : callable, optional
        Called with the name of each stage as it starts.

    Returns
    -------
    dict
        The document: configuration, the verdict over the mass interval, the largest stable K0, the lowest
        stable drive rate and the encoder's bounds.
    """
    say = progress or (lambda _stage: None)
    search = _masses(scenario, masses)
    drive, ctrl = scenario.drive, scenario.controller
    with single_threaded_blas():
        say("the sampled loop over the mass interval")
        interval = analyse_interval(scenario, grid=grid, max_points=SAMPLED_MAX_POINTS,
                                    time_budget_s=time_budget_s, lyapunov=False)
        stable = interval.verdict != "unstable"
        # The always-on methods have no phase-1 brake, so no K0 to bound.
        uses_k0 = ctrl.method in SWITCHING_METHODS
        if uses_k0:
            say("the largest stable K0 at this drive rate")
        k0_max = largest_stable_K0(scenario, search) if uses_k0 else None
        say("the lowest drive rate stable with this K0")
        rate_min = lowest_stable_rate(scenario, search)
        bounds = None
        if stable:
            say("the encoder's effect on the estimate")
            bounds = encoder_bounds(scenario, search)
    return {
        "scenario": scenario.name,
        "drive": {name: getattr(drive, name) for name in drive.__struct_fields__},
        "configuration": {"method": ctrl.method, "K0_Ns_per_m": ctrl.K0, "K1_N_per_m": ctrl.K1,
                          "K2_Ns_per_m": ctrl.K2, "period_s": ctrl.period_s,
                          "estimation_s": ctrl.estimation_s,
                          "tick_s": scenario.tick_s, "mass_range_kg": list(ctrl.mass_range_kg),
                          "samples_per_tick": scenario.samples_per_tick},
        "search_masses_kg": search,
        "interval": {
            "verdict": interval.verdict, "masses": len(interval.masses_kg), "cells": interval.cells,
            "uncovered_kg": [list(c) for c in interval.uncovered_kg], "timed_out": interval.timed_out,
            "max_spectral_radius": interval.max_spectral_radius, "worst_mass_kg": interval.worst_mass_kg,
            "spectral_radius_bound": interval.spectral_radius_bound, "elapsed_s": interval.elapsed_s},
        "stable": stable,
        "uses_K0": uses_k0,
        "largest_stable_K0_Ns_per_m": k0_max,
        "lowest_stable_rate_hz": rate_min,
        "encoder": bounds,
        "warnings": [],
    }


def format_sampled_report(doc: dict[str, Any]) -> str:
    """The sampled drive's analysis as text.

    Parameters
    ----------
    doc : dict
        :func:`certify_sampled`'s document.

    Returns
    -------
    str
        The report.
    """
    drive, conf = doc["drive"], doc["configuration"]
    lines = [
        f"certify: {doc['scenario']} on a sampled drive at {drive['rate_hz']:g} Hz "
        f"({conf['samples_per_tick']} samples a tick), method {conf['method']}"
        + (f", K0 = {conf['K0_Ns_per_m']:g} N s/m" if doc["uses_K0"] else ""),
        "",
    ]
    interval = doc["interval"]
    low, high = conf["mass_range_kg"]
    lines.append(f"The exact period map over m = {low:g} ... {high:g} kg ({interval['masses']} masses, "
                 f"{interval['cells']} cells proven, {interval['elapsed_s']:.1f} s): largest rho = "
                 f"{interval['max_spectral_radius']:.6g} at {interval['worst_mass_kg']:.4g} kg")
    unproven = len(interval["uncovered_kg"])
    ran_out = " when the time budget ran out (--time-budget)" if interval["timed_out"] else ""
    verdicts = {"certified": "certified linearly stable on the whole mass interval",
                "unstable": "NOT stable (rho >= 1 at some mass)",
                "inconclusive": f"inconclusive: stable at every mass evaluated, {unproven} cells not proven"
                                + ran_out}
    lines.append(f"Verdict: {verdicts[interval['verdict']]}")
    k0 = doc["largest_stable_K0_Ns_per_m"]
    if not doc["uses_K0"]:
        k0_text = f"not applicable ({conf['method']} has no phase-1 brake)"
    elif k0 is None:
        k0_text = "none found"
    else:
        k0_text = f"{k0:.4g} N s/m" + (" (the search's cap)" if k0 >= K0_CAP * conf["K0_Ns_per_m"] else "")
    lines.append(f"Largest K0 stable at {len(doc['search_masses_kg'])} masses at this rate: {k0_text}")
    rate = doc["lowest_stable_rate_hz"]
    gains = f"K0 = {conf['K0_Ns_per_m']:g} N s/m" if doc["uses_K0"] else "the configured gains"
    lines.append(f"Lowest drive rate stable with {gains}: "
                 + (f"{rate:g} Hz" if rate is not None else
                    "none up to the most samples a tick supported"))
    encoder = doc["encoder"]
    if encoder is not None:
        lines += [
            "",
            "The encoder's effect on the held estimate (worst mass; readings' errors as disturbances):",
            f"  quantisation q = {drive['encoder_resolution_m']:g} m: |error| <= "
            f"{encoder['quantisation_bound_N']:.4g} N  ((q/2)(|sum g| + sum |g|))",
            f"  noise sigma = {drive['position_noise_m']:g} m: RMS error {encoder['noise_rms_N']:.4g} N  "
            "(sigma sqrt(sum g^2))",
        ]
        worst = max(encoder["per_mass"], key=lambda p: p["l1_N_per_m"])
        lines.append(f"  sum |g| = {worst['l1_N_per_m']:.4g} N/m, sqrt(sum g^2) = "
                     f"{worst['l2_N_per_m']:.4g} N/m at m = {worst['mass_kg']:.4g} kg")
    lines += ["", "Not computed on a sampled drive: the paper's theorems, delay margins, gain suggestions, "
              "tracking times, and the other feedback variant (docs/drive.md)."]
    return "\n".join(lines)
