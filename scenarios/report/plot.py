"""report.png: what a run did, drawn from its trace."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from scenarios.report.trace import Trace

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


def write_report(trace: Trace, summary: dict[str, Any], period_s: float, path: Path) -> None:
    """Draw the report of a run.

    Panels: positions with the reference; the true, held-estimate and displayed force; tracking error;
    force errors; and a zoom on the last few periods with the phase.

    Parameters
    ----------
    trace : Trace
        The run's signals.
    summary : dict
        Its summary (for the title and figures).
    period_s : float
        The switching period T, for the zoom.
    path : Path
        The PNG to write.
    """
    t = trace.time_s
    # matplotlib takes 0.4 s to import: only runs that draw a report pay for it.
    import matplotlib

    matplotlib.use("Agg")  # no display on the stations' hosts or in CI
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(5, 1, figsize=(11, 14), constrained_layout=True)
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
    ax.legend(loc="best")

    ax = axes[1]
    ax.plot(t, trace.displayed_force_N, color="tab:green", alpha=0.6, label="displayed on master")
    ax.plot(t, trace.held_estimate_N, color="tab:orange", label="held estimate F̄")
    ax.plot(t, trace.environment_force_N, "k--", label="true F_E")
    ax.set_ylim(*_force_limits(trace))
    ax.set_ylabel("force [N]")
    ax.legend(loc="best")

    ax = axes[2]
    ax.plot(t, trace.master_position_m - trace.slave_position_m)
    ax.set_ylabel("x_M - x_S [m]")
    ax.set_title(f"tracking error: RMSE {summary['tracking_rmse_m']:.3g} m, "
                 f"max {summary['tracking_max_abs_m']:.3g} m", fontsize=10)

    ax = axes[3]
    ax.plot(t, trace.held_estimate_N - trace.environment_force_N, color="tab:orange", label="held - true")
    ax.plot(t, trace.displayed_force_N - trace.environment_force_N, color="tab:green", alpha=0.6,
            label="displayed - true")
    largest_N = float(summary["estimate_max_abs_N"] or 0.0)
    limit = 4.0 * (largest_N if math.isfinite(largest_N) and largest_N > 1e-3 else 1e-3)
    ax.set_ylim(-limit, limit)
    ax.set_ylabel("force error [N]")
    ax.set_title(f"estimate error: RMSE {summary['estimate_rmse_N']:.3g} N; "
                 f"displayed error: RMSE {summary['displayed_rmse_N']:.3g} N", fontsize=10)
    ax.legend(loc="best")

    ax = axes[4]
    if len(trace):
        zoom = t >= t[-1] - ZOOM_PERIODS * period_s
        ax.step(t[zoom], trace.displayed_force_N[zoom], where="post", color="tab:green", alpha=0.6,
                label="displayed")
        ax.step(t[zoom], trace.held_estimate_N[zoom], where="post", color="tab:orange", label="held F̄")
        ax.plot(t[zoom], trace.environment_force_N[zoom], "k--", label="true F_E")
        ax.set_ylim(*_force_limits(trace, zoom))
        phase_axis = ax.twinx()
        phase_axis.step(t[zoom], trace.phase[zoom], where="post", color="tab:gray", alpha=0.5)
        phase_axis.set_yticks([1, 2], ["1 estimate", "2 track"])
        phase_axis.set_ylim(0.5, 2.5)
        ax.legend(loc="upper left")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"last {ZOOM_PERIODS} periods, with the phase", fontsize=10)
    for ax in axes[:4]:
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=90)
    plt.close(fig)
