"""The text report of ``teleop-scenario certify``, from its JSON document (:func:`certify.certify`)."""

from __future__ import annotations

import math
import textwrap
from typing import Any

#: Width of the text report.
REPORT_WIDTH = 110

_VERDICTS = {
    "certified": "CERTIFIED stable for every mass of the interval",
    "unstable": "UNSTABLE at some mass of the interval",
    "inconclusive": "stable at every grid mass, NOT proven between all of them",
}


def format_report(doc: dict[str, Any]) -> str:
    """The readable report of a certify document.

    Parameters
    ----------
    doc : dict
        From :func:`scenarios.stability.certify.certify`.

    Returns
    -------
    str
        Several lines of text.
    """
    cfg = doc["configuration"]
    lines = _header_lines(cfg)
    lines += _paper_lines(doc["paper"], cfg)
    lines += _loop_lines(doc["loop"], cfg)
    lines += _delay_lines(doc["delay_margin"], doc["offline_delay_runs"], cfg)
    lines += _suggestion_lines(doc["gain_suggestion"], doc["suggestion_min_gain"])
    lines += _tracking_lines(doc["tracking"], doc["tracking_suggestion"])
    verdict = doc["verdict"]
    word = "CERTIFIED" if verdict["certified"] else "NOT CERTIFIED"
    lines += [""] + [f"WARNING: {warning}" for warning in doc["warnings"]]
    lines += [
        f"Verdict: {word} ({_label(verdict['variant'], cfg)}: {verdict['verdict']}); "
        f"exit {verdict['exit_code']}.",
        "What this claims and what it does not: docs/stability.md. "
        f"({doc['timing_s']['total_s']:.1f} s)",
    ]
    return "\n".join(_wrap(line) for line in lines)


def _wrap(line: str) -> str:
    """Wrap a long line, continuing under its own indentation plus two spaces."""
    if len(line) <= REPORT_WIDTH:
        return line
    indent = " " * (len(line) - len(line.lstrip()) + 2)
    return textwrap.fill(line, REPORT_WIDTH, subsequent_indent=indent, break_on_hyphens=False)


def _label(variant: str, cfg: dict[str, Any]) -> str:
    """A variant as the report names it: the feedback variant, or the method that has none."""
    if not cfg["has_variants"]:
        return f"method {cfg['method']}"
    return f"{variant}, the configured variant" if variant == cfg["feedback"] else variant


def _decay_time(rho: float, period_s: float) -> str:
    """How fast the slowest mode decays (or grows), in words."""
    if rho <= 0:
        return "decays at once"
    if rho == 1:
        return "neither decays nor grows"
    rate = period_s / abs(math.log(rho))
    return f"{'decays' if rho < 1 else 'GROWS'} e-fold in {rate:.3g} s"


def _header_lines(cfg: dict[str, Any]) -> list[str]:
    lo, hi = cfg["mass_range_kg"]
    lines = [f"{cfg['name']}: stability for slave masses {lo:g} ... {hi:g} kg, "
             f"master {cfg['master_mass_kg']:g} kg"]
    if cfg["has_variants"]:
        lines += [
            f"  method {cfg['method']}: K0 = {cfg['K0_Ns_per_m']:g} N s/m, K1 = {cfg['K1_N_per_m']:g} N/m, "
            f"K2 = {cfg['K2_Ns_per_m']:g} N s/m, T = {cfg['period_s'] * 1e3:g} ms, "
            f"T0 = {cfg['estimation_s'] * 1e3:g} ms, tick {cfg['tick_s'] * 1e3:g} ms",
            f"  configured feedback \"{cfg['feedback']}\"; constant link delays {cfg['delays_ticks'][0]} "
            f"ticks master->slave, {cfg['delays_ticks'][1]} ticks slave->master",
        ]
    else:
        lines += [
            f"  method {cfg['method']}: always-on PD K1 = {cfg['K1_N_per_m']:g} N/m, tracking_K2 = "
            f"{cfg['tracking_K2_Ns_per_m']:.4g} N s/m; {cfg['estimator']}; tick {cfg['tick_s'] * 1e3:g} ms",
            f"  constant link delays {cfg['delays_ticks'][0]} ticks master->slave, {cfg['delays_ticks'][1]} "
            "ticks slave->master",
        ]
    if cfg["not_covered"]:
        lines.append(f"  NOTE: the linear analysis below leaves out {'; '.join(cfg['not_covered'])}")
    return lines


