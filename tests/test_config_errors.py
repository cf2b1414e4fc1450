"""Bad scenarios and bad overrides: exit code 2 and a message naming the file, the key and the reason."""

from __future__ import annotations

import copy
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import msgspec
import pytest
from msgspec import inspect as msi

from common.config import Safety, Scenario, SineForce, Timing, non_finite_errors
from common.scenario_file import ConfigError, load_scenario, parse_override, scenario_from_document
from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.recording.sink import McapSink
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
    ("wrong type", "K2 = 1.0", 'K2 = "stiff"', "controller.K2",
     "must be a finite number >= 0 N·s/m, not 'stiff'"),
    ("zero slave mass", "slave_mass_kg = 1.0", "slave_mass_kg = 0.0", "plant.slave_mass_kg",
     "> 0 kg, not 0.0"),
    ("negative master mass", "master_mass_kg = 1.0", "master_mass_kg = -1.0", "plant.master_mass_kg",
     "> 0 kg, not -1.0"),
    ("negative gain", "K0 = 1e5", "K0 = -1e5", "controller.K0", "> 0 N·s/m, not -100000.0"),
    ("negative K2", "K2 = 1.0", "K2 = -1.0", "controller.K2", ">= 0 N·s/m, not -1.0"),
    ("zero duration", "duration_s = 10.0", "duration_s = 0.0", "duration_s", "in (0, 1e+09] s, not 0.0"),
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
     "unknown kind 'magnet' (must be one of 'none', 'constant', 'step', 'sine', 'wall', 'sum')"),
    ("unknown reference kind", 'kind = "step"', 'kind = "teleport"', "operator.reference.kind",
     "unknown kind 'teleport' (must be one of 'step', 'ramp', 'sine', 'waypoints')"),
    ("unknown feedback", 'feedback = "held"', 'feedback = "psychic"', "controller.feedback",
     "unknown feedback 'psychic' (must be one of 'continuous', 'held')"),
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
    ("controller.K2=stiff", "controller.K2", "must be a finite number >= 0 N·s/m, not 'stiff'"),
    ("plant.slave_mass_kg=0", "plant.slave_mass_kg", "must be a finite number > 0 kg, not 0"),
    ("controller.estimation_s=0.01", "controller.estimation_s", "must be shorter than the period"),
    ("timing.rate_hz=150", "controller.period_s", "not a whole number of ticks"),
    ("plant.slave_mass_kg=0.05", "plant.slave_mass_kg", "outside controller.mass_range_kg"),
    ('environment={kind="magnet"}', "environment.kind", "unknown kind 'magnet'"),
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


# -- "did you mean", the kinds there are, and every number's range and unit ----------------------------------

SUGGESTIONS = [
    # A key in the wrong letter case, misspelt, or without its unit: the key meant, and the table's keys.
    ("controller.k2=3", "controller.k2", "did you mean 'K2'?",
     "period_s, estimation_s, K0, K1, K2, feedback"),
    ("contoller.K2=3", "contoller", "did you mean 'controller'?", "timing, plant, controller, operator"),
    ("safety.watchdog=30", "safety.watchdog", "did you mean 'watchdog_ms'?",
     "watchdog_ms, fade_ms, stale_ms"),
    ('environment={kind="wall", stiffnes_N_per_m=500}', "environment.stiffnes_N_per_m",
     "did you mean 'stiffness_N_per_m'?", "environment of kind 'wall' takes position_m, stiffness_N_per_m"),
    # The paper example's environment is a sine: a wall's key belongs to another kind, which is named.
    ("environment.stiffness_N_per_m=500", "environment.stiffness_N_per_m", "unknown key",
     "stiffness_N_per_m belongs to kind 'wall'"),
    # Kinds and choices: the one meant, and all there are.
    ("environment.kind=wal", "environment.kind", "unknown kind 'wal'; did you mean 'wall'?",
     "must be one of 'none', 'constant', 'step', 'sine', 'wall', 'sum'"),
    ("environment.kind=magnet", "environment.kind", "unknown kind 'magnet'",
     "must be one of 'none', 'constant', 'step', 'sine', 'wall', 'sum'"),
    ('environment={kind="sum", terms=[{kind="sum", terms=[]}]}', "environment.terms[0].kind",
     "unknown kind 'sum'",
     "must be one of 'none', 'constant', 'step', 'sine', 'wall')"),
    ("operator.reference.kind=rampe", "operator.reference.kind", "did you mean 'ramp'?",
     "must be one of 'step', 'ramp', 'sine', 'waypoints'"),
    ("environment={force_N=1}", "environment.kind", "missing (required)",
     "one of 'none', 'constant', 'step', 'sine', 'wall', 'sum'"),
    ("controller.feedback=hold", "controller.feedback", "unknown feedback 'hold'; did you mean 'held'?",
     "'continuous', 'held'"),
    ("link.master_to_slave.jitter_distribution=gaussian", "link.master_to_slave.jitter_distribution",
     "unknown jitter_distribution 'gaussian'", "'normal', 'pareto', 'uniform'"),
    ('environment={kind="wall", side="left"}', "environment.side", "unknown side 'left'", "'above', 'below'"),
]


