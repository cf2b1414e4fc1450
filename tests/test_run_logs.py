"""The real-time runner's files: one log per process, named without spaces."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from common.scenario_file import load_scenario
from scenarios import realtime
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


def test_a_process_that_does_not_stop_leaves_its_stacks_in_its_log(tmp_path: Path, monkeypatch) -> None:
    # A stand-in that ignores SIGTERM, as a stuck process would, and prints its threads on SIGUSR2 as
    # the stations and the recorder do: killed after the stop timeout, its log says where it was.
    monkeypatch.setattr(realtime, "STOP_TIMEOUT_S", 0.5)
    run = RunProcesses(PAPER, [], load_scenario(PAPER), tmp_path, "paper_example")
    stuck = ("import signal, sys, time\n"
             "from runtime.signals import dump_threads_on_sigusr2\n"
             "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
             "dump_threads_on_sigusr2()\n"
             "def waiting_for_nothing():\n"
             "    print('started', file=sys.stderr, flush=True)\n"
             "    while True:\n"
             "        time.sleep(0.05)\n"
             "waiting_for_nothing()\n")
    child = run.spawn("slave", "", [stuck], wait_ready=False)
    deadline = time.monotonic() + 30
    while "started" not in child.log_path.read_text() and time.monotonic() < deadline:
        time.sleep(0.05)
    run.stop(child)
    assert child.proc.returncode == -signal.SIGKILL
    log = child.log_path.read_text()
    assert "most recent call first" in log and "waiting_for_nothing" in log, log
