"""report.png: what a run did, drawn from its trace."""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from scenarios.report.trace import Trace
from scenarios.whole_file import write_whole

if TYPE_CHECKING:  # matplotlib is imported only when a report is drawn
    from matplotlib.figure import Figure

#: Periods shown in the zoomed panel.
ZOOM_PERIODS = 5


def _force_limits(trace: Trace, window: np.ndarray | slice = slice(None)) -> tuple[float, float]:
    """A y-range that shows the true force and the held estimate; displayed spikes may be clipped."""
    finite = np.concatenate([trace.environment_force_N[window], trace.held_estimate_N[window]])
    finite = finite[np.isfinite(finite)]
    if finite.size == 0:
        return -1.0, 1.0
    low, high = float(finite.min()), float(finite.max())
    margin = max(0.15 * (high - low), 0.05)
    return low - margin, high + margin


#: How each station's stretches out of ``running`` are shaded: colour, legend entry, and the part of the
#: panel's height (the slave's upper half, the master's lower), so that the two never overlap into a
#: colour of their own.
SHADES = {"slave": ("tab:red", "slave out of running (safe hold, e-stop): upper half", (0.5, 1.0)),
          "master": ("tab:purple", "master out of running (fading, e-stop): lower half", (0.0, 0.5))}
#: Curves drawn over one another are told apart by width and order, never by transparency: two
#: translucent colours on top of each other make a third that no legend entry names. The held estimate
#: is a wide band underneath, the displayed force a thin line on top of it, the true F_E dashed black.
HELD = {"color": "tab:orange", "lw": 3.0, "zorder": 2}
DISPLAYED = {"color": "tab:green", "lw": 1.0, "zorder": 3}
TRUE = {"color": "black", "ls": "--", "lw": 1.2, "zorder": 4}


def _shade_safety(axes: Any, trace: Trace) -> None:
    """Shade each station's stretches out of ``running`` on every time panel, with a legend entry on each."""
    end_s = float(trace.time_s[-1]) if len(trace) else 0.0
    for station, (colour, label, (low, high)) in SHADES.items():
        record = trace.stations.get(station)
        stretches = record.stretches(end_s) if record is not None else []
        for ax in axes:
            for i, stretch in enumerate(stretches):
                ax.axvspan(stretch.start_s, stretch.end_s, low, high, color=colour, alpha=0.15, lw=0,
                           label=label if i == 0 else None)
    for ax in axes:
        ax.legend(loc="best", fontsize=8)


