"""What friction does to the sensorless estimate, and what a nominal model of it gives back.

The paper example with a realistic joint: 0.2 N Coulomb, 0.3 N stiction and 1 N s/m viscous friction on
the 1 kg slave. Predictions, from :mod:`common.friction_compensation`:

- the plain switching estimate misses the friction whenever phase 1 slides (0.2 N) and the whole force
  whenever it sticks: its error is of the order of the Coulomb friction;
- the compensated one with the correct model is the frictionless one's (the goal: within 2x);
- with the Coulomb term of the model 50 % off either way, it is off by 0.5 F_C = 0.1 N whenever it
  slides, which is every phase 1: an RMSE of sqrt(frictionless^2 + 0.1^2).
"""

from __future__ import annotations

import math

import pytest

from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from tests.conftest import PAPER, paper

JOINT = ("plant.slave_coulomb_friction_N=0.2", "plant.slave_static_friction_N=0.3",
         "plant.slave_viscous_friction_Ns_per_m=1.0")


def estimate_rmse_N(*overrides: str) -> float:
    """The held estimate's RMSE of a 10 s run of the paper example."""
    scenario = paper(*overrides)
    summary = summarize(run_offline(scenario).trace, scenario, "offline")
    assert summary["stable"] is True
    return summary["estimate_rmse_N"]


def model(scale: float) -> tuple[str, str]:
    """The nominal friction model, ``scale`` times the true one."""
    return (f"controller.friction_model_coulomb_N={0.2 * scale}",
            f"controller.friction_model_viscous_Ns_per_m={1.0 * scale}")


@pytest.fixture(scope="module")
def frictionless_N() -> float:
    return estimate_rmse_N()


def test_friction_corrupts_the_plain_estimate_by_about_the_coulomb_friction(frictionless_N: float) -> None:
    plain = estimate_rmse_N(*JOINT)
    assert plain > 0.5 * 0.2 and plain > 5 * frictionless_N


def test_the_compensated_estimate_with_a_correct_model_is_within_twice_the_frictionless_one(
        frictionless_N: float) -> None:
    compensated = estimate_rmse_N(*JOINT, "controller.method=switching_fc", *model(1.0))
    assert compensated <= 2 * frictionless_N


@pytest.mark.parametrize("scale", [0.5, 1.5])
def test_a_model_50_percent_off_costs_half_the_coulomb_friction(frictionless_N: float, scale: float) -> None:
    compensated = estimate_rmse_N(*JOINT, "controller.method=switching_fc", *model(scale))
    expected = math.hypot(frictionless_N, 0.5 * 0.2)
    assert compensated == pytest.approx(expected, rel=0.05)


def test_without_friction_the_probing_variant_estimates_as_the_paper_does(frictionless_N: float) -> None:
    # Holding the slave at r = 1 mm/s instead of stopping it changes nothing the estimate sees: it is
    # K0 (v_S - r), which obeys the same eq. (3).
    assert estimate_rmse_N("controller.method=switching_fc") == pytest.approx(frictionless_N, rel=0.02)


@pytest.mark.parametrize(("override", "named"), [
    ("plant.slave_coulomb_friction_N=0.2", "plant.slave_coulomb_friction_N"),
    ("plant.master_gravity_N=1.0", "plant.master_gravity_N"),
    ("controller.method=switching_fc", "controller.method"),
    ("controller.method=dob_fc", "controller.method"),
])
def test_certify_refuses_a_loop_that_is_not_linear_naming_the_key(
        override: str, named: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["certify", str(PAPER), "--set", override]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err, err