@pytest.mark.parametrize(("override", "key", "first", "then"), SUGGESTIONS, ids=[c[0] for c in SUGGESTIONS])
def test_a_mistyped_key_or_kind_gets_what_was_meant_and_the_choices(override, key, first, then) -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(PAPER, [override])
    assert raised.value.key == key, raised.value
    assert first in raised.value.reason and then in raised.value.reason, raised.value.reason
    assert raised.value.reason.index(first) < raised.value.reason.index(then), raised.value.reason


#: Every number with a range, an override outside it, and what the message must say: the range, and the
#: unit the key is in (probabilities and counts have none).
BOUNDED = [
    ("duration_s=-1", "duration_s", "in (0, 1e+09] s"),
    ("timing.rate_hz=0", "timing.rate_hz", "> 0 Hz"),
    ("plant.master_mass_kg=0", "plant.master_mass_kg", "> 0 kg"),
    ("plant.slave_mass_kg=-2", "plant.slave_mass_kg", "> 0 kg"),
    ("plant.slave_force_limit_N=0", "plant.slave_force_limit_N", "> 0 N"),
    ("controller.period_s=0", "controller.period_s", "in (0, 1e+09] s"),
    ("controller.estimation_s=-0.005", "controller.estimation_s", "in (0, 1e+09] s"),
    ("controller.K0=0", "controller.K0", "> 0 N·s/m"),
    ("controller.K1=-200", "controller.K1", "> 0 N/m"),
    ("controller.K2=-1", "controller.K2", ">= 0 N·s/m"),
    ("controller.mass_range_kg=[0, 10]", "controller.mass_range_kg[0]", "> 0 kg"),
    ("controller.tracking_K2=-1", "controller.tracking_K2", ">= 0 N·s/m"),
    ("controller.cruise_correction=3", "controller.cruise_correction", "in [0, 2]"),
    ("controller.dob_nominal_mass_kg=0", "controller.dob_nominal_mass_kg", "> 0 kg"),
    ("controller.dob_cutoff_rad_s=0", "controller.dob_cutoff_rad_s", "> 0 rad/s"),
    ("controller.sensor_noise_N=-1", "controller.sensor_noise_N", ">= 0 N"),
    ("controller.sensor_cutoff_rad_s=0", "controller.sensor_cutoff_rad_s", "> 0 rad/s"),
    ("operator.gain_N_per_m=0", "operator.gain_N_per_m", "> 0 N/m"),
    ("operator.lead_s=-1", "operator.lead_s", ">= 0 s"),
    ("operator.lag_s=0", "operator.lag_s", "> 0 s"),
    ("operator.force_limit_N=0", "operator.force_limit_N", "> 0 N"),
    ("operator.reference.at_s=-1", "operator.reference.at_s", "in [0, 1e+09] s"),
    ('operator.reference={kind="ramp", start_s=-1}', "operator.reference.start_s", "in [0, 1e+09] s"),
    ('operator.reference={kind="ramp", duration_s=0}', "operator.reference.duration_s", "in (0, 1e+09] s"),
    ('operator.reference={kind="sine", frequency_hz=0}', "operator.reference.frequency_hz", "> 0 Hz"),
    ('operator.reference={kind="waypoints", points=[[-1, 0]]}', "operator.reference.points[0][0]",
     "in [0, 1e+09] s"),
    ("environment.frequency_hz=-1", "environment.frequency_hz", "> 0 Hz"),
    ('environment={kind="step", at_s=-1}', "environment.at_s", "in [0, 1e+09] s"),
    ('environment={kind="wall", stiffness_N_per_m=0}', "environment.stiffness_N_per_m", "> 0 N/m"),
    ('environment={kind="wall", damping_Ns_per_m=-1}', "environment.damping_Ns_per_m", ">= 0 N·s/m"),
    ("link.master_to_slave.delay_ms=-1", "link.master_to_slave.delay_ms", "in [0, 1e+12] ms"),
    ("link.slave_to_master.jitter_ms=-1", "link.slave_to_master.jitter_ms", "in [0, 1e+12] ms"),
    ("link.master_to_slave.loss=2", "link.master_to_slave.loss", "a probability in [0, 1]"),
    ("link.master_to_slave.duplicate=-0.1", "link.master_to_slave.duplicate", "a probability in [0, 1]"),
    ("link.master_to_slave.reorder=1.5", "link.master_to_slave.reorder", "a probability in [0, 1]"),
    ("link.master_to_slave.reorder_gap=0", "link.master_to_slave.reorder_gap", "a whole number >= 1"),
    ("link.master_to_slave.gilbert_elliott={p=0.1, r=2}", "link.master_to_slave.gilbert_elliott.r",
     "a probability in [0, 1]"),
    ("link.master_to_slave.gilbert_elliott={p=-1}", "link.master_to_slave.gilbert_elliott.p",
     "a probability in [0, 1]"),
    ("link.master_to_slave.gilbert_elliott={p=0.1, h=2}", "link.master_to_slave.gilbert_elliott.h",
     "a probability in [0, 1]"),
    ("link.master_to_slave.gilbert_elliott={p=0.1, k=2}", "link.master_to_slave.gilbert_elliott.k",
     "a probability in [0, 1]"),
    ("link.master_to_slave.outages=[[-1, 0.5]]", "link.master_to_slave.outages[0][0]", "in [0, 1e+09] s"),
    ("link.master_to_slave.outages=[[1, 0]]", "link.master_to_slave.outages[0][1]", "in (0, 1e+09] s"),
    ("link.master_to_slave.schedule=[{at_s=-1}]", "link.master_to_slave.schedule[0].at_s", "in [0, 1e+09] s"),
    ("limits.position_bound_m=0", "limits.position_bound_m", "> 0 m"),
    ("safety.watchdog_ms=0", "safety.watchdog_ms", "in (0, 1e+12] ms"),
    ("safety.fade_ms=-1", "safety.fade_ms", "in [0, 1e+12] ms"),
    ("safety.stale_ms=0", "safety.stale_ms", "in (0, 1e+12] ms"),
    ("safety.hold_force_limit_N=0", "safety.hold_force_limit_N", "> 0 N"),
    ("safety.hold_damping_Ns_per_m=0", "safety.hold_damping_Ns_per_m", "> 0 N·s/m"),
    ("plant.slave_coulomb_friction_N=-0.1", "plant.slave_coulomb_friction_N", ">= 0 N"),
    ("plant.master_coulomb_friction_N=-0.1", "plant.master_coulomb_friction_N", ">= 0 N"),
    ("plant.slave_static_friction_N=-0.1", "plant.slave_static_friction_N", ">= 0 N"),
    ("plant.master_static_friction_N=-0.1", "plant.master_static_friction_N", ">= 0 N"),
    ("plant.slave_viscous_friction_Ns_per_m=-1", "plant.slave_viscous_friction_Ns_per_m", ">= 0 N·s/m"),
    ("plant.master_viscous_friction_Ns_per_m=-1", "plant.master_viscous_friction_Ns_per_m", ">= 0 N·s/m"),
    ("controller.friction_model_coulomb_N=-1", "controller.friction_model_coulomb_N", ">= 0 N"),
    ("controller.friction_model_viscous_Ns_per_m=-1", "controller.friction_model_viscous_Ns_per_m",
     ">= 0 N·s/m"),
    ("controller.friction_probe_velocity_m_per_s=0", "controller.friction_probe_velocity_m_per_s",
     "in (0, 1] m/s"),
    ("drive.rate_hz=0", "drive.rate_hz", "> 0 Hz"),
    ("drive.encoder_resolution_m=-1e-6", "drive.encoder_resolution_m", ">= 0 m"),
    ("drive.position_noise_m=-1e-9", "drive.position_noise_m", ">= 0 m"),
    ("drive.velocity_filter_hz=-5", "drive.velocity_filter_hz", ">= 0 Hz"),
]


