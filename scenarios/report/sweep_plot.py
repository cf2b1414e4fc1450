"""sweep.png: maps of a sweep over one or two axes, with the value of each run written in its cell.

Four panels: the verdict (stable, unstable, failed), and the tracking, estimate and displayed-force
errors (RMSE). The displayed-force error is what changes with the link's delay. An error's colour scale
is fixed by a stated rule, not stretched over whatever the values span (a 0.4 % difference would then
look like the whole range): it starts at 0, a perfect run, and ends at the largest error of the stable
runs rounded up to 1, 2 or 5 × 10^k, as its colour bar says. An unstable run's error, usually far
larger, is drawn in the colour for "above the scale" instead of stretching it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import BoundaryNorm, ListedColormap, Normalize
from matplotlib.figure import Figure

#: The error panels: summary key, title, unit.
ERROR_PANELS = (("tracking_rmse_m", "tracking RMSE, x_M − x_S", "m"),
                ("estimate_rmse_N", "estimate RMSE, F̄ − F_E", "N"),
                ("displayed_rmse_N", "displayed-force RMSE, displayed − F_E", "N"))
#: The verdict panel's colours: unstable, stable; a failed run (no verdict) is grey.
VERDICT_COLOURS = ("tab:red", "tab:green")
FAILED_COLOUR = "lightgrey"
#: An error above the scale (only an unstable run's can be, since the scale covers every stable one):
#: its colour, and that colour's name in the colour bar.
ABOVE_SCALE_COLOUR, ABOVE_SCALE_NAME = "tab:red", "red"


def _number(value: Any) -> float:
    return float("nan") if value in ("", None) else float(value)


def _stable(row: dict[str, Any]) -> bool:
    """Whether a row is a run that completed its verdict as stable (sweep.csv holds text or booleans)."""
    return not row.get("error") and str(row.get("stable")) == "True"


def scale_top(values: Sequence[float]) -> float:
    """The top of an error's colour scale: the largest value rounded up to 1, 2 or 5 × 10^k.

    Parameters
    ----------
    values : sequence of float
        The errors of the stable runs (non-finite ones are ignored).

    Returns
    -------
    float
        The smallest 1, 2 or 5 × 10^k at or above the largest finite value; 1 when there is none above 0.
    """
    largest = max((v for v in values if math.isfinite(v)), default=0.0)
    if largest <= 0.0:
        return 1.0
    decade = 10.0 ** math.floor(math.log10(largest))
    # The 1e-9 keeps a value that is already 2 × 10^k from rounding up to 5 × 10^k.
    return next(m * decade for m in (1.0, 2.0, 5.0, 10.0) if m * decade >= largest * (1.0 - 1e-9))


def _cells(rows: list[dict[str, Any]], keys: list[str]) -> tuple[list[str], list[str], np.ndarray]:
    """The map's row labels, column labels and the index of each run's cell: (row, column) per run."""
    first = list(dict.fromkeys(row[keys[0]] for row in rows)) if len(keys) == 2 else [""]
    second = list(dict.fromkeys(row[keys[-1]] for row in rows))
    where = np.array([(first.index(row[keys[0]]) if len(keys) == 2 else 0, second.index(row[keys[-1]]))
                      for row in rows])
    return first, second, where


def _blank(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A map's values (none yet) and cell texts (a cell that gets no run's value is a failed run)."""
    return np.full(shape, np.nan), np.full(shape, "failed", dtype=object)


def _write_in_cells(ax: Any, image: Any, grid: np.ndarray, texts: np.ndarray, size: float) -> None:
    """Write each cell's text, dark on a light cell and light on a dark one."""
    for (i, j), text in np.ndenumerate(texts):
        red, green, blue, _ = image.cmap(image.norm(grid[i, j])) if np.isfinite(grid[i, j]) else (1, 1, 1, 1)
        ink = "black" if 0.299 * red + 0.587 * green + 0.114 * blue > 0.5 else "white"
        ax.text(j, i, text, ha="center", va="center", fontsize=size, color=ink)


