"""Shared helpers: the bundled scenarios and a way to load them with overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from common.config import Scenario
from common.scenario_file import load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
PAPER = SCENARIOS / "paper_example.toml"


def paper(*overrides: str) -> Scenario:
    """The paper example with ``--set`` style overrides."""
    return load_scenario(PAPER, list(overrides))


def identical_masses(mass_kg: float) -> tuple[str, str]:
    """Overrides giving both robots the same mass, as in the paper."""
    return f"plant.master_mass_kg={mass_kg}", f"plant.slave_mass_kg={mass_kg}"


@pytest.fixture
def processes():
    """Station processes started by a test; every one is killed by pid when the test ends."""
    from tests.stations import Processes

    procs = Processes()
    try:
        yield procs
    finally:
        procs.stop_all()