def test_stiction_below_the_coulomb_friction_is_refused_naming_both_keys() -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(PAPER, ["plant.slave_coulomb_friction_N=0.3", "plant.slave_static_friction_N=0.2"])
    assert raised.value.key == "plant.slave_static_friction_N"
    assert "slave_coulomb_friction_N" in raised.value.reason


@pytest.mark.parametrize(("override", "key", "expected"), BOUNDED, ids=[c[1] for c in BOUNDED])
def test_a_number_out_of_range_is_told_its_range_and_unit(override: str, key: str, expected: str) -> None:
    with pytest.raises(ConfigError) as raised:
        load_scenario(PAPER, [override])
    assert raised.value.key == key, raised.value
    assert raised.value.reason.startswith("must be ") and expected in raised.value.reason, raised.value.reason


def _inside(node: msi.Type) -> tuple[msi.Type, ...]:
    """The types a type holds: an optional's or a union's members, a list's items, a table's fields."""
    if isinstance(node, msi.UnionType):
        return node.types
    if isinstance(node, msi.ListType):
        return (node.item_type,)
    if isinstance(node, msi.TupleType):
        return node.item_types
    return tuple(f.type for f in node.fields) if isinstance(node, msi.StructType) else ()


def _has_range(node: msi.Type) -> bool:
    """Whether a key's value is, or holds outside any table, a number with a range."""
    if isinstance(node, msi.FloatType | msi.IntType):
        return (node.gt, node.ge, node.lt, node.le) != (None, None, None, None)
    return not isinstance(node, msi.StructType) and any(_has_range(t) for t in _inside(node))


