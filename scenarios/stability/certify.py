"""``teleop-scenario certify FILE``: the paper's stability certificate, a sharper one, delay margins, gains.

Five analyses of the scenario's gains over its mass range (``controller.mass_range_kg``), reported as text
(:mod:`scenarios.stability.report`) and, with ``--json FILE``, as a JSON document:

1. the paper's Sec. 3.2 as stated (the switching method only): Theorem 1 (truncation bound) and Theorem 2
   (LMIs 36 on the eight vertex matrices), from :mod:`scenarios.stability.paper`;
2. the spectral radius of the exact period map of the loop the cores simulate, for the configured
   feedback variant (both with ``--both``), over the whole slave-mass interval (grid plus a rigorous cell
   argument), with a quadratic Lyapunov certificate (:func:`scenarios.stability.interval.analyse_interval`);
3. the delay margin per direction at the worst mass, compared with offline runs;
4. a gain suggestion (never applied), with the range it searched and the force it asks for;
5. the tracking time constant (:mod:`scenarios.stability.tracking`), a warning when it exceeds
   ``--slow-s``, and then the least forceful gains that meet it, proven over the interval.

Every method of ``controller.method`` is analysed: the laws are linear, and a force sensor's noise is an
exogenous input, as F_E is. Progress goes to standard error.

Exit codes: 0, the configured variant is certified linearly stable on the whole mass interval (with the
scenario's constant link delays); 1, it is unstable at some mass; 3, inconclusive (stable at every mass
evaluated, not proven between all of them); 2, bad command line or scenario (the message names the file,
the key and the reason), or a ``--json`` file that cannot be written (the text report is still printed);
130, interrupted (Ctrl-C).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from common.config import SWITCHING_METHODS, LinkDirection, Scenario
from common.controller import control_law
from common.scenario_file import ConfigError, load_scenario
from common.signals import environment_walls
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED as EXIT_UNSTABLE
from runtime.exit_codes import EXIT_INCONCLUSIVE, EXIT_INTERRUPTED
from runtime.exit_codes import EXIT_OK as EXIT_CERTIFIED
from scenarios.prog import CERTIFY_PROG as PROG
from scenarios.progress import note_compiling
from scenarios.report.summary import summarize
from scenarios.stability.gains import GainSuggestion, suggest_gains
from scenarios.stability.interval import (
    DEFAULT_GRID,
    DEFAULT_MAX_POINTS,
    DEFAULT_TIME_BUDGET_S,
    IntervalAnalysis,
    analyse_interval,
)
from scenarios.stability.loop import delay_ticks, nonlinear_setting, with_changes
from scenarios.stability.margins import DEFAULT_MAX_DELAY_TICKS, DelayMargin, delay_margins
from scenarios.stability.paper import Theorem1Result, Theorem2Result, theorem1, theorem2
from scenarios.stability.report import format_report
from scenarios.stability.sampled import certify_sampled, format_sampled_report
from scenarios.stability.tracking import (
    DEFAULT_SLOW_S,
    TrackingSuggestion,
    TrackingTimes,
    suggest_tracking_gains,
    tracking_times,
)

#: Most initial masses of the sharper analysis: its whole budget of masses (``DEFAULT_MAX_POINTS``), so a
#: larger grid would leave none for the refinement. Each mass costs about 16 ms and 60 kB per variant
#: without link delays (about 0.3 s and 16 MB with 100 ticks of delay), so 3000 already take about 50 s,
#: the order of the default time budget; 10^8 would need gigabytes just to list the masses.
MAX_GRID = DEFAULT_MAX_POINTS

#: Longest delay scan. Every tick of delay adds a state to the loop's map (two master->slave), and the scan
#: computes the spectral radius at every delay up to it: measured on the paper's example, scanning to
#: 400 ticks takes about 20 s, and one delay of 1000 ticks alone about 10 s and 0.5 GB (2000: 40 s, 1.7 GB).
MAX_DELAY_TICKS = 1000

VARIANTS = ("held", "continuous")
DIRECTIONS = ("master_to_slave", "slave_to_master")

#: A gain change is suggested only if it widens the worst-case margin 1 - rho by at least this fraction.
SUGGESTION_MIN_GAIN = 0.01

#: The exit code of each verdict of the configured variant.
EXIT_CODES = {"certified": EXIT_CERTIFIED, "unstable": EXIT_UNSTABLE, "inconclusive": EXIT_INCONCLUSIVE}


def _finite(value: Any) -> Any:
    """JSON has no NaN or infinity, nor numpy types: convert, recursively."""
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, np.ndarray):
        return _finite(value.tolist())
    if isinstance(value, np.bool_ | bool):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        value = float(value)
        return value if math.isfinite(value) else None
    return value


def _not_covered(scenario: Scenario) -> list[str]:
    """Settings of the scenario that the linear analysis leaves out (it says so in the report)."""
    defaults = LinkDirection()
    extras = []
    if scenario.plant.slave_force_limit_N is not None:
        extras.append("plant.slave_force_limit_N (the analysis takes the actuator unsaturated)")
    if environment_walls(scenario.environment):
        extras.append("environment walls (the analysis is out of contact)")
    for direction in DIRECTIONS:
        link = getattr(scenario.link, direction)
        for name in link.__struct_fields__:
            if name != "delay_ms" and getattr(link, name) != getattr(defaults, name):
                extras.append(f"link.{direction}.{name} (only a constant delay is modelled)")
    if scenario.controller.method == "force_sensor" and scenario.controller.sensor_noise_N > 0:
        extras.append("controller.sensor_noise_N (an exogenous input, as F_E is)")
    return extras


def _estimator(scenario: Scenario) -> str:
    """The always-on method's estimator in words, for the report's header."""
    ctrl = scenario.controller
    if ctrl.method == "dob":
        return (f"observer g / (s + g) (m_n s v_S - u), m_n = {ctrl.dob_nominal_mass_kg:g} kg, "
                f"g = {ctrl.dob_cutoff_rad_s:g} rad/s")
    bandwidth = ("exact" if ctrl.sensor_cutoff_rad_s is None
                 else f"bandwidth {ctrl.sensor_cutoff_rad_s:g} rad/s")
    return f"force sensor, {bandwidth}, noise {ctrl.sensor_noise_N:g} N"


# ---------------------------------------------------------------------------------------------------------
# The analyses, as plain data
# ---------------------------------------------------------------------------------------------------------


def _theorem1_doc(result: Theorem1Result) -> dict[str, Any]:
    return {
        "lambda_max": result.lambda_max, "worst_mass_kg": result.worst_mass_kg, "theta": result.theta,
        "mu": result.mu, "terms_N": result.terms, "bound": result.bound,
        "true_tail_norm": result.true_tail_norm,
    }


def _theorem2_doc(result: Theorem2Result) -> dict[str, Any]:
    return {
        "feasible": result.feasible, "terms_N": result.terms, "alpha_range": list(result.alpha_range),
        "beta_range": list(result.beta_range), "gamma_range_per_kg": list(result.gamma_range),
        "vertex_spectral_radii": list(result.vertex_spectral_radii),
        "vertices": [v.tolist() for v in result.vertices],
        "omega": None if result.omega is None else result.omega.tolist(), "varsigma": result.varsigma,
        "reason": result.reason, "solver": result.solver,
    }


def _interval_doc(result: IntervalAnalysis) -> dict[str, Any]:
    lyap = result.lyapunov
    return {
        "verdict": result.verdict, "certified": result.certified, "mass_range_kg": list(result.mass_range_kg),
        "master_mass_kg": result.master_mass_kg, "delays_ticks": list(result.delays_ticks),
        "worst_mass_kg": result.worst_mass_kg, "max_spectral_radius": result.max_spectral_radius,
        "spectral_radius_bound": result.spectral_radius_bound, "masses_evaluated": len(result.masses_kg),
        "initial_grid": result.initial_grid, "cells": result.cells, "uncovered_kg": result.uncovered_kg,
        "timed_out": result.timed_out,
        "model_mismatch": result.model_mismatch, "elapsed_s": result.elapsed_s,
        "masses_kg": result.masses_kg, "spectral_radii": result.spectral_radii,
        "lyapunov": {
            "kind": lyap.kind, "covers_interval": lyap.covers_interval,
            "verified_masses": lyap.verified_masses,
            "failed_masses_kg": lyap.failed_masses_kg, "vertex_masses_kg": lyap.vertex_masses_kg,
            "worst_contraction": lyap.worst_contraction, "solver": lyap.solver, "reason": lyap.reason,
            "P": None if lyap.matrix is None else lyap.matrix,
            "state_scaling": None if lyap.scaling is None else lyap.scaling,
        },
    }


def _margin_doc(result: DelayMargin, requested_ticks: int) -> dict[str, Any]:
    return {
        "slave_mass_kg": result.slave_mass_kg, "margin_ticks": result.margin_ticks,
        "margin_s": result.margin_s, "checked_ticks": result.checked_ticks, "tick_s": result.tick_s,
        # No instability found, and fewer delays checked than asked for: the time budget ran out.
        "timed_out": result.margin_ticks is None and result.checked_ticks < requested_ticks,
        "requested_ticks": requested_ticks,
        "spectral_radius_at_zero": result.spectral_radii[0],
        "spectral_radius_at_margin": (
            None if result.margin_ticks is None or result.margin_ticks < 0
            else result.spectral_radii[result.margin_ticks]),
        "spectral_radius_above_margin": (
            None if result.margin_ticks is None else result.spectral_radii[result.margin_ticks + 1]),
        "derived_from": result.derived_from, "spot_checks": list(result.spot_checks),
    }


def _suggestion_doc(result: GainSuggestion, scenario: Scenario) -> dict[str, Any]:
    current_margin = 1.0 - result.current_worst_spectral_radius
    if current_margin > 0:
        change = result.margin > current_margin * (1.0 + SUGGESTION_MIN_GAIN)
    else:
        change = result.margin > 0
    ctrl = scenario.controller
    return {
        "feedback": result.feedback, "damping_key": result.damping_key, "K1": result.K1, "K2": result.K2,
        "worst_spectral_radius": result.worst_spectral_radius, "margin": result.margin,
        "worst_mass_kg": result.worst_mass_kg, "current": {
            "K1": ctrl.K1, "K2": ctrl.K2 if result.damping_key == "K2" else ctrl.tracking_damping_Ns_per_m,
            "worst_spectral_radius": result.current_worst_spectral_radius, "margin": current_margin,
        },
        "worth_changing": bool(change), "actuator_limit_N": result.actuator_limit_N,
        "K1_min": result.k1_min, "K1_max": result.k1_max, "K2_max": result.k2_max, "at_edge": result.at_edge,
        "span_m": result.span_m, "peak_m_per_s": result.peak_m_per_s, "force_N": result.force_N,
        "evaluations": result.evaluations, "note": result.note, "applied": False,
    }


def _tracking_doc(times: TrackingTimes, bound_s: float) -> dict[str, Any]:
    return {"masses_kg": list(times.masses_kg), "time_constants_s": list(times.time_constants_s),
            "worst_s": times.worst_s, "worst_mass_kg": times.worst_mass_kg, "bound_s": bound_s,
            "slow": times.worst_s > bound_s}


def _tracking_suggestion_doc(result: TrackingSuggestion | None, suggestion: GainSuggestion
                             ) -> dict[str, Any] | None:
    if result is None:
        return None
    return {"target_s": result.target_s, "damping_key": result.damping_key, "met": result.met,
            "K1": result.K1, "K2": result.K2, "time_constant_s": result.time_constant_s,
            "force_N": result.force_N, "k1_range": list(result.k1_range), "k2_range": list(result.k2_range),
            "actuator_limit_N": result.actuator_limit_N, "span_m": suggestion.span_m,
            "peak_m_per_s": suggestion.peak_m_per_s, "verdict": result.verdict, "proven": result.proven,
            "applied": False}


def _offline_check(scenario: Scenario, mass_kg: float, direction: str, ticks: int) -> dict[str, Any]:
    """Run the scenario as given (saturation, F_E, reference and all) with one delay set, at one mass."""
    delay_ms = ticks * scenario.tick_s * 1e3
    link = scenario.link
    other = "slave_to_master" if direction == "master_to_slave" else "master_to_slave"
    new_link = msgspec.structs.replace(
        link, **{direction: msgspec.structs.replace(getattr(link, direction), delay_ms=delay_ms),
                 other: msgspec.structs.replace(getattr(link, other), delay_ms=0.0)})
    run_scenario = msgspec.structs.replace(with_changes(scenario, slave_mass_kg=mass_kg), link=new_link)
    start = time.perf_counter()
    # The analysis alone needs no simulation; the batch engine's fast path runs it as run_offline would.
    from scenarios.batch.fast import run_offline_fast as run_offline

    run = run_offline(run_scenario)
    if run.interrupted:
        # run_offline keeps a run stopped by Ctrl-C as a shorter one; here it must stop the command.
        raise KeyboardInterrupt
    summary = summarize(run.trace, run_scenario, "offline")
    return {
        "direction": direction, "delay_ticks": ticks, "delay_ms": delay_ms, "slave_mass_kg": mass_kg,
        "stable": summary["stable"], "diverged_at_s": summary["diverged_at_s"],
        "tracking_max_abs_m": summary["tracking_max_abs_m"], "wall_s": time.perf_counter() - start,
    }


def certify(
    scenario: Scenario,
    *,
    source: str = "",
    grid: int = DEFAULT_GRID,
    mu: float | None = None,
    theta: float | None = None,
    simulate: bool = True,
    suggest_k1: bool = False,
    both: bool = False,
    slow_s: float = DEFAULT_SLOW_S,
    max_delay_ticks: int = DEFAULT_MAX_DELAY_TICKS,
    max_points: int = DEFAULT_MAX_POINTS,
    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run every analysis and return the JSON document of the report.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    source : str
        Where it came from, for the report.
    grid : int
        Initial log-spaced masses of the sharper analysis.
    mu, theta : float, optional
        Theorem 1's rate or vartheta (default mu = 1/2).
    simulate : bool
        Compare the configured variant's delay margin with offline runs.
    suggest_k1 : bool
        Let the gain suggestion vary K1 as well as the damping.
    both : bool
        Analyse both feedback variants of a switching method, not only the configured one.
    slow_s : float
        The bound on the tracking time constant: above it the report warns and suggests gains that meet
        it.
    max_delay_ticks : int
        Longest delay scanned.
    max_points : int
        Budget of masses for the sharper analysis.
    time_budget_s : float
        Wall-time budget of the sharper analysis, of the delay scan (per feedback variant) and of the
        tracking gains' search; what was established when it runs out is reported (an inconclusive
        verdict, a shorter scan).
    progress : callable, optional
        Called with the name of each analysis as it starts.

    Returns
    -------
    dict
        The document (plain data; numpy arrays as lists).

    Raises
    ------
    ValueError
        When the paper's theorems reject the inputs (e.g. a mu outside (0, 1)).
    """
    refusal = nonlinear_setting(scenario)
    if refusal:
        raise ValueError(refusal)
    if scenario.drive.kind == "sampled":
        doc = certify_sampled(scenario, grid=grid, time_budget_s=time_budget_s, progress=progress)
        verdict = doc["interval"]["verdict"]
        doc["source"] = source
        doc["verdict"] = {"verdict": verdict, "certified": verdict == "certified",
                          "exit_code": EXIT_CODES[verdict]}
        return _finite(doc)
    say = progress or (lambda _stage: None)
    started = time.perf_counter()
    ctrl = scenario.controller
    has_variants = ctrl.method in SWITCHING_METHODS
    variants = VARIANTS if both and has_variants else (ctrl.feedback,)
    timing: dict[str, float] = {}
    paper = None
    if ctrl.method == "switching":
        say("the paper's Theorems 1 and 2")
        clock = time.perf_counter()
        args = (ctrl.mass_range_kg, ctrl.K1, ctrl.K2, ctrl.period_s, ctrl.estimation_s)
        t1 = theorem1(*args, mu=mu, theta=theta)
        t2 = theorem2(*args, terms=t1.terms)
        paper = {"theorem1": _theorem1_doc(t1), "theorem2": _theorem2_doc(t2)}
        timing["paper_s"] = time.perf_counter() - clock
    delays = (delay_ticks(scenario.link.master_to_slave.delay_ms, scenario.timing.rate_hz),
              delay_ticks(scenario.link.slave_to_master.delay_ms, scenario.timing.rate_hz))
    lo, hi = ctrl.mass_range_kg
    loop: dict[str, IntervalAnalysis] = {}
    for variant in variants:
        say(f"the loop over {lo:g} ... {hi:g} kg ({variant if has_variants else ctrl.method}; at most "
            f"{time_budget_s:g} s)")
        clock = time.perf_counter()
        loop[variant] = analyse_interval(scenario, variant, grid=grid, max_points=max_points,
                                         delays_ticks=delays, time_budget_s=time_budget_s)
        timing[f"loop_{variant}_s"] = time.perf_counter() - clock
    margins: dict[str, dict[str, DelayMargin]] = {}
    clock = time.perf_counter()
    for variant in variants:
        say(f"delay margins at {loop[variant].worst_mass_kg:.4g} kg (up to {max_delay_ticks} ticks)")
        margins[variant] = delay_margins(
            scenario, feedback=variant, slave_mass_kg=loop[variant].worst_mass_kg, max_ticks=max_delay_ticks,
            deadline=time.perf_counter() + time_budget_s)
    timing["delay_margin_s"] = time.perf_counter() - clock
    offline: list[dict[str, Any]] = []
    if simulate:
        say("offline runs at the delay margins")
        clock = time.perf_counter()
        configured = margins[ctrl.feedback]
        for direction in DIRECTIONS:
            margin = configured[direction]
            if margin.margin_ticks is None:
                plan = [margin.checked_ticks]
            else:
                plan = [t for t in (margin.margin_ticks, margin.margin_ticks + 1) if t >= 0]
            for ticks in plan:
                record = _offline_check(scenario, margin.slave_mass_kg, direction, ticks)
                record["linear_prediction"] = "stable" if margin.spectral_radii[ticks] < 1.0 else "unstable"
                offline.append(record)
        timing["offline_s"] = time.perf_counter() - clock
    say("the gain suggestion")
    clock = time.perf_counter()
    suggestion = suggest_gains(scenario, ctrl.feedback, vary_k1=suggest_k1)
    timing["suggestion_s"] = time.perf_counter() - clock
    say("tracking time constants")
    clock = time.perf_counter()
    times = tracking_times(scenario)
    tracking = _tracking_doc(times, slow_s)
    warnings = []
    faster = None
    if tracking["slow"]:
        warnings.append(f"the slave closes a position error with a time constant of {times.worst_s:.3g} s at "
                        f"{times.worst_mass_kg:.3g} kg, above --slow-s {slow_s:g} s: certified, but slow "
                        "(section 5 suggests gains)")
        say(f"gains that track within {slow_s:g} s (at most {time_budget_s:g} s)")
        faster = suggest_tracking_gains(scenario, ctrl.feedback, slow_s, delays_ticks=delays, grid=grid,
                                        time_budget_s=time_budget_s)
    timing["tracking_s"] = time.perf_counter() - clock
    configured_result = loop[ctrl.feedback]
    timing["total_s"] = time.perf_counter() - started
    law_period_s = control_law(scenario).period_ticks * scenario.tick_s
    return _finite({
        "scenario": scenario.name, "source": source,
        "configuration": {
            "name": scenario.name, "method": ctrl.method, "has_variants": has_variants,
            "feedback": ctrl.feedback, "K0_Ns_per_m": ctrl.K0, "K1_N_per_m": ctrl.K1, "K2_Ns_per_m": ctrl.K2,
            "tracking_K2_Ns_per_m": ctrl.tracking_damping_Ns_per_m, "estimator": _estimator(scenario),
            "period_s": ctrl.period_s, "estimation_s": ctrl.estimation_s, "tick_s": scenario.tick_s,
            "law_period_s": law_period_s,
            "mass_range_kg": list(ctrl.mass_range_kg), "master_mass_kg": scenario.plant.master_mass_kg,
            "slave_mass_kg": scenario.plant.slave_mass_kg, "delays_ticks": list(delays),
            "operator": {"gain_N_per_m": scenario.operator.gain_N_per_m, "lead_s": scenario.operator.lead_s,
                         "lag_s": scenario.operator.lag_s},
            "not_covered": _not_covered(scenario),
        },
        "paper": paper,
        "loop": {variant: _interval_doc(result) for variant, result in loop.items()},
        "delay_margin": {
            variant: {d: _margin_doc(m, max_delay_ticks) for d, m in per.items()}
            for variant, per in margins.items()},
        "offline_delay_runs": offline,
        "gain_suggestion": _suggestion_doc(suggestion, scenario),
        "suggestion_min_gain": SUGGESTION_MIN_GAIN,
        "tracking": tracking,
        "tracking_suggestion": _tracking_suggestion_doc(faster, suggestion),
        "warnings": warnings,
        "verdict": {
            "variant": ctrl.feedback, "certified": configured_result.certified,
            "verdict": configured_result.verdict, "exit_code": EXIT_CODES[configured_result.verdict],
        },
        "timing_s": timing,
    })