def heatmap_figure(rows: list[dict[str, Any]], axes: Sequence[tuple[str, str]]) -> Figure:
    """The maps of a sweep, one panel per figure of merit.

    Parameters
    ----------
    rows : list of dict
        The sweep's rows (as in sweep.csv).
    axes : sequence of (str, str)
        One or two swept axes, each as (the row key that holds its value, its label). With two, the
        first varies along the rows of each map, the second along its columns; one varies along the
        columns.

    Returns
    -------
    Figure
        The figure; failed runs are grey and say ``failed``.
    """
    keys, labels = [key for key, _ in axes], [label for _, label in axes]
    first, second, where = _cells(rows, keys)
    size = max(5.0, min(10.0, 48.0 / max(len(first), len(second))))
    # Room for the written values, up to a size that still opens on a screen (the text shrinks beyond).
    width_in, height_in = min(30.0, max(11.0, 1.3 * len(second) + 6)), min(24.0, max(8.0, len(first) + 6))
    fig, panels = plt.subplots(2, 2, figsize=(width_in, height_in), constrained_layout=True)

    shape = (len(first), len(second))
    ax = panels.flat[0]
    verdict, texts = _blank(shape)
    for row, (i, j) in zip(rows, where, strict=True):
        if not row.get("error"):
            verdict[i, j] = float(_stable(row))
            texts[i, j] = "stable" if _stable(row) else "UNSTABLE"
    colours = ListedColormap(VERDICT_COLOURS).with_extremes(bad=FAILED_COLOUR)
    image = ax.imshow(verdict, origin="lower", aspect="auto", cmap=colours,
                      norm=BoundaryNorm([-0.5, 0.5, 1.5], 2))
    bar = fig.colorbar(image, ax=ax, ticks=[0, 1])
    bar.ax.set_yticklabels(["unstable", "stable"])
    bar.set_label(f"verdict ({FAILED_COLOUR}: the run failed)")
    ax.set_title("stability")
    _write_in_cells(ax, image, verdict, texts, size)

    stable_rows = [row for row in rows if _stable(row)]
    for ax, (metric, title, unit) in zip(panels.flat[1:], ERROR_PANELS, strict=True):
        values, texts = _blank(shape)
        for row, (i, j) in zip(rows, where, strict=True):
            if not row.get("error"):
                values[i, j] = _number(row[metric])
                shown = f"{values[i, j]:.3g}" if np.isfinite(values[i, j]) else "not finite"
                texts[i, j] = shown if _stable(row) else f"{shown}\nunstable"
        top = scale_top([_number(row[metric]) for row in stable_rows])
        colours = plt.get_cmap("viridis").with_extremes(over=ABOVE_SCALE_COLOUR, bad=FAILED_COLOUR)
        image = ax.imshow(values, origin="lower", aspect="auto", cmap=colours, norm=Normalize(0.0, top))
        bar = fig.colorbar(image, ax=ax, extend="max")
        bar.set_label(f"{unit}: 0 (perfect) to {top:g} {unit}, the largest stable run's\nvalue rounded up "
                      f"to 1, 2 or 5 × 10^k; {ABOVE_SCALE_NAME}: above it")
        ax.set_title(f"{title} [{unit}]", fontsize=10)
        _write_in_cells(ax, image, values, texts, size)

    for ax in panels.flat:
        ax.set_xticks(range(len(second)), second, rotation=45)
        ax.set_xlabel(labels[-1], fontsize=9)
        if len(axes) == 2:
            ax.set_yticks(range(len(first)), first)
            ax.set_ylabel(labels[0], fontsize=9)
        else:
            ax.set_yticks([])
    return fig


def write_heatmaps(rows: list[dict[str, Any]], axes: Sequence[tuple[str, str]], path: Path) -> None:
    """Draw the maps of a sweep (:func:`heatmap_figure`) into a PNG.

    Parameters
    ----------
    rows : list of dict
        The sweep's rows (as in sweep.csv).
    axes : sequence of (str, str)
        One or two swept axes: (the row key that holds its value, its label).
    path : Path
        The PNG to write.
    """
    fig = heatmap_figure(rows, axes)
    fig.savefig(path, dpi=90)
    plt.close(fig)
