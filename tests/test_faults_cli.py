"""``teleop-scenario faults``: what it refuses before any real-time run starts (no run is started here)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pytest

import scenarios.faults.command as faults
from scenarios.cli import build_parser, main
from scenarios.faults.cases import FAULT_RUN_S, QUICK, FaultCase
from scenarios.faults.judging import CaseResult, Check
from tests.conftest import PAPER

#: The outage case's own override of one direction, as a user might also type it.
OUTAGES = "link.master_to_slave.outages=[[1.0, 0.1]]"


@pytest.fixture
def started(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, list[str]]]:
    """The cases that would have run, with the overrides they got; none runs for real."""
    calls: list[tuple[str, list[str]]] = []

    def run_case(case: FaultCase, scenario_file: Path, overrides: Sequence[str], out: Path) -> CaseResult:
        calls.append((case.name, list(overrides)))
        return CaseResult(case, [Check("stable", True, "not run: a test")], {}, out, None)

    monkeypatch.setattr(faults, "run_case", run_case)
    return calls


def _faults(tmp_path: Path, *args: str) -> int:
    return main(["faults", "--quiet", "--out", str(tmp_path / "faults"), *args])


def test_only_a_case_outside_the_quick_set_with_quick_is_an_empty_selection(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], started: list) -> None:
    assert "burst_loss" not in QUICK
    assert _faults(tmp_path, "--quick", "--only", "burst_loss") == 2
    err = capsys.readouterr().err
    assert "--only burst_loss with --quick selects no case" in err and "not in the quick set" in err
    # One quick case and one other would silently drop the other: refused too.
    assert _faults(tmp_path, "--quick", "--only", "outage", "burst_loss") == 2
    assert "would not run burst_loss" in capsys.readouterr().err
    assert started == [] and not (tmp_path / "faults").exists()


def test_only_a_quick_case_with_quick_runs_it(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                              started: list) -> None:
    assert _faults(tmp_path, "--quick", "--only", QUICK[0]) == 0
    assert started == [(QUICK[0], [])]
    assert "1 of 1 passed" in capsys.readouterr().out


@pytest.mark.parametrize("name", [str(PAPER), "not_there.toml"])
def test_a_scenario_file_taken_by_only_gets_a_hint(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   started: list, name: str) -> None:
    assert _faults(tmp_path, "--only", "outage", name) == 2
    err = capsys.readouterr().err
    assert f"--only {name}: no such fault" in err
    assert "put FILE before --only, or after --" in err
    assert started == []


def test_an_unknown_case_name_gets_no_file_hint(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                started: list) -> None:
    assert _faults(tmp_path, "--only", "outages") == 2
    err = capsys.readouterr().err
    assert "--only outages: no such fault (see --list: outage, burst_loss" in err and "FILE" not in err
    assert started == []


def test_the_hint_is_right_about_where_file_goes() -> None:
    for argv in (["faults", str(PAPER), "--only", "outage"],
                 ["faults", "--only", "outage", "--", str(PAPER)]):
        args = build_parser().parse_args(argv)
        assert (args.file, args.only) == (str(PAPER), ["outage"])


def test_duration_is_the_suites_and_cannot_be_set(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                  started: list) -> None:
    assert _faults(tmp_path, "--only", "kill_slave", "--set", "duration_s=60") == 2
    err = capsys.readouterr().err
    assert "--set duration_s: the fault suite sets duration_s itself" in err and f"{FAULT_RUN_S:g} s" in err
    assert started == []


@pytest.mark.parametrize("override", [OUTAGES, "link.master_to_slave={outages = [[1.0, 0.1]]}",
                                      "link.master_to_slave.outages.0=[1.0, 0.1]"])
def test_a_key_a_link_case_sets_cannot_be_set_for_it(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     started: list, override: str) -> None:
    assert _faults(tmp_path, "--only", "outage", "--set", override) == 2
    err = capsys.readouterr().err
    given = override.partition("=")[0]
    assert f"--set {given}: the fault suite sets link.master_to_slave.outages itself" in err
    assert "the outage case sets it" in err
    assert started == []


def test_a_key_no_chosen_case_sets_goes_through_to_the_runs(tmp_path: Path, started: list) -> None:
    # kill_slave injects its fault through the runner, not the link: the user's outage is theirs.
    delay = "link.master_to_slave={delay_ms = 3.0}"  # a table, but not one holding the outage key
    assert _faults(tmp_path, "--only", "kill_slave", "outage", "--set", OUTAGES.replace("1.0", "0.5")) == 2
    assert _faults(tmp_path, "--only", "kill_slave", "--set", OUTAGES) == 0
    assert _faults(tmp_path, "--only", "outage", "--set", delay) == 0
    assert started == [("kill_slave", [OUTAGES]), ("outage", [delay])]


def test_an_error_in_the_users_overrides_names_only_them(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         started: list) -> None:
    assert _faults(tmp_path, "--only", "outage", "--set", "nokey=1") == 2
    err = capsys.readouterr().err
    assert f"{PAPER} (with --set nokey=1): nokey: unknown key" in err
    # The case's own overrides (its duration_s and outages) are not named; the keys a scenario takes are.
    assert "--set duration_s" not in err and "outages" not in err
    assert started == []


def test_an_error_only_with_a_cases_fault_names_the_users_overrides_and_the_case(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], started: list) -> None:
    # Valid alone; but delay_spike's schedule sets delay_ms back to 0 after its spike, and reordering
    # needs a delay.
    mine = ["link.master_to_slave.delay_ms=5.0", "link.master_to_slave.reorder=0.5"]
    assert _faults(tmp_path, "--only", "kill_slave", *[a for m in mine for a in ("--set", m)]) == 0
    assert _faults(tmp_path, "--only", "delay_spike", *[a for m in mine for a in ("--set", m)]) == 2
    err = capsys.readouterr().err
    assert f"{PAPER} (with --set {mine[0]} --set {mine[1]}): link.master_to_slave.schedule[1].reorder" in err
    assert "(in the delay_spike case, which sets duration_s, link.master_to_slave.schedule" in err
    assert "--set duration_s" not in err and "--set link.master_to_slave.schedule" not in err
    assert started == [("kill_slave", mine)]