# ---------------------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------------------


def _unwritable(name: str) -> str | None:
    """Why the file ``name`` cannot be written, or None.

    Checked before the analysis, which takes seconds, and without changing anything: an existing file
    is opened for writing without truncating it, a new one is tried as an unnamed file in its directory.
    """
    if not name:
        return "the path is empty"
    path = Path(name)
    if name.endswith(os.sep) or path.is_dir():
        return "it is a directory"
    parent = path.parent
    if not parent.is_dir():
        return f"{parent} is not a directory" if parent.exists() else f"no directory {parent}"
    try:
        if path.is_file():
            os.close(os.open(path, os.O_WRONLY))
        elif not path.exists():
            with tempfile.TemporaryFile(dir=parent):
                pass
    except OSError as error:
        return error.strerror or str(error)
    return None


def command_certify(args: argparse.Namespace) -> int:
    """Run ``certify`` from parsed arguments.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``certify``.

    Returns
    -------
    int
        The exit code: 0 certified, 1 unstable, 3 inconclusive, 2 bad input (or the JSON file could not be
        written), 130 interrupted.
    """
    try:
        scenario = load_scenario(args.file, args.set)
    except ConfigError as error:
        return bad_input(PROG, str(error))
    if args.grid < 2:
        return bad_input(PROG, f"--grid {args.grid}: need at least 2 masses (both ends of mass_range_kg)")
    if args.grid > MAX_GRID:
        return bad_input(PROG, f"--grid {args.grid}: at most {MAX_GRID}, the analysis's whole budget of "
                               "masses (each costs time and memory: about 16 ms and 60 kB per variant, far "
                               "more with link delays); a small grid suffices, as cells are split further "
                               "where the proof needs it")
    if args.max_delay_ticks < 0:
        return bad_input(PROG, f"--max-delay-ticks {args.max_delay_ticks}: must be >= 0")
    if args.max_delay_ticks > MAX_DELAY_TICKS:
        return bad_input(PROG, f"--max-delay-ticks {args.max_delay_ticks}: at most {MAX_DELAY_TICKS} (every "
                               "delay up to it is analysed, and a delay of 1000 ticks alone takes about "
                               "10 s and 0.5 GB; the cost grows with the cube of the delay)")
    if not args.time_budget > 0:
        return bad_input(PROG, f"--time-budget {args.time_budget}: must be a positive number of seconds")
    if not (args.slow_s > 0 and math.isfinite(args.slow_s)):
        return bad_input(PROG, f"--slow-s {args.slow_s}: must be a positive number of seconds")
    if args.mu is not None and args.theta is not None:
        return bad_input(PROG, "give --mu or --theta, not both (they determine each other through "
                               "lambda_max)")
    if args.json is not None:
        problem = _unwritable(args.json)
        if problem:
            return bad_input(PROG, f"--json {args.json}: cannot write: {problem}")
    try:
        return _certify_and_report(args, scenario)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _stage_printer() -> Callable[[str], None]:
    """Progress for certify: each analysis as it starts, with the time since the first, on standard error."""
    start = time.perf_counter()

    def stage(text: str) -> None:
        print(f"{PROG}: {time.perf_counter() - start:5.1f} s: {text} ...", file=sys.stderr, flush=True)

    return stage


