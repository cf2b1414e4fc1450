"""sweep.png: heatmaps of a two-key sweep."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

#: The panels: summary key, title.
PANELS = (("stable", "stable (1) / unstable (0)"), ("tracking_rmse_m", "tracking RMSE [m]"),
          ("estimate_rmse_N", "estimate RMSE [N]"))


def _number(value: Any) -> float:
    return float("nan") if value in ("", None) else float(value)


def write_heatmaps(rows: list[dict[str, Any]], keys: list[str], path: Path) -> None:
    """Draw one heatmap per metric over the two swept keys.

    Parameters
    ----------
    rows : list of dict
        The sweep's rows (as in sweep.csv).
    keys : list of str
        The two swept keys: the first varies along the rows of the map, the second along its columns.
    path : Path
        The PNG to write. Failed runs are blank.
    """
    first = list(dict.fromkeys(row[keys[0]] for row in rows))
    second = list(dict.fromkeys(row[keys[1]] for row in rows))
    fig, axes = plt.subplots(1, len(PANELS), figsize=(5 * len(PANELS), 4.5), constrained_layout=True)
    for ax, (metric, title) in zip(axes, PANELS, strict=True):
        grid = np.full((len(first), len(second)), np.nan)
        for row in rows:
            grid[first.index(row[keys[0]]), second.index(row[keys[1]])] = _number(row[metric])
        image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(second)), second, rotation=45)
        ax.set_yticks(range(len(first)), first)
        ax.set_xlabel(keys[1])
        ax.set_ylabel(keys[0])
        ax.set_title(title)
        fig.colorbar(image, ax=ax)
    fig.savefig(path, dpi=90)
    plt.close(fig)