def _bounded_names(node: msi.Type) -> set[str]:
    """The name of every key, in any table of the scenario, whose number has a range."""
    own = {f.name for f in node.fields if _has_range(f.type)} if isinstance(node, msi.StructType) else set()
    return own.union(*(_bounded_names(t) for t in _inside(node)))


def test_every_number_with_a_range_is_checked_above() -> None:
    # A new key with a range must come with its range and unit checked by the test above.
    checked = {re.sub(r"\[\d+\]", "", key).rsplit(".", 1)[-1] for _, key, _ in BOUNDED}
    assert "mass_range_kg" in _bounded_names(msi.type_info(Scenario))  # pairs and lists are looked into
    assert _bounded_names(msi.type_info(Scenario)) - checked == set()


# -- non-finite and out-of-range numbers --------------------------------------------------------------------

NUMBER_CASES = [
    ("environment.phase_rad=inf", "environment.phase_rad", "must be finite"),
    ("environment.offset_N=nan", "environment.offset_N", "must be finite"),
    ("operator.reference.final_m=nan", "operator.reference.final_m", "must be finite"),
    ('operator.reference={kind="waypoints", points=[[0, nan]]}', "operator.reference.points[0][1]",
     "must be finite"),
    ('environment={kind="wall", position_m=nan}', "environment.position_m", "must be finite"),
    ('environment={kind="wall", position_m=inf}', "environment.position_m", "must be finite"),
    ('environment={kind="sum", terms=[{kind="wall"}, {kind="constant", force_N=-inf}]}',
     "environment.terms[1].force_N", "must be finite"),
    ('operator.reference={kind="sine", frequency_hz=1e308}', "operator.reference.frequency_hz",
     "1e+308 Hz is not below the Nyquist rate timing.rate_hz / 2 = 500.0 Hz"),
    ('environment={kind="sine", frequency_hz=1e308}', "environment.frequency_hz",
     "1e+308 Hz is not below the Nyquist rate timing.rate_hz / 2 = 500.0 Hz"),
    ("link.master_to_slave.outages=[[0.05, 1e308]]", "link.master_to_slave.outages[0][1]",
     "must be a number in (0, 1e+09] s, not 1e+308 (1e+09 s is about 31.7 years"),
    ("link.master_to_slave.outages=[[1e308, 0.01]]", "link.master_to_slave.outages[0][0]",
     "must be a number in [0, 1e+09] s, not 1e+308 (1e+09 s is about 31.7 years"),
    ("link.slave_to_master.schedule=[{at_s=1e308, delay_ms=1}]", "link.slave_to_master.schedule[0].at_s",
     "must be a number in [0, 1e+09] s, not 1e+308 (1e+09 s is about 31.7 years"),
    ("link.master_to_slave.delay_ms=1e308", "link.master_to_slave.delay_ms",
     "must be a number in [0, 1e+12] ms, not 1e+308 (1e+12 ms is about 31.7 years"),
]