def _certify_and_report(args: argparse.Namespace, scenario: Scenario) -> int:
    """The analysis, its JSON file and its text report, for :func:`command_certify`."""
    if not args.no_simulate:
        note_compiling(not args.quiet, [scenario])
    try:
        doc = certify(
            scenario, source=str(args.file), grid=args.grid, mu=args.mu, theta=args.theta,
            simulate=not args.no_simulate, suggest_k1=args.suggest_k1, both=args.both, slow_s=args.slow_s,
            max_delay_ticks=args.max_delay_ticks, time_budget_s=args.time_budget,
            progress=None if args.quiet else _stage_printer(),
        )
    except ValueError as error:
        return bad_input(PROG, f"{args.file}: {error}")
    problem = None
    if args.json is not None:
        try:
            Path(args.json).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        except OSError as error:
            # Checked before the analysis, yet it can still fail (a full disk): keep the results on screen.
            problem = f"--json {args.json}: cannot write: {error.strerror or error}"
    if not args.quiet:
        print(format_sampled_report(doc) if "drive" in doc else format_report(doc))
    if problem:
        return bad_input(PROG, problem)
    return int(doc["verdict"]["exit_code"])


def add_certify_parser(verbs: argparse._SubParsersAction) -> None:
    """Register the ``certify`` sub-command.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command group of ``teleop-scenario``.
    """
    certify_parser = verbs.add_parser(
        "certify",
        help="stability analysis of a scenario's gains over its mass range",
        description=(
            "The paper's certificate (Theorems 1-2), a sharper analysis of the loop that is simulated (the "
            "configured feedback variant, the whole mass interval), delay margins, a gain suggestion and the "
            "tracking time constant, with gains that meet --slow-s. Progress goes to standard error. Exit 0 "
            "if the configured variant is certified linearly stable, 1 if it is unstable, 3 if inconclusive, "
            "2 on bad input, 130 if interrupted. See docs/stability.md."
        ),
    )
    certify_parser.add_argument("file", metavar="FILE", help="the scenario (TOML)")
    certify_parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                                help="override a key of the file, as for run (repeatable)")
    certify_parser.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    certify_parser.add_argument("--grid", type=int, default=DEFAULT_GRID, metavar="N",
                                help="initial log-spaced masses of the sharper analysis (default "
                                     f"{DEFAULT_GRID}, at most {MAX_GRID}); cells are split further where "
                                     "the proof needs it")
    certify_parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    certify_parser.add_argument("--mu", type=float, help="Theorem 1's rate mu in (0, 1) (default 0.5)")
    certify_parser.add_argument("--theta", type=float,
                                help="Theorem 1's vartheta (> lambda_max), instead of --mu")
    certify_parser.add_argument("--max-delay-ticks", type=int, default=DEFAULT_MAX_DELAY_TICKS, metavar="N",
                                help=f"longest delay scanned (default {DEFAULT_MAX_DELAY_TICKS} ticks, at "
                                     f"most {MAX_DELAY_TICKS})")
    certify_parser.add_argument("--time-budget", type=float, default=DEFAULT_TIME_BUDGET_S, metavar="S",
                                help="wall-time budget of the sharper analysis, and of the delay scan, per "
                                     f"feedback variant (default {DEFAULT_TIME_BUDGET_S:g} s); cells still "
                                     "unproven then make it inconclusive, and the delay scan reports the "
                                     "delays it reached")
    certify_parser.add_argument("--no-simulate", action="store_true",
                                help="skip the offline runs that the delay margin is compared with")
    certify_parser.add_argument("--suggest-k1", action="store_true",
                                help="let the gain suggestion vary K1 as well as the damping")
    certify_parser.add_argument("--both", action="store_true",
                                help="analyse both feedback variants of a switching method, not only the "
                                     "configured one")
    certify_parser.add_argument("--slow-s", type=float, default=DEFAULT_SLOW_S, metavar="S",
                                help="warn when the slave's tracking time constant exceeds S seconds, and "
                                     f"suggest gains that meet it (default {DEFAULT_SLOW_S:g})")
    certify_parser.set_defaults(handler=command_certify)
