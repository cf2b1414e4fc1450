"""report.png: what each panel shows, and that every curve and every shaded band is named in a legend."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from common.config import Wall
from common.scenario_file import load_scenario
from scenarios.offline import run_offline
from scenarios.report.plot import report_figure
from scenarios.report.summary import summarize
from tests.conftest import PAPER, SCENARIOS


def _figure(path: Any, overrides: list[str]) -> Iterator[tuple[Any, Any]]:
    scenario = load_scenario(path, overrides)
    run = run_offline(scenario)
    fig = report_figure(run.trace, summarize(run.trace, scenario, "offline"), scenario.controller.period_s)
    try:
        yield fig, run.trace
    finally:
        plt.close(fig)


@pytest.fixture(scope="module")
def outage_report() -> Iterator[tuple[Any, Any]]:
    # Both stations leave running during the outage at 3 s: both shades appear, over one another's time.
    yield from _figure(SCENARIOS / "outage_500ms.toml", ["duration_s=4"])


@pytest.fixture(scope="module")
def wall_report() -> Iterator[tuple[Any, Any]]:
    yield from _figure(SCENARIOS / "wall_contact.toml", [])


def _panel(fig: Any, words: str) -> Any:
    return next(ax for ax in fig.axes if words in ax.get_title())


def _legend_colours(fig: Any, ax: Any) -> set[tuple[float, float, float]]:
    """The colours a legend names for a panel (a twin axis shares its panel's legend)."""
    colours = set()
    for other in fig.axes:
        legend = other.get_legend()
        if legend is None or other.get_position().bounds != ax.get_position().bounds:
            continue
        for handle in legend.legend_handles:
            colour = handle.get_color() if isinstance(handle, Line2D) else handle.get_facecolor()
            colours.add(to_rgb(colour))
    return colours


@pytest.mark.parametrize("which", ["outage_report", "wall_report"])
def test_every_curve_and_band_has_a_legend_entry_of_its_colour(which: str, request: Any) -> None:
    fig, _ = request.getfixturevalue(which)
    drawn = 0
    for ax in fig.axes:
        named = _legend_colours(fig, ax)
        for line in ax.get_lines():
            # A translucent curve over another makes a colour of their own that no entry names.
            assert line.get_alpha() in (None, 1.0), (ax.get_title(), line.get_label())
            assert to_rgb(line.get_color()) in named, (ax.get_title(), line.get_label())
            drawn += 1
        for band in (p for p in ax.patches if isinstance(p, Patch)):
            assert to_rgb(band.get_facecolor()) in named, (ax.get_title(), band)
    assert drawn >= 14


def test_the_two_stations_shades_never_overlap(outage_report: tuple[Any, Any]) -> None:
    fig, _ = outage_report
    ax = fig.axes[0]
    bands = [p for p in ax.patches if isinstance(p, Patch)]
    assert len(bands) == 2  # the slave's safe hold and the master's fade
    # In axes coordinates (vertically): one takes the upper half of the panel, the other the lower.
    extents = sorted((round(b.get_bbox().y0, 6), round(b.get_bbox().y1, 6)) for b in bands)
    assert extents == [(0.0, 0.5), (0.5, 1.0)]


def test_the_force_position_panel_shows_what_the_operator_feels_against_the_wall(
        wall_report: tuple[Any, Any]) -> None:
    fig, trace = wall_report
    ax = _panel(fig, "force against position")
    felt, true = ax.get_lines()
    np.testing.assert_array_equal(felt.get_xdata(), trace.master_position_m)
    np.testing.assert_array_equal(felt.get_ydata(), trace.displayed_force_N)
    np.testing.assert_array_equal(true.get_xdata(), trace.slave_position_m)
    np.testing.assert_array_equal(true.get_ydata(), trace.environment_force_N)
    wall = load_scenario(SCENARIOS / "wall_contact.toml").environment
    assert isinstance(wall, Wall)
    k1 = load_scenario(SCENARIOS / "wall_contact.toml").controller.K1
    # At rest in the wall the true curve has the wall's stiffness (its damping does nothing at rest) ...
    x_s, f_e = true.get_xdata()[-1], true.get_ydata()[-1]
    assert -f_e / (x_s - wall.position_m) == pytest.approx(wall.stiffness_N_per_m, rel=1e-3)
    # ... and the operator feels the wall in series with the PD spring K1: the master stands further out,
    # where the held force makes an apparent stiffness of k K1 / (k + K1), 167 N/m for a 1000 N/m wall.
    apparent = wall.stiffness_N_per_m * k1 / (wall.stiffness_N_per_m + k1)
    x_m, f_felt = felt.get_xdata()[-1], felt.get_ydata()[-1]
    assert -f_felt / (x_m - wall.position_m) == pytest.approx(apparent, rel=0.01)


def test_a_report_without_safety_events_has_no_shading() -> None:
    for fig, _ in _figure(PAPER, ["duration_s=0.5"]):
        assert not any(ax.patches for ax in fig.axes)
        assert all(ax.get_legend() is not None for ax in fig.axes[:6] if ax.get_lines())
