"""The report drawn by a process of its own (scenarios.report.drawing): the same PNG, errors, fallbacks."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import time
import types
from pathlib import Path

import pytest

import runtime.entry as entry
import scenarios.batch.fast
import scenarios.report.drawing as drawing
from scenarios.batch.fast import run_offline_fast
from scenarios.cli import main
from scenarios.recorded_run import recorded_offline_run
from scenarios.recording.reader import read_recording
from scenarios.report import prestart
from scenarios.report.drawing import ReportDrawer
from scenarios.report.plot import write_report
from scenarios.report.summary import summarize
from scenarios.whole_file import partial_path
from tests.conftest import PAPER, cli_process, paper


@pytest.fixture(scope="module")
def run() -> tuple:
    scenario = paper("duration_s=1")
    trace = run_offline_fast(scenario).trace
    return trace, summarize(trace, scenario, "offline"), scenario.controller.period_s


def _not_here(*args: object) -> None:
    raise AssertionError("drawn in the calling process")


def test_the_drawing_process_draws_what_write_report_draws(run, tmp_path, monkeypatch) -> None:
    write_report(*run, tmp_path / "here.png")
    monkeypatch.setattr(drawing, "write_report", _not_here)  # the calling process's only
    with ReportDrawer() as drawer:
        drawer.draw(*run, tmp_path / "there.png")
    assert (tmp_path / "there.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_folder_named_scenarios_where_it_runs_is_not_what_the_process_imports(run, tmp_path,
                                                                              monkeypatch) -> None:
    decoy = tmp_path / "scenarios"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("raise ImportError('the decoy was imported')\n")
    monkeypatch.chdir(tmp_path)  # a user's folder of scenario files
    monkeypatch.setattr(drawing, "write_report", _not_here)
    with ReportDrawer() as drawer:
        drawer.draw(*run, tmp_path / "report.png")
    assert (tmp_path / "report.png").read_bytes().startswith(b"\x89PNG")


def test_a_drawing_process_that_cannot_run_leaves_the_drawing_to_the_caller(run, tmp_path,
                                                                           monkeypatch) -> None:
    write_report(*run, tmp_path / "here.png")
    monkeypatch.setattr(drawing.sys, "executable", "/bin/false")  # starts, and exits 1 at once
    with ReportDrawer() as drawer:
        drawer.draw(*run, tmp_path / "fallback.png")
    assert (tmp_path / "fallback.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_report_that_cannot_be_written_is_the_files_error(run, tmp_path, monkeypatch) -> None:
    path = tmp_path / "report.png"
    path.mkdir()  # in the way of the file
    monkeypatch.setattr(drawing, "write_report", _not_here)
    with ReportDrawer() as drawer, pytest.raises(OSError) as raised:
        drawer.draw(*run, path)
    assert raised.value.errno == errno.EISDIR and raised.value.filename == str(path)
    assert not partial_path(path).exists()  # drawn beside it, and removed when it could not be renamed


def test_a_report_drawn_here_is_written_in_one_step_too(run, tmp_path) -> None:
    path = tmp_path / "report.png"
    path.mkdir()
    with pytest.raises(OSError) as raised:
        write_report(*run, path)
    assert raised.value.errno == errno.EISDIR and raised.value.filename == str(path)
    assert not partial_path(path).exists()
    path.rmdir()
    write_report(*run, path)
    assert path.read_bytes().startswith(b"\x89PNG") and not partial_path(path).exists()


def test_run_names_a_report_png_in_the_way(tmp_path, capsys) -> None:
    (tmp_path / "report.png").mkdir()
    code = main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--out", str(tmp_path),
                 "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and f"{tmp_path / 'report.png'}: cannot write" in err and "Traceback" not in err, err


def test_a_drawer_given_no_report_ends_its_process(tmp_path: Path) -> None:
    drawer = ReportDrawer()
    process = drawer._process
    assert process is not None
    drawer.close()
    assert process.returncode is not None


def test_a_started_report_is_drawn_while_the_caller_goes_on(run, tmp_path, monkeypatch) -> None:
    write_report(*run, tmp_path / "here.png")
    monkeypatch.setattr(drawing, "write_report", _not_here)
    path = tmp_path / "there.png"
    trace, summary, period_s = run
    with ReportDrawer() as drawer:
        drawer.start(trace, summary, period_s, path)
        deadline = time.monotonic() + 60
        while not path.exists() and time.monotonic() < deadline:  # drawn before draw() is called
            time.sleep(0.05)
        assert path.exists()
        drawer.draw(trace, summary, period_s, path)  # only waits for it
    assert path.read_bytes() == (tmp_path / "here.png").read_bytes()


def test_a_report_started_for_a_run_later_cut_short_gives_way_to_the_cut_runs(run, tmp_path) -> None:
    trace, summary, period_s = run
    scenario = paper("duration_s=0.4")
    cut = run_offline_fast(scenario).trace
    cut_summary = summarize(cut, scenario, "offline")
    write_report(cut, cut_summary, period_s, tmp_path / "cut.png")
    path = tmp_path / "report.png"
    with ReportDrawer() as drawer:
        drawer.start(trace, summary, period_s, path)
        drawer.draw(cut, cut_summary, period_s, path)
    assert path.read_bytes() == (tmp_path / "cut.png").read_bytes()


def test_ctrl_c_while_an_offline_run_is_recorded_leaves_a_report_of_what_was_recorded(tmp_path,
                                                                                     monkeypatch) -> None:
    # The report is started as soon as the run is simulated, while its messages go to the file; Ctrl-C
    # then cuts the file short, and the report (and summary) must be of the run the file holds.
    real_write, calls = scenarios.batch.fast._write, []

    def write_then_ctrl_c(sinks: object, batch: list) -> None:
        calls.append(len(batch))
        if len(calls) == 3:
            raise KeyboardInterrupt
        real_write(sinks, batch)

    monkeypatch.setattr(scenarios.batch.fast, "_write", write_then_ctrl_c)
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--quiet"]) == 130
    recording = read_recording(tmp_path / "recording.mcap")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["interrupted"] and 0 < recording.trace.tick.size < paper().ticks
    write_report(recording.trace, summary, paper().controller.period_s, tmp_path / "expected.png")
    assert (tmp_path / "report.png").read_bytes() == (tmp_path / "expected.png").read_bytes()


@pytest.mark.parametrize(("argv", "draws"), [
    (["run", "s.toml", "--mode", "offline"], True), (["run", "--mode=offline", "s.toml"], True),
    (["report", "r.mcap"], True), (["run", "s.toml"], False),
    (["run", "s.toml", "--mode", "realtime"], False),
    (["run", "s.toml", "--mode", "offline", "--no-report"], False), (["report", "--help"], False),
    (["sweep", "s.toml", "--set", "K2=1,2"], False), ([], False),
])
def test_the_commands_that_draw_a_report_soon_are_told_from_their_arguments(argv: list[str],
                                                                            draws: bool) -> None:
    assert prestart.draws_a_report(argv) is draws


def test_the_drawer_takes_the_process_started_before_the_imports(run, tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(drawing, "write_report", _not_here)
    prestart.prestart(["run", str(PAPER), "--mode", "offline"])
    early = prestart._started
    assert early is not None
    with ReportDrawer() as drawer:
        assert drawer._process is early and prestart.take() is None  # taken once
        drawer.draw(*run, tmp_path / "report.png")
    assert early.returncode == 0 and (tmp_path / "report.png").read_bytes().startswith(b"\x89PNG")


def test_a_process_started_for_a_report_that_is_not_drawn_ends(tmp_path) -> None:
    prestart.prestart(["report", "r.mcap"])
    early = prestart._started
    assert early is not None
    with drawing.report_drawer(False) as drawer:  # --no-report after all
        assert drawer is None
    assert early.returncode is not None and prestart.take() is None


def test_teleop_scenario_run_offline_through_the_console_script_draws_its_recordings_report(tmp_path):
    with cli_process("run", str(PAPER), "--mode", "offline", "--set", "duration_s=1", "--out", str(tmp_path),
                     "--quiet", console_script=True) as command:
        _, err = command.communicate(timeout=120)
    assert command.returncode == 0, err
    recording = read_recording(tmp_path / "recording.mcap")
    summary = json.loads((tmp_path / "summary.json").read_text())
    write_report(recording.trace, summary, paper().controller.period_s, tmp_path / "expected.png")
    assert (tmp_path / "report.png").read_bytes() == (tmp_path / "expected.png").read_bytes()


def test_a_drawer_abandoned_after_it_started_a_report_leaves_none(run, tmp_path) -> None:
    path = tmp_path / "report.png"
    path.write_bytes(b"an earlier run's report")
    with ReportDrawer() as drawer:
        drawer.start(*run, path)
        time.sleep(0.5)
    # The run failed after it started the report (a recording that could not be written): no report of
    # it, whole or half-drawn, nor the earlier one under its name.
    assert not path.exists() and not partial_path(path).exists()


# The hand-over thread must end quietly too (the warning is how pytest reports an exception in a thread).
@pytest.mark.filterwarnings("error::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_drawing_process_that_never_reads_is_given_up_and_the_report_drawn_here(run, tmp_path,
                                                                                 monkeypatch) -> None:
    write_report(*run, tmp_path / "here.png")
    monkeypatch.setattr(drawing.prestart, "spawn", lambda: subprocess.Popen(
        ["sleep", "60"], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE))
    monkeypatch.setattr(drawing, "DRAW_TIMEOUT_S", 0.5)
    started = time.monotonic()
    with ReportDrawer() as drawer:
        stuck = drawer._process
        drawer.start(*run, tmp_path / "report.png")  # more than the pipe holds: the hand-over blocks
        drawer.draw(*run, tmp_path / "report.png")
    assert time.monotonic() - started < 20.0
    assert stuck.returncode is not None  # killed, not left behind
    assert (tmp_path / "report.png").read_bytes() == (tmp_path / "here.png").read_bytes()


def test_teleop_scenario_calls_its_prestart_with_its_arguments_before_it_imports_the_command(
        monkeypatch) -> None:
    happened: list[object] = []
    first, command = types.ModuleType("first"), types.ModuleType("command")
    first.prestart = lambda argv: happened.append(("prestart", list(argv), "command" in sys.modules))
    command.main = lambda: happened.append("main") or 0
    monkeypatch.setitem(sys.modules, "first", first)
    monkeypatch.setattr(sys, "argv", ["teleop-scenario", "run", "x.toml", "--mode", "offline"])
    real_import = entry.importlib.import_module

    def import_module(name: str) -> types.ModuleType:
        if name == "command":
            sys.modules["command"] = command
            return command
        return real_import(name)

    monkeypatch.setattr(entry.importlib, "import_module", import_module)
    monkeypatch.delitem(sys.modules, "command", raising=False)
    assert entry.run_command("command", "teleop-scenario", prestart="first") == 0
    assert happened == [("prestart", ["run", "x.toml", "--mode", "offline"], False), "main"]
    # And teleop-scenario's own is the drawing's.
    seen: list[tuple] = []
    monkeypatch.setattr(entry, "run_command", lambda *a, **k: seen.append((a, k)) or 0)
    assert entry.teleop_scenario() == 0
    assert seen == [(("scenarios.cli", "teleop-scenario"),
                     {"prestart": "scenarios.report.prestart", "quick_exit": True})]


def test_ctrl_c_while_a_simulated_run_is_handed_to_its_report_is_an_interrupted_run(tmp_path) -> None:
    scenario = paper("duration_s=0.5")

    def ctrl_c(trace: object, summary: object) -> None:
        raise KeyboardInterrupt

    recorded = recorded_offline_run(scenario, tmp_path / "recording.mcap", "p", simulated=ctrl_c)
    # Nothing had been sent: the run is what reached the file, which is whole and empty.
    assert recorded.interrupted and recorded.trace.tick.size == 0 and recorded.summary["interrupted"]
    assert not read_recording(tmp_path / "recording.mcap").truncated
    alone = recorded_offline_run(scenario, None, "p", simulated=ctrl_c)
    assert alone.interrupted and alone.trace.tick.size == scenario.ticks + 1  # no file: all it simulated


def test_a_drawing_process_that_dies_while_it_draws_leaves_no_partial_file(run, tmp_path,
                                                                          monkeypatch) -> None:
    path = tmp_path / "report.png"
    write_report(*run, tmp_path / "here.png")
    # A process that writes some of the partial file, then dies (as one killed mid-draw would).
    dies = (f"import sys; sys.stdin.buffer.read(); "
            f"open({str(partial_path(path))!r}, 'wb').write(b'half'); sys.exit(1)")
    monkeypatch.setattr(drawing.prestart, "spawn", lambda: subprocess.Popen(
        [sys.executable, "-c", dies], stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE))
    with ReportDrawer() as drawer:
        drawer.draw(*run, path)  # drawn here instead
    assert path.read_bytes() == (tmp_path / "here.png").read_bytes()
    assert not partial_path(path).exists()