@pytest.mark.parametrize(("override", "key", "reason"), NUMBER_CASES, ids=[c[0] for c in NUMBER_CASES])
def test_non_finite_and_unrepresentable_numbers_exit_2(tmp_path, capsys, override, key, reason) -> None:
    # Offline and short, so that a run started by a number that should have been refused ends quickly.
    argv = ["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--set", override,
            "--out", str(tmp_path), "--quiet", "--no-report"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert f"--set {override}): {key}: {reason}" in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "summary.json").exists()


def _float_leaves(node: object, key: str = "") -> list[str]:
    """The dotted key of every float in a plain document (as ``ConfigError.key`` spells keys)."""
    if isinstance(node, float):
        return [key]
    if isinstance(node, dict):
        return [k for name, v in node.items() for k in _float_leaves(v, f"{key}.{name}" if key else name)]
    if isinstance(node, list):
        return [k for i, v in enumerate(node) for k in _float_leaves(v, f"{key}[{i}]")]
    return []


def _set_key(document: object, key: str, value: object) -> None:
    *parents, last = re.findall(r"[^.\[\]]+", key)
    node: Any = document
    for part in parents:
        node = node[int(part)] if isinstance(node, list) else node[part]
    node[int(last) if isinstance(node, list) else last] = value


#: Scenarios that between them hold every kind of table, so that every float field appears in one.
RICH = [
    ["plant.slave_force_limit_N=50", "safety.hold_damping_Ns_per_m=30",
     'operator.reference={kind="ramp", initial_m=0.1, final_m=0.3, start_s=0.5, duration_s=1}',
     'environment={kind="sum", terms=[{kind="constant", force_N=0.2}, {kind="step", force_N=1, at_s=0.5, '
     'initial_N=0.1}, {kind="sine", amplitude_N=0.3, frequency_hz=2, offset_N=0.1, phase_rad=0.5}, '
     '{kind="wall", position_m=0.3, stiffness_N_per_m=500, damping_Ns_per_m=2}]}',
     "link.master_to_slave={delay_ms=5, jitter_ms=1, loss=0.01, duplicate=0.01, reorder=0.01, "
     "outages=[[1, 0.5]], gilbert_elliott={p=0.01, r=0.5, h=0.1, k=0.9}, "
     "schedule=[{at_s=2, delay_ms=6, jitter_ms=2, loss=0.02, duplicate=0.02, reorder=0.02, "
     "gilbert_elliott={p=0.02}}]}"],
    ['operator.reference={kind="sine", amplitude_m=0.1, frequency_hz=0.5, offset_m=0.1, phase_rad=1}'],
    ['operator.reference={kind="waypoints", points=[[0, 0], [1, 0.2]]}'],
    ['operator.reference={kind="step", initial_m=0.05, final_m=0.2, at_s=0.5}'],
]


