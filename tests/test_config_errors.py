"""Bad scenarios and bad overrides: exit code 2 and a message naming the file, the key and the reason."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from common.scenario_file import ConfigError, load_scenario, parse_override
from scenarios.cli import main
from tests.conftest import PAPER

PAPER_TEXT = PAPER.read_text()


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    assert old in PAPER_TEXT, old
    path = tmp_path / "bad.toml"
    path.write_text(PAPER_TEXT.replace(old, new, 1))
    return path


FILE_CASES = [
    ("unknown key", "K2 = 1.0", "K2 = 1.0\nK9 = 3.0", "controller.K9", "unknown key"),
    ("unknown top-level key", "seed = 0", "seed = 0\nsede = 1", "sede", "unknown key"),
    ("wrong type", "K2 = 1.0", 'K2 = "stiff"', "controller.K2", "Expected `float`, got `str`"),
    ("zero slave mass", "slave_mass_kg = 1.0", "slave_mass_kg = 0.0", "plant.slave_mass_kg", "> 0.0"),
    ("negative master mass", "master_mass_kg = 1.0", "master_mass_kg = -1.0", "plant.master_mass_kg",
     "> 0.0"),
    ("negative gain", "K0 = 1e5", "K0 = -1e5", "controller.K0", "> 0.0"),
    ("negative K2", "K2 = 1.0", "K2 = -1.0", "controller.K2", ">= 0.0"),
    ("zero duration", "duration_s = 10.0", "duration_s = 0.0", "duration_s", "> 0.0"),
    ("T0 equal to T", "estimation_s = 0.005", "estimation_s = 0.01", "controller.estimation_s",
     "must be shorter than the period"),
    ("T0 longer than T", "estimation_s = 0.005", "estimation_s = 0.02", "controller.estimation_s",
     "must be shorter than the period"),
    ("T not whole ticks", "period_s = 0.01", "period_s = 0.0105", "controller.period_s",
     "not a whole number of ticks"),
    ("T0 not whole ticks", "estimation_s = 0.005", "estimation_s = 0.0045", "controller.estimation_s",
     "not a whole number of ticks"),
    ("mass outside range", "slave_mass_kg = 1.0", "slave_mass_kg = 20.0", "plant.slave_mass_kg",
     "outside controller.mass_range_kg"),
    ("unknown environment kind", 'kind = "sine"', 'kind = "magnet"', "environment.kind",
     "Invalid value 'magnet'"),
    ("unknown reference kind", 'kind = "step"', 'kind = "teleport"', "operator.reference.kind",
     "Invalid value 'teleport'"),
    ("unknown feedback", 'feedback = "held"', 'feedback = "psychic"', "controller.feedback",
     "Invalid enum value"),
    ("inverted mass range", "mass_range_kg = [0.1, 10.0]", "mass_range_kg = [10.0, 0.1]",
     "controller.mass_range_kg", "low <= high"),
]


@pytest.mark.parametrize(("label", "old", "new", "key", "reason"), FILE_CASES, ids=[c[0] for c in FILE_CASES])
def test_bad_file_is_rejected(tmp_path, capsys, label, old, new, key, reason) -> None:
    path = _variant(tmp_path, old, new)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and f"{key}:" in err and reason in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out" / "summary.json").exists()


SET_CASES = [
    ("controller.K9=3", "controller.K9", "unknown key"),
    ("controller.K2=stiff", "controller.K2", "Expected `float`, got `str`"),
    ("plant.slave_mass_kg=0", "plant.slave_mass_kg", "> 0.0"),
    ("controller.estimation_s=0.01", "controller.estimation_s", "must be shorter than the period"),
    ("timing.rate_hz=150", "controller.period_s", "not a whole number of ticks"),
    ("plant.slave_mass_kg=0.05", "plant.slave_mass_kg", "outside controller.mass_range_kg"),
    ('environment={kind="magnet"}', "environment.kind", "Invalid value 'magnet'"),
]


@pytest.mark.parametrize(("override", "key", "reason"), SET_CASES, ids=[c[0] for c in SET_CASES])
def test_bad_override_is_rejected_the_same_way(tmp_path, capsys, override, key, reason) -> None:
    assert main(["run", str(PAPER), "--set", override, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert str(PAPER) in err and f"--set {override}" in err and f"{key}:" in err and reason in err, err


@pytest.mark.parametrize("text", ["controller.K2", "=5", "controller..K2=5"])
def test_malformed_override(text: str) -> None:
    with pytest.raises(ValueError, match="--set"):
        parse_override(text)


def test_override_values_are_toml_or_bare_words() -> None:
    assert parse_override("controller.K2=5") == (["controller", "K2"], 5)
    assert parse_override("controller.feedback=continuous") == (["controller", "feedback"], "continuous")
    assert parse_override("controller.mass_range_kg=[0.5, 2]") == (["controller", "mass_range_kg"], [0.5, 2])
    scenario = load_scenario(PAPER, ["controller.K2=5", "plant.slave_mass_kg=0.1",
                                     'operator.reference={kind="ramp", final_m=0.3, duration_s=2}'])
    assert scenario.controller.K2 == 5.0 and scenario.plant.slave_mass_kg == 0.1
    assert scenario.operator.reference.duration_s == 2.0


def test_override_into_a_scalar_is_an_error() -> None:
    with pytest.raises(ConfigError, match="not a table"):
        load_scenario(PAPER, ["duration_s.x=1"])


def test_missing_and_unparsable_files(tmp_path, capsys) -> None:
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "nope.toml: no such file" in capsys.readouterr().err
    broken = tmp_path / "broken.toml"
    broken.write_text("duration_s = = 3\n")
    assert main(["run", str(broken)]) == 2
    assert "broken.toml: invalid TOML" in capsys.readouterr().err


def test_console_script_reports_without_traceback(tmp_path) -> None:
    path = _variant(tmp_path, "K2 = 1.0", "K2 = -3.0")
    result = subprocess.run(
        [sys.executable, "-m", "scenarios.cli", "run", str(path), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120, check=False,
    )
    assert result.returncode == 2
    assert "controller.K2" in result.stderr and "Traceback" not in result.stderr


def test_bad_command_line_exits_2(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(PAPER), "--mode", "warp"])
    assert exit_info.value.code == 2
