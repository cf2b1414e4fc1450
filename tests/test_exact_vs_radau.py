"""The exact integrator agrees with scipy's Radau on 1 s of the paper example (issue: core, tests)."""

from __future__ import annotations

import numpy as np
import pytest

from master_station.core import MasterCore
from slave_station.core import SlaveCore
from tests.conftest import identical_masses, paper
from tests.sampled_reference import paper_reference_run

SIGNALS = ("x_M", "v_M", "x_S", "v_S", "held")


def _cores_run(mass_kg: float, feedback: str, duration_s: float) -> dict[str, np.ndarray]:
    scenario = paper(*identical_masses(mass_kg), f"controller.feedback={feedback}",
                     f"duration_s={duration_s}")
    master, slave = MasterCore(scenario), SlaveCore(scenario)
    out = {k: [] for k in SIGNALS}
    for tick in range(scenario.ticks + 1):
        x_m, v_m, _ = master.state
        x_s, v_s = slave.state
        for name, value in zip(SIGNALS, (x_m, v_m, x_s, v_s, slave.held_estimate_N), strict=True):
            out[name].append(value)
        if tick == scenario.ticks:
            break
        master.step(slave.display_force_N)
        slave.step(x_m, v_m)
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("feedback", ("held", "continuous"))
@pytest.mark.parametrize("mass_kg", (0.1, 1.0, 10.0))
def test_exact_integrator_matches_radau(mass_kg: float, feedback: str) -> None:
    duration_s = 1.0
    reference = paper_reference_run(mass_kg, feedback, duration_s=duration_s, rtol=1e-10)
    ours = _cores_run(mass_kg, feedback, duration_s)
    for name in SIGNALS:
        scale = np.max(np.abs(reference[name]))
        assert scale > 0, name
        worst = np.max(np.abs(ours[name] - reference[name])) / scale
        assert worst < 1e-6, f"{name}: relative deviation {worst:.2e}"
