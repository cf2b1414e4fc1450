"""The real-time runner's files: one log per process, named without spaces."""

from __future__ import annotations

from pathlib import Path

from common.scenario_file import load_scenario
from scenarios.realtime import RunProcesses
from tests.conftest import PAPER


def test_every_process_log_is_named_without_spaces(tmp_path: Path) -> None:
    run = RunProcesses(PAPER, [], load_scenario(PAPER), tmp_path, "paper_example")
    # Stand-ins that exit at once, under the runner's own names of its processes (``python -c pass``).
    for name in ("recorder", "link emulator", "slave", "master", "cpu hog"):
        run.spawn(name, "", ["pass"], wait_ready=False)
    run.restart("link emulator")
    run.stop_all()
    logs = sorted(path.name for path in (tmp_path / "logs").glob("*.log"))
    assert logs == ["cpu_hog.log", "link_emulator.log", "link_emulator.restart1.log", "master.log",
                    "recorder.log", "slave.log"]
