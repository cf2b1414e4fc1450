"""``teleop-scenario identify``: the friction terms of a simulated joint, recovered from its ramps."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from scenarios.identification import identify_friction
from tests.conftest import PAPER, paper

CLI = [sys.executable, "-m", "scenarios.cli"]


@pytest.mark.parametrize(("coulomb", "static", "viscous", "gravity", "mass_kg"), [
    (0.2, 0.3, 1.0, 0.0, 3.0),  # the example joint
    (1.5, 2.5, 0.2, -3.0, 3.0),  # a vertical axis: the weight larger than the friction
    (0.05, 0.05, 5.0, 0.4, 3.0),
    (0.2, 0.3, 1.0, 0.0, 30.0),  # a heavy one: the ramps must still settle
])
def test_identify_recovers_each_term_within_ten_percent(coulomb: float, static: float, viscous: float,
                                                        gravity: float, mass_kg: float) -> None:
    scenario = paper(f"plant.slave_coulomb_friction_N={coulomb}", f"plant.slave_static_friction_N={static}",
                     f"plant.slave_viscous_friction_Ns_per_m={viscous}", f"plant.slave_gravity_N={gravity}",
                     "controller.mass_range_kg=[0.1, 50.0]", f"plant.slave_mass_kg={mass_kg}")
    found = identify_friction(scenario).friction
    assert found.coulomb_N == pytest.approx(coulomb, rel=0.1)
    assert found.viscous_Ns_per_m == pytest.approx(viscous, rel=0.1)
    assert found.gravity_N == pytest.approx(gravity, rel=0.1, abs=0.1 * coulomb)  # a zero weight: 10 % of F_C


def test_the_command_writes_keys_that_a_scenario_takes(tmp_path: Path) -> None:
    out = tmp_path / "joint.toml"
    done = subprocess.run([*CLI, "identify", str(PAPER), "--set", "plant.slave_coulomb_friction_N=0.2",
                           "--set", "plant.slave_viscous_friction_Ns_per_m=1.0", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    keys = tomllib.loads(out.read_text())["controller"]
    assert keys["friction_model_coulomb_N"] == pytest.approx(0.2, rel=0.01)
    overrides = [f"controller.{key}={value!r}" for key, value in keys.items()]
    assert paper(*overrides, "controller.method=switching_fc").controller.friction_model_viscous_Ns_per_m \
        == pytest.approx(1.0, rel=0.01)


@pytest.mark.parametrize(("args", "names"), [
    (["--speeds", "0.1"], "--speeds"),
    (["--speeds", "0.1,-0.2"], "--speeds"),
    (["--ramp-s", "0.001"], "--ramp-s"),
    (["--ramp-s", "inf"], "--ramp-s"),
    (["--ramp-s", "nan"], "--ramp-s"),
    (["--set", "plant.slave_static_friction_N=0.1", "--set", "plant.slave_coulomb_friction_N=0.2"],
     "slave_static_friction_N"),
])
def test_bad_input_is_exit_2_naming_the_option(args: list[str], names: str) -> None:
    done = subprocess.run([*CLI, "identify", str(PAPER), *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and names in done.stderr and "Traceback" not in done.stderr