def report_figure(trace: Trace, summary: dict[str, Any], period_s: float) -> Figure:
    """The report of a run, as a figure.

    Panels: positions with the reference; the true, held-estimate and displayed force; tracking error;
    force errors; a zoom on the last few periods with the phase; and force against position, what the
    operator feels (the displayed force against x_M) beside what the environment does (F_E against x_S),
    so that a wall's apparent stiffness shows as the slope of the one against the other's.

    Parameters
    ----------
    trace : Trace
        The run's signals.
    summary : dict
        Its summary (for the title and figures).
    period_s : float
        The switching period T, for the zoom.

    Returns
    -------
    Figure
        The figure, every curve and every shaded band of it named in a legend.
    """
    t = trace.time_s
    # matplotlib takes 0.4 s to import: only runs that draw a report pay for it.
    from matplotlib.figure import Figure

    # A figure of its own, not pyplot's: no backend is chosen and no display is needed (the stations'
    # hosts, CI), and the figure is freed with its last reference. The margins are fixed, since
    # constrained layout measures every tick label before drawing and doubles the drawing time.
    fig = Figure(figsize=(11, 17))
    fig.subplots_adjust(left=0.08, right=0.92, bottom=0.03, top=0.965, hspace=0.4)
    axes = fig.subplots(6, 1)
    verdict = "stable" if summary["stable"] else f"UNSTABLE (diverged at {summary['diverged_at_s']} s)"
    fig.suptitle(
        f"{summary['scenario']} ({summary['mode']}, method {summary['method']}, "
        f"feedback {summary['feedback']}, "
        f"m_S = {summary['slave_mass_kg']} kg): {verdict}"
    )

    ax = axes[0]
    ax.plot(t, trace.reference_m, "k:", label="x_ref (operator's intent)")
    ax.plot(t, trace.master_position_m, label="x_M master")
    ax.plot(t, trace.slave_position_m, label="x_S slave")
    ax.set_ylabel("position [m]")

    ax = axes[1]
    ax.plot(t, trace.held_estimate_N, **HELD, label="held estimate F̄ (wide)")
    ax.plot(t, trace.displayed_force_N, **DISPLAYED, label="displayed on master (thin, on top)")
    ax.plot(t, trace.environment_force_N, **TRUE, label="true F_E")
    ax.set_ylim(*_force_limits(trace))
    ax.set_ylabel("force [N]")

    ax = axes[2]
    ax.plot(t, trace.master_position_m - trace.slave_position_m, label="x_M - x_S")
    ax.set_ylabel("x_M - x_S [m]")
    ax.set_title(f"tracking error: RMSE {summary['tracking_rmse_m']:.3g} m, "
                 f"max {summary['tracking_max_abs_m']:.3g} m", fontsize=10)

    ax = axes[3]
    ax.plot(t, trace.held_estimate_N - trace.environment_force_N, **HELD, label="held - true (wide)")
    ax.plot(t, trace.displayed_force_N - trace.environment_force_N, **DISPLAYED,
            label="displayed - true (thin, on top)")
    largest_N = float(summary["estimate_max_abs_N"] or 0.0)
    limit = 4.0 * (largest_N if math.isfinite(largest_N) and largest_N > 1e-3 else 1e-3)
    ax.set_ylim(-limit, limit)
    ax.set_ylabel("force error [N]")
    ax.set_title(f"estimate error: RMSE {summary['estimate_rmse_N']:.3g} N; "
                 f"displayed error: RMSE {summary['displayed_rmse_N']:.3g} N", fontsize=10)

    ax = axes[4]
    if len(trace):
        zoom = t >= t[-1] - ZOOM_PERIODS * period_s
        ax.step(t[zoom], trace.held_estimate_N[zoom], where="post", **HELD, label="held F̄ (wide)")
        ax.step(t[zoom], trace.displayed_force_N[zoom], where="post", **DISPLAYED,
                label="displayed (thin, on top)")
        ax.plot(t[zoom], trace.environment_force_N[zoom], **TRUE, label="true F_E")
        ax.set_ylim(*_force_limits(trace, zoom))
        phase_axis = ax.twinx()
        phase_axis.step(t[zoom], trace.phase[zoom], where="post", color="tab:gray", lw=0.8,
                        label="phase (right axis)")
        phase_axis.set_yticks([1, 2], ["1 estimate", "2 track"])
        phase_axis.set_ylim(0.5, 2.5)
        lines = ax.get_lines() + phase_axis.get_lines()
        ax.legend(lines, [line.get_label() for line in lines], loc="upper left", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"last {ZOOM_PERIODS} periods, with the phase", fontsize=10)
    for ax in axes[:4]:
        ax.grid(alpha=0.3)
    _shade_safety(axes[:4], trace)

    ax = axes[5]
    ax.plot(trace.master_position_m, trace.displayed_force_N, **DISPLAYED,
            label="displayed force against x_M (what the operator feels)")
    ax.plot(trace.slave_position_m, trace.environment_force_N, **TRUE,
            label="true F_E against x_S (what the environment does)")
    ax.set_ylim(*_force_limits(trace))
    ax.set_xlabel("position [m]")
    ax.set_ylabel("force [N]")
    ax.set_title("force against position: a wall's stiffness is the slope of each curve", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def write_report(trace: Trace, summary: dict[str, Any], period_s: float, path: Path) -> None:
    """Draw the report of a run (:func:`report_figure`) into a PNG.

    Parameters
    ----------
    trace : Trace
        The run's signals.
    summary : dict
        Its summary (for the title and figures).
    period_s : float
        The switching period T, for the zoom.
    path : Path
        The PNG to write. It is written beside it first and renamed into place, so that a process ended
        while drawing leaves no half-written report.

    Raises
    ------
    OSError
        When it cannot be written; ``filename`` is ``path`` (not the partial file).
    """
    figure = report_figure(trace, summary, period_s)
    write_whole(path, lambda partial: figure.savefig(partial, dpi=90, format="png"))
