"""compare.png: the methods side by side, per slave mass, and the trade-off between estimate and tracking."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

#: A colour per method, the same in every panel.
COLOURS = {"switching": "tab:blue", "cruise": "tab:red", "cruise_tick": "tab:orange", "dob": "tab:green",
           "force_sensor": "tab:purple", "switching_fc": "tab:cyan", "dob_fc": "tab:olive"}
#: A marker per mass in the trade-off panel (cycled).
MARKERS = ("o", "s", "^", "D", "v", "P")
#: Where the trade-off panel's log axis draws an exact estimate.
EXACT_N = 1e-6


def _force_limits(rows: list[dict[str, Any]]) -> tuple[float, float]:
    """A y-range around the true force: estimates far off it (an unstable observer) are clipped."""
    values = [v for row in rows if row.get("series") for v in row["series"]["environment_force_N"]]
    low, high = (min(values), max(values)) if values else (-1.0, 1.0)
    margin = max(0.5 * (high - low), 0.1)
    return low - margin, high + margin


def _position_limits(rows: list[dict[str, Any]]) -> tuple[float, float]:
    """A y-range around the operator's reference: a diverging run is clipped."""
    values = [v for row in rows for v in row["series"]["reference_m"]] or [0.0]
    low, high = min(*values, 0.0), max(*values, 0.0)
    margin = max(0.6 * (high - low), 0.05)
    return low - margin, high + margin


def write_comparison(rows: list[dict[str, Any]], path: Path) -> None:
    """Draw compare.png.

    Per mass (a column): the master (dashed) and slave (solid) positions of each method, with the
    operator's reference; each method's estimate against the true force. Below, one panel: every run's
    estimate RMSE against its tracking RMSE, colour for the method, marker for the mass.

    Parameters
    ----------
    rows : list of dict
        The comparison's rows, with each run's signals under ``series`` (None for a run that failed).
    path : Path
        The PNG to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    masses = list(dict.fromkeys(row["slave_mass_kg"] for row in rows))
    fig = plt.figure(figsize=(5.2 * len(masses), 12), constrained_layout=True)
    grid = fig.add_gridspec(3, len(masses))
    for column, mass in enumerate(masses):
        own = [row for row in rows if row["slave_mass_kg"] == mass and row.get("series")]
        positions = fig.add_subplot(grid[0, column])
        forces = fig.add_subplot(grid[1, column])
        if own:
            first = own[0]["series"]
            positions.plot(first["time_s"], first["reference_m"], "k:", lw=1, label="x_ref")
            forces.plot(first["time_s"], first["environment_force_N"], "k--", lw=1.2, label="true F_E")
        for row in own:
            series, colour = row["series"], COLOURS.get(row["method"], "tab:gray")
            positions.plot(series["time_s"], series["master_position_m"], "--", color=colour, lw=0.8)
            positions.plot(series["time_s"], series["slave_position_m"], color=colour, lw=1.2,
                           label=row["method"])
            forces.plot(series["time_s"], series["held_estimate_N"], color=colour, lw=1, alpha=0.8,
                        label=row["method"])
        positions.set_ylim(*_position_limits(own))
        positions.set_title(f"m_S = {mass:g} kg: x_S (solid), x_M (dashed)", fontsize=10)
        positions.set_ylabel("position [m]")
        forces.set_title("estimate sent to the master, against the true force", fontsize=10)
        forces.set_ylim(*_force_limits(own))
        forces.set_ylabel("force [N]")
        forces.set_xlabel("time [s]")
        for ax in (positions, forces):
            ax.grid(alpha=0.3)
            ax.legend(loc="best", fontsize=8)
    trade = fig.add_subplot(grid[2, :])
    for row in rows:
        tracking, estimate = row.get("tracking_rmse_m"), row.get("estimate_rmse_N")
        if row["error"] or tracking in ("", None) or estimate in ("", None):
            continue
        tracking, estimate = float(tracking), float(estimate)
        if not (math.isfinite(tracking) and math.isfinite(estimate)):
            continue
        stable = row.get("stable") is True and not float(row["linear_spectral_radius"]) >= 1.0
        colour = COLOURS.get(row["method"], "tab:gray")
        # An exact estimate (the ideal sensor) has no place on a log axis: it is drawn at the bottom.
        trade.scatter(tracking, max(estimate, EXACT_N), s=70, color=colour if stable else "none",
                      marker=MARKERS[masses.index(row["slave_mass_kg"]) % len(MARKERS)], edgecolors=colour,
                      linewidths=1.5)
    methods = list(dict.fromkeys(row["method"] for row in rows))
    handles = [Line2D([], [], color=COLOURS.get(m, "tab:gray"), marker="o", ls="", label=m) for m in methods]
    handles += [Line2D([], [], color="k", marker=MARKERS[i % len(MARKERS)], ls="", mfc="none",
                       label=f"{mass:g} kg") for i, mass in enumerate(masses)]
    trade.legend(handles=handles, loc="best", fontsize=8, ncol=2)
    trade.set_xscale("log")
    trade.set_yscale("log")
    trade.set_xlabel("tracking RMSE [m]")
    trade.set_ylabel(f"estimate RMSE [N] (exact: at {EXACT_N:g})")
    trade.set_title("the trade-off: every run's estimate error against its tracking error (open marker: "
                    "unstable, or linearly unstable)", fontsize=10)
    trade.grid(alpha=0.3, which="both")
    fig.savefig(path, dpi=80)
    plt.close(fig)