@pytest.mark.parametrize("overrides", RICH, ids=["sum-link", "sine", "waypoints", "step"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_float_field_refuses_a_non_finite_value_naming_its_key(overrides, bad) -> None:
    document = msgspec.to_builtins(load_scenario(PAPER, overrides))
    keys = _float_leaves(document)
    assert len(keys) > 20  # the walk found the tables, not just the top level
    for key in keys:
        broken = copy.deepcopy(document)
        _set_key(broken, key, bad)
        with pytest.raises(ConfigError) as raised:
            scenario_from_document(broken, "rich.toml")
        assert raised.value.key == key, (key, str(raised.value))


def test_the_walk_reports_every_non_finite_number_with_its_path() -> None:
    valid = load_scenario(PAPER, ['environment={kind="sum", terms=[{kind="wall"}, {kind="constant"}]}',
                                  "link.master_to_slave.outages=[[1, 0.5]]"])
    # Built without validation, as a damaged recording's metadata would be.
    terms = [msgspec.structs.replace(valid.environment.terms[0], position_m=math.nan),
             msgspec.structs.replace(valid.environment.terms[1], force_N=-math.inf)]
    link = msgspec.structs.replace(valid.link.master_to_slave, outages=[(1.0, math.inf)])
    broken = msgspec.structs.replace(
        valid, environment=msgspec.structs.replace(valid.environment, terms=terms),
        link=msgspec.structs.replace(valid.link, master_to_slave=link))
    assert non_finite_errors(valid) == []
    assert non_finite_errors(broken) == [
        ("environment.terms[0].position_m", "must be finite, not nan"),
        ("environment.terms[1].force_N", "must be finite, not -inf"),
        ("link.master_to_slave.outages[0][1]", "must be finite, not inf"),
    ]


def test_a_sine_must_be_below_the_nyquist_rate() -> None:
    # At 1 kHz ticks 499 Hz is still a sampled sine; at 500 Hz every sample falls on the same two phases.
    assert load_scenario(PAPER, ["environment.frequency_hz=499"]).environment.frequency_hz == 499.0
    with pytest.raises(ConfigError, match=r"500\.0 Hz is not below the Nyquist rate") as raised:
        load_scenario(PAPER, ["environment.frequency_hz=500"])
    assert raised.value.key == "environment.frequency_hz"
    # The bound follows the tick rate: 100 Hz is fine at 1 kHz, not at 200 Hz (where T and T0 are 2 and 1
    # ticks, so that the Nyquist rule is the only one broken).
    sine = 'operator.reference={kind="sine", frequency_hz=100}'
    assert load_scenario(PAPER, [sine]).operator.reference.frequency_hz == 100.0
    with pytest.raises(ConfigError, match=re.escape("timing.rate_hz / 2 = 100.0 Hz")) as raised:
        load_scenario(PAPER, [sine, "timing.rate_hz=200"])
    assert raised.value.key == "operator.reference.frequency_hz"


# -- the scenario name is a directory name -----------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../escaped", "ABSOLUTE", "", ".", "..", "back\\slash", "nul\x00byte"],
                         ids=["parent", "absolute", "empty", "dot", "dotdot", "backslash", "nul"])
def test_a_name_that_is_not_a_plain_directory_name_exits_2(tmp_path, monkeypatch, capsys, name) -> None:
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)  # without --out the run would write under runs/<name> from here
    if name == "ABSOLUTE":
        name = str(tmp_path / "absolute")
    override = f"name={json.dumps(name)}"
    argv = ["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--set", override, "--quiet",
            "--no-report"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "): name: " in err and "Traceback" not in err, err
    assert not list(tmp_path.rglob("summary.json")) and not list(tmp_path.rglob("recording.mcap"))


@pytest.mark.parametrize("name", ["paper_example", "v1.2", "run 3", "..hidden", "été"])
def test_plain_names_are_accepted(name: str) -> None:
    assert load_scenario(PAPER, [f"name={json.dumps(name)}"]).name == name


# -- missing keys ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "key"), [
    ("", "duration_s"),
    ("# only a comment\n", "duration_s"),
    ('duration_s = 1.0\n[operator]\nreference = {kind = "waypoints"}\n', "operator.reference.points"),
    ("duration_s = 1.0\n[link.master_to_slave.gilbert_elliott]\nr = 0.5\n",
     "link.master_to_slave.gilbert_elliott.p"),
    ("duration_s = 1.0\n[[link.slave_to_master.schedule]]\ndelay_ms = 1.0\n",
     "link.slave_to_master.schedule[0].at_s"),
], ids=["empty", "comment", "waypoints", "gilbert-elliott", "schedule"])
def test_a_missing_required_key_is_named_like_any_other(tmp_path, capsys, text, key) -> None:
    path = tmp_path / "missing.toml"
    path.write_text(text)
    assert main(["run", str(path), "--mode", "offline", "--quiet", "--no-report",
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err == f"teleop-scenario: error: {path}: {key}: missing (required)\n", err


# -- a recording's scenario is input too ---------------------------------------------------------------------


def _recording_with_metadata(path: Path, stored: Scenario) -> None:
    """Record a valid run, but store ``stored`` in its scenario metadata (as a damaged file could)."""
    valid = load_scenario(PAPER, ["duration_s=0.1"])
    with McapSink(path, stored, mode="offline", pair="offline") as sink:
        run_offline(valid, sinks=[sink], pair="offline")


@pytest.mark.parametrize(("change", "key", "reason"), [
    ({"timing": Timing(rate_hz=1e-300)}, "duration_s", "not a whole number of ticks"),
    ({"duration_s": 0.0001}, "duration_s", "not a whole number of ticks"),
    ({"environment": SineForce(frequency_hz=1e308)}, "environment.frequency_hz", "Nyquist"),
    ({"name": "../elsewhere"}, "name", "contains '/'"),
], ids=["tiny-rate", "sub-tick-duration", "aliased-sine", "path-name"])
def test_report_revalidates_the_scenario_of_a_recording(tmp_path, capsys, change, key, reason) -> None:
    recording = tmp_path / "recording.mcap"
    valid = load_scenario(PAPER, ["duration_s=0.1"])
    _recording_with_metadata(recording, msgspec.structs.replace(valid, **change))
    out = tmp_path / "report"
    assert main(["report", str(recording), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{recording}: scenario metadata: {key}: " in err and reason in err, err
    assert "Traceback" not in err
    assert not (out / "summary.json").exists() and not (out / "report.png").exists()


def test_report_accepts_the_recording_of_a_valid_scenario(tmp_path) -> None:
    # The control for the test above: the same recording with its own scenario reports as run.
    recording = tmp_path / "recording.mcap"
    _recording_with_metadata(recording, load_scenario(PAPER, ["duration_s=0.1"]))
    assert main(["report", str(recording), "--out", str(tmp_path), "--quiet", "--no-report"]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["stable"] is True


# -- the documented scenario reference (docs/scenario_files.md) --------------------------------------------

SCENARIO_FILES_DOC = PAPER.parents[1] / "docs" / "scenario_files.md"


def _readme_reference() -> dict[str, Any]:
    """The annotated scenario file of docs/scenario_files.md (its first TOML block under "Scenario files")."""
    reference = SCENARIO_FILES_DOC.read_text(encoding="utf-8")
    section = reference.split("# Scenario files\n", 1)[1]
    return tomllib.loads(section.split("```toml\n", 1)[1].split("```", 1)[0])


def test_the_readme_reference_states_every_safety_key_with_its_default() -> None:
    reference = _readme_reference()["safety"]
    defaults = Safety()
    # Every key is there with the default the stations use; the optional one (no default value: derived
    # from the gains) is named in a comment.
    stated = {name: getattr(defaults, name) for name in Safety.__struct_fields__
              if getattr(defaults, name) is not None}
    assert reference == stated
    assert "# hold_damping_Ns_per_m = " in SCENARIO_FILES_DOC.read_text(encoding="utf-8")