def _paper_lines(paper: dict[str, Any] | None, cfg: dict[str, Any]) -> list[str]:
    heading = "1. The paper's certificate (Sec. 3.2: the idealised tracking-error model, eqs. 14-36)"
    if paper is None:
        return ["", heading, f"   not applicable: it is the switching method's model, and the method is "
                             f"{cfg['method']}; section 2 analyses the loop that runs"]
    t1, t2 = paper["theorem1"], paper["theorem2"]
    radii = ", ".join(f"Gamma_{i + 1} {r:.4g}" for i, r in enumerate(t2["vertex_spectral_radii"]))
    lines = [
        "",
        heading,
        f"   Theorem 1: lambda_max = {t1['lambda_max']:.6g} (at m = {t1['worst_mass_kg']:g} kg), "
        f"theta = {t1['theta']:.6g}, mu = {t1['mu']:.4g}, N = {t1['terms_N']}",
        f"              bound mu^N / (1 - mu) = {t1['bound']:.3g}; true tail norm {t1['true_tail_norm']:.3g}",
        f"   Theorem 2: LMIs (36) on the eight vertices (factor 3 included): "
        f"{'FEASIBLE' if t2['feasible'] else 'INFEASIBLE'}",
        f"              vertex spectral radii: {radii}",
    ]
    if t2["feasible"]:
        lines.append(f"              certificate: varsigma = {t2['varsigma']:.6g}, Omega = {t2['omega']}")
    lines.append(f"              {t2['reason']}")
    return lines


def _loop_lines(loop: dict[str, Any], cfg: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "2. The loop as simulated: the cores' exact tick maps, linearised (operator and actuator",
        "   unsaturated, no wall contact, x_ref = F_E = 0); rho = spectral radius of the map over one period",
        f"   of the law ({cfg['law_period_s'] * 1e3:g} ms)",
    ]
    if cfg["has_variants"] and len(loop) == 1:
        lines.append("   (the configured feedback variant only; --both analyses the other too)")
    for variant, res in loop.items():
        rho = res["max_spectral_radius"]
        lines += [
            f"   {_label(variant, cfg)}: {_VERDICTS[res['verdict']]}",
            f"      worst mass {res['worst_mass_kg']:.4g} kg: rho = {rho:.6f} "
            f"(slowest mode {_decay_time(rho, cfg['law_period_s'])})",
        ]
        if res["verdict"] == "certified":
            lines.append(f"      proven over the interval: rho <= {res['spectral_radius_bound']:.7f} "
                         f"({res['masses_evaluated']} masses, started from {res['initial_grid']}; "
                         f"{res['cells']} cells)")
        elif res["verdict"] == "inconclusive":
            gaps = ", ".join(f"[{a:.4g}, {b:.4g}] kg" for a, b in res["uncovered_kg"][:4])
            more = " ..." if len(res["uncovered_kg"]) > 4 else ""
            why = " (the time budget ran out: see --time-budget)" if res["timed_out"] else ""
            lines.append(f"      not proven on: {gaps}{more}{why}")
        lyap = res["lyapunov"]
        lines.append(f"      Lyapunov certificate: {lyap['kind']}: {lyap['reason']}")
    return lines


def _delay_lines(margins: dict[str, Any], runs: list[dict[str, Any]], cfg: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "3. Delay margin: the largest constant one-way delay in whole ticks (the runtimes deliver at tick",
        "   boundaries), the other direction at zero, at the worst mass",
    ]
    for variant, per in margins.items():
        name = variant if cfg["has_variants"] else cfg["method"]
        for direction, m in per.items():
            arrow = "master->slave" if direction == "master_to_slave" else "slave->master"
            tick_ms = m["tick_s"] * 1e3
            if m["margin_ticks"] is None:
                text = (f"no instability for any delay 0 ... {m['checked_ticks']} ticks "
                        f"({m['checked_ticks'] * tick_ms:g} ms)")
                if m.get("timed_out"):
                    text += (f"; the time budget ran out before {m['requested_ticks']} ticks "
                             "(see --time-budget)")
            elif m["margin_ticks"] < 0:
                text = "unstable already without delay"
            else:
                text = (f"{m['margin_ticks']} ticks = {m['margin_ticks'] * tick_ms:g} ms "
                        f"(rho {m['spectral_radius_at_margin']:.5f}; at {m['margin_ticks'] + 1} ticks "
                        f"rho {m['spectral_radius_above_margin']:.5f})")
            lines.append(f"   {name:12s} {arrow} at {m['slave_mass_kg']:.4g} kg: {text}")
            if m["derived_from"]:
                checks = ", ".join(map(str, m["spot_checks"]))
                lines.append(f"   {'':12s} (the spectrum of slave->master: the master is time invariant, "
                             "so a delay moves between directions by shifting its clock; recomputed at "
                             f"{checks} ticks and equal)")
    if runs:
        lines.append("   offline runs of the scenario as given (reference, F_E and saturation included):")
    for run in runs:
        outcome = "stable" if run["stable"] else f"diverged at {run['diverged_at_s']:g} s"
        agree = "agrees" if (run["linear_prediction"] == "stable") == run["stable"] else "DISAGREES"
        lines.append(f"      {run['direction']} {run['delay_ticks']} ticks at {run['slave_mass_kg']:.4g} kg: "
                     f"{outcome} (linear analysis: {run['linear_prediction']}; {agree})")
    return lines


