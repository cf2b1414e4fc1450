"""summary.json: the figures of a run, computed from its trace alone, and their description in words."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from common.config import Scenario
from common.safety import ESTOP, FADING, SAFE
from common.wire import REJECTIONS
from scenarios.report.metrics import error_statistics, first_unstable_index, latency_quantiles_ms
from scenarios.report.trace import DIRECTIONS, StationRecord, Trace
from scenarios.whole_file import write_whole


def summarize(trace: Trace, scenario: Scenario, mode: str) -> dict[str, Any]:
    """Compute the summary of a run.

    Errors are sampled on the tick grid t_k, k = 0 ... N - 1 (N = duration_s * rate_hz), from the states at
    t_k and the memory after any update at t_k; the final positions are those at t_N = duration_s.

    Parameters
    ----------
    trace : Trace
        The run's signals; it holds N + 1 samples when the run completed.
    scenario : Scenario
        The scenario that was run.
    mode : str
        ``"offline"`` or ``"realtime"``.

    Returns
    -------
    dict
        The summary, flat numbers in SI units plus the ``link`` table.
    """
    n = scenario.ticks
    grid = trace.tick < n
    unstable = first_unstable_index(
        scenario.limits.position_bound_m,
        [trace.master_position_m, trace.slave_position_m],
        [trace.master_velocity_m_per_s, trace.slave_velocity_m_per_s, trace.held_estimate_N,
         trace.displayed_force_N],
    )
    tracking = error_statistics(trace.master_position_m[grid] - trace.slave_position_m[grid])
    estimate = error_statistics(trace.estimate_error_N[grid])
    displayed = error_statistics(trace.displayed_force_N[grid] - trace.environment_force_N[grid])
    final = len(trace) - 1  # the sample at t_N when the run completed
    summary: dict[str, Any] = {
        "scenario": scenario.name,
        "mode": mode,
        "duration_s": scenario.duration_s,
        "rate_hz": scenario.timing.rate_hz,
        "seed": scenario.seed,
        "stable": unstable is None,
        "completed": bool(len(trace) and trace.tick[-1] == n),
        "samples": len(trace),
        "master_restarts": trace.master_epochs - 1,
        "diverged_at_s": None if unstable is None else float(trace.time_s[unstable]),
        "ticks": n,
        "method": scenario.controller.method,
        "feedback": scenario.controller.feedback,
        "master_mass_kg": scenario.plant.master_mass_kg,
        "slave_mass_kg": scenario.plant.slave_mass_kg,
        "tracking_rmse_m": tracking[0],
        "tracking_max_abs_m": tracking[1],
        "final_master_position_m": float(trace.master_position_m[final]) if len(trace) else math.nan,
        "final_slave_position_m": float(trace.slave_position_m[final]) if len(trace) else math.nan,
        "estimate_rmse_N": estimate[0],
        "estimate_max_abs_N": estimate[1],
        "displayed_rmse_N": displayed[0],
        "displayed_max_abs_N": displayed[1],
        "final_environment_force_N": float(trace.environment_force_N[final]) if len(trace) else math.nan,
        "final_held_estimate_N": float(trace.held_estimate_N[final]) if len(trace) else math.nan,
        "final_displayed_force_N": float(trace.displayed_force_N[final]) if len(trace) else math.nan,
        "safety": safety(trace),
        "link": {},
    }
    for direction in DIRECTIONS:
        record = trace.links[direction]
        summary["link"][direction] = {
            "sent": record.sent,
            "delivered": record.delivered,
            "dropped": record.dropped,
            "in_flight_at_end": record.in_flight,
            "latency_ms": latency_quantiles_ms(record.latency_ns),
        }
    return summary


#: The state each station is in without valid input: the slave holds, the master fades.
SAFE_STATES = {"master": FADING, "slave": SAFE}


def safety(trace: Trace) -> dict[str, dict[str, Any]]:
    """What each station's safety logic did during the run, from its Status messages.

    The run is the master's span on the trace (its first to its last state); a station's start-up before
    it first ran, and its shutdown after the master's last state, are not part of it.

    Parameters
    ----------
    trace : Trace
        The run's signals.

    Returns
    -------
    dict
        Per station: ``safe_entries`` (how often it entered its safe state: the slave's hold, the
        master's fade), ``safe_s`` (time out of ``running``), ``estop_s`` (time in the emergency stop)
        and ``rejected`` (its inputs refused, by reason).
    """
    end_s = float(trace.time_s[-1]) if len(trace) else 0.0
    figures = {}
    for station, safe_state in SAFE_STATES.items():
        record = trace.stations.get(station, StationRecord())
        stretches = record.stretches(end_s)
        figures[station] = {
            "safe_entries": record.entries(safe_state, end_s),
            "safe_s": sum(s.end_s - s.start_s for s in stretches),
            "estop_s": sum(s.states_s.get(ESTOP, 0.0) for s in stretches),
            "rejected": {reason: record.rejected.get(reason, 0) for reason in REJECTIONS},
        }
    return figures


def safety_line(summary: dict[str, Any]) -> str | None:
    """The safety events of a run in one line, or None when there were none.

    Parameters
    ----------
    summary : dict
        From :func:`summarize`.

    Returns
    -------
    str or None
        E.g. ``"SAFETY: slave safe 1 time (0.449 s); master fading 1 time (0.449 s)"``.
    """
    events = []
    for station, safe_state in SAFE_STATES.items():
        figures = summary.get("safety", {}).get(station)
        if not figures or not (figures["safe_entries"] or figures["safe_s"] > 0):
            continue
        text = f"{station} {safe_state} {figures['safe_entries']} time(s)"
        if figures["estop_s"] > 0:
            text += f", emergency stop {figures['estop_s']:.3g} s"
        events.append(f"{text} ({figures['safe_s']:.3g} s out of running)")
    return "SAFETY: " + "; ".join(events) if events else None


def describe(summary: dict[str, Any], wall_s: float) -> str:
    """A summary in words: the verdict, the speed, and the tracking, estimate and displayed errors.

    Parameters
    ----------
    summary : dict
        From :func:`summarize`.
    wall_s : float
        How long the run took in wall time; 0 leaves the speed out (a report from a recording).

    Returns
    -------
    str
        Four lines, as ``teleop-scenario run`` and ``report`` print them.
    """
    verdict = "stable" if summary["stable"] else f"UNSTABLE, diverged at t = {summary['diverged_at_s']} s"
    if not summary["completed"]:
        verdict += " (run not completed)"
    if summary.get("master_restarts"):
        verdict += (f"; the master restarted {summary['master_restarts']} time(s): the figures are its "
                    "longest run's")
    events = safety_line(summary)
    if events:
        verdict += f"; {events}"
    speed = ""
    if wall_s > 0:
        ratio = summary["duration_s"] / wall_s
        # Two digits below 10: a real-time run (0.71x) or a first run that compiles (0.38x) is not "0x".
        speed = f", {ratio:.0f}x real time" if ratio >= 10 else f", {ratio:.2g}x real time"
    return "\n".join([
        f"{summary['scenario']} ({summary['mode']}, {summary['duration_s']:g} s at {summary['rate_hz']:g} Hz"
        f"{speed}): {verdict}",
        f"  tracking   RMSE {summary['tracking_rmse_m']:.4g} m, max {summary['tracking_max_abs_m']:.4g} m; "
        f"final x_M = {summary['final_master_position_m']:.4g} m, "
        f"x_S = {summary['final_slave_position_m']:.4g} m",
        f"  estimate   RMSE {summary['estimate_rmse_N']:.4g} N, max {summary['estimate_max_abs_N']:.4g} N",
        f"  displayed  RMSE {summary['displayed_rmse_N']:.4g} N, max {summary['displayed_max_abs_N']:.4g} N",
    ])


def _plain(value: Any) -> Any:
    """A numpy scalar as the Python number it holds."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not a summary figure")


#: JSON has no NaN or infinity: msgspec writes them as null.
_ENCODER = msgspec.json.Encoder(enc_hook=_plain)


def write_summary(summary: dict[str, Any], path: Path) -> None:
    """Write the summary as JSON, with non-finite numbers as null, in one step.

    It is written beside ``path`` first and renamed into place, so that a process ended while writing
    (a sweep's worker stopped by Ctrl-C) leaves no half-written summary to be read as a result.

    Parameters
    ----------
    summary : dict
        From :func:`summarize`.
    path : Path
        The file to write.

    Raises
    ------
    OSError
        When it cannot be written; ``filename`` is ``path`` (not the partial file).
    """
    document = msgspec.json.format(_ENCODER.encode(summary), indent=2) + b"\n"
    write_whole(path, lambda partial: partial.write_bytes(document))
