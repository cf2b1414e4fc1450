"""``teleop-scenario salvage IN.mcap OUT.mcap`` on the command line: unusable outputs and Ctrl-C.

Whatever is wrong with OUT.mcap (its directory is a file or missing, it is a directory, its temporary
file ``OUT.mcap.partial`` is in the way, it is empty), the command exits 2 with one line that names the
path the user gave and the reason, never a traceback; Ctrl-C exits 130 with one line and leaves neither
the temporary file nor a half-written OUT.mcap. A FIFO or a pipe given as the recording, to salvage or
to report, exits 2 at once instead of waiting for a writer.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.recording.reader import read_recording
from scenarios.recording.sink import McapSink
from tests.conftest import cli_process, paper, wait_while_running


@pytest.fixture(scope="module")
def cut_recording(tmp_path_factory) -> Path:
    """A recording cut off like a killed recorder's, large enough for salvage to take most of a second."""
    folder = tmp_path_factory.mktemp("salvage")
    scenario = paper("duration_s=15")
    whole = folder / "whole.mcap"
    with McapSink(whole, scenario, mode="offline", pair="offline") as sink:
        run_offline(scenario, sinks=[sink], pair="offline")
    data = whole.read_bytes()
    cut = folder / "cut.mcap"
    cut.write_bytes(data[: len(data) * 9 // 10])
    return cut


def _file_in_the_way(tmp_path: Path) -> str:
    (tmp_path / "file").write_text("")
    return str(tmp_path / "file" / "out.mcap")


def _partial_is_a_directory(tmp_path: Path) -> str:
    (tmp_path / "out.mcap.partial").mkdir()
    return str(tmp_path / "out.mcap")


@pytest.mark.parametrize(("make_output", "reason"), [
    (_file_in_the_way, "Not a directory"),
    (_partial_is_a_directory, "is a directory"),
    (lambda tmp_path: str(tmp_path), "is a directory"),
    (lambda tmp_path: str(tmp_path / "no" / "such" / "out.mcap"), "no directory"),
    (lambda tmp_path: str(tmp_path / "new") + os.sep, "names a directory"),
    (lambda tmp_path: "", "empty"),
], ids=["parent-is-a-file", "partial-is-a-directory", "output-is-a-directory", "no-directory",
        "trailing-slash", "empty"])
def test_an_unusable_output_exits_2_naming_it_and_the_reason(tmp_path, cut_recording, capsys, make_output,
                                                             reason) -> None:
    output = make_output(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main(["salvage", str(cut_recording), output]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    # The user's path, not the temporary file next to it, leads the message.
    named = output or "OUT.mcap"
    assert f"error: {named}: " in err and reason in err, err
    assert not output or f"{output}.partial:" not in err
    # Nothing was left behind (the temporary file included).
    assert sorted(tmp_path.rglob("*")) == before


def test_the_temporary_file_is_never_the_recording_being_read(tmp_path, cut_recording, capsys) -> None:
    # salvage X.mcap.partial X.mcap would open its input for writing, emptying it, before reading it.
    source = tmp_path / "x.mcap.partial"
    source.write_bytes(cut_recording.read_bytes())
    assert main(["salvage", str(source), str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert f"error: {tmp_path / 'x.mcap'}: " in err and "being salvaged" in err
    assert source.read_bytes() == cut_recording.read_bytes()
    assert not (tmp_path / "x.mcap").exists()


def test_salvage_still_writes_a_valid_file_and_no_temporary_one(tmp_path, cut_recording, capsys) -> None:
    out = tmp_path / "fixed.mcap"
    assert main(["salvage", str(cut_recording), str(out), "--quiet"]) == 0
    assert not read_recording(out).truncated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fixed.mcap"]


# Processes and a signal timed against their progress: run on their own, before the parallel part.
@pytest.mark.realtime
def test_ctrl_c_exits_130_and_leaves_no_file(tmp_path, cut_recording) -> None:
    out = tmp_path / "fixed.mcap"
    partial = tmp_path / "fixed.mcap.partial"
    with cli_process("salvage", str(cut_recording), str(out)) as proc:
        # The temporary file exists from the first record written to the last: salvage is at work.
        wait_while_running(proc, partial.exists, 60, "salvage starting to write")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "interrupted" in err and str(out) in err
    assert not partial.exists() and not out.exists()


@pytest.mark.parametrize("command", ["report", "salvage"])
def test_a_fifo_given_as_the_recording_exits_2_at_once(tmp_path: Path, command: str) -> None:
    # Opening a FIFO that nothing writes to waits for ever, and a pipe cannot be read with seeks.
    fifo = tmp_path / "recording.mcap"
    os.mkfifo(fifo)
    args = [str(fifo), str(tmp_path / "out.mcap")] if command == "salvage" else [str(fifo)]
    with cli_process(command, *args) as proc:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, err
    assert err == f"teleop-scenario: error: {fifo}: not a regular file (a recording is read with seeks: " \
                  "give the file itself, not a pipe or a device)\n"


def test_a_directory_given_as_the_recording_is_named_as_one(tmp_path: Path, capsys) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert capsys.readouterr().err == f"teleop-scenario: error: {tmp_path}: a directory, not a recording\n"


def test_journals_that_are_not_a_directory_exit_2_naming_them(tmp_path: Path, cut_recording, capsys) -> None:
    missing = tmp_path / "no-logs"
    fixed = tmp_path / "fixed.mcap"
    assert main(["salvage", str(cut_recording), str(fixed), "--journals", str(missing)]) == 2
    err = capsys.readouterr().err
    assert f"error: {missing}: no such directory" in err and "Traceback" not in err, err
    assert not (tmp_path / "fixed.mcap").exists()