def _force_text(force_N: float, s: dict[str, Any]) -> str:
    """The PD force a suggestion asks for, against the actuator limit or its absence."""
    limit = s["actuator_limit_N"]
    within = (f"within the {limit:g} N actuator limit" if limit is not None
              else "no actuator limit configured (plant.slave_force_limit_N)")
    return (f"asks for {force_N:.4g} N at an error of the reference's {s['span_m']:.3g} m span moving at the "
            f"master's peak {s['peak_m_per_s']:.3g} m/s; {within}")


def _suggestion_lines(s: dict[str, Any], min_gain: float) -> list[str]:
    cur, key = s["current"], s["damping_key"]
    if s["worth_changing"]:
        widen = (s["margin"] / cur["margin"] - 1.0) * 100.0 if cur["margin"] > 0 else math.inf
        advice = f"   worth trying: the worst-case margin widens by {widen:.3g} %"
    else:
        advice = (f"   keep the current gains: nothing in the range widens the worst-case margin by "
                  f"{min_gain * 100:g} % or more")
    k1_range = (f"K1 in [{s['K1_min']:.4g}, {s['K1_max']:.4g}] N/m" if s["K1_max"] > s["K1_min"]
                else f"K1 = {s['K1']:.4g} N/m (--suggest-k1 varies it)")
    lines = [
        "",
        f"4. Gain suggestion ({s['feedback']}, worst case over the mass range; not applied)",
        f"   current  K1 = {cur['K1']:g}, {key} = {cur['K2']:.4g}: "
        f"worst rho {cur['worst_spectral_radius']:.6f}, margin 1 - rho = {cur['margin']:.3g}",
        f"   best     K1 = {s['K1']:.4g}, {key} = {s['K2']:.4g}: "
        f"worst rho {s['worst_spectral_radius']:.6f} at {s['worst_mass_kg']:.4g} kg, "
        f"margin {s['margin']:.3g}",
        advice,
        f"   searched {k1_range}, {key} in [0, {s['K2_max']:.4g}] N s/m"
        + (f"; the best lies at {s['at_edge']} of that range" if s["at_edge"] else ""),
        f"   the best {_force_text(s['force_N'], s)}",
    ]
    return lines


def _tracking_lines(tracking: dict[str, Any], suggestion: dict[str, Any] | None) -> list[str]:
    times = ", ".join(f"{t:.3g} s at {m:.3g} kg" for m, t in zip(tracking["masses_kg"],
                                                                 tracking["time_constants_s"], strict=True))
    lines = [
        "",
        "5. Tracking: how fast the slave closes a position error on a master at rest (the slave's own loop;",
        "   the operator's and master's own modes aside)",
        f"   time constant {times}",
        f"   slowest {tracking['worst_s']:.3g} s at {tracking['worst_mass_kg']:.3g} kg; bound --slow-s "
        f"{tracking['bound_s']:g} s: {'EXCEEDED' if tracking['slow'] else 'met'}",
    ]
    if suggestion is None:
        return lines
    key = suggestion["damping_key"]
    k1_lo, k1_hi = suggestion["k1_range"]
    k2_lo, k2_hi = suggestion["k2_range"]
    searched = f"   searched K1 in [{k1_lo:.4g}, {k1_hi:.4g}] N/m, {key} in [{k2_lo:g}, {k2_hi:.4g}] N s/m"
    gains = f"K1 = {suggestion['K1']:.4g} N/m, {key} = {suggestion['K2']:.4g} N s/m"
    if not suggestion["met"]:
        lines += [f"   no gains in the range track within {suggestion['target_s']:g} s"
                  + (" within the actuator limit" if suggestion["actuator_limit_N"] is not None else ""),
                  f"   the fastest found: {gains}, {suggestion['time_constant_s']:.3g} s; it "
                  f"{_force_text(suggestion['force_N'], suggestion)}", searched]
        return lines
    proof = {"certified": "the loop with them is CERTIFIED over the mass range",
             "unstable": "but the loop with them is UNSTABLE at some mass",
             "inconclusive": "but the loop with them is not proven over the whole mass range",
             None: "not proven (the time budget ran out)"}[suggestion["verdict"]]
    lines += [f"   to track within {suggestion['target_s']:g} s: {gains} (slowest "
              f"{suggestion['time_constant_s']:.3g} s; the least forceful found); {proof}",
              f"   it {_force_text(suggestion['force_N'], suggestion)}", searched]
    return lines
