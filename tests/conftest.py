"""Shared helpers: the bundled scenarios, a way to load them with overrides, and command processes."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from common.config import Scenario
from common.scenario_file import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "scenarios"
PAPER = SCENARIOS / "paper_example.toml"


def paper(*overrides: str) -> Scenario:
    """The paper example with ``--set`` style overrides."""
    return load_scenario(PAPER, list(overrides))


def identical_masses(mass_kg: float) -> tuple[str, str]:
    """Overrides giving both robots the same mass, as in the paper."""
    return f"plant.master_mass_kg={mass_kg}", f"plant.slave_mass_kg={mass_kg}"


@pytest.fixture
def processes():
    """Station processes started by a test; every one is killed by pid when the test ends."""
    from tests.stations import Processes

    procs = Processes()
    try:
        yield procs
    finally:
        procs.stop_all()


@contextlib.contextmanager
def cli_process(*args: str, console_script: bool = False) -> Iterator[subprocess.Popen[str]]:
    """``teleop-scenario ARGS`` as a process leading a session of its own, text pipes on stdout and stderr.

    A signal can then go to its whole process group, as a terminal's Ctrl-C does; the group (the command
    and every child it started) is killed when the block ends, whatever happened in it. It runs as
    ``python -m scenarios.cli``, or with ``console_script`` as the installed ``teleop-scenario`` (whose
    entry point, :mod:`runtime.entry`, is what imports the command).
    """
    command = [str(Path(sys.executable).with_name("teleop-scenario"))] if console_script else \
        [sys.executable, "-m", "scenarios.cli"]
    proc = subprocess.Popen([*command, *args], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        yield proc
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def wait_while_running(proc: subprocess.Popen[str], done: Callable[[], bool], timeout_s: float,
                       what: str) -> None:
    """Poll until ``done()``; fail, naming ``what``, if the process exits first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, f"{what} did not happen within {timeout_s:g} s"
        time.sleep(0.01)
