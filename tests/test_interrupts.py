"""Ctrl-C, pressed twice: the runs still stop cleanly, keep their recording and write their summary.

The first SIGINT stops a run; a second one that comes while it stops its processes and writes its files
must not interrupt that: raised in the middle of a ``wait`` or of building the trace, it would leave
orphan processes, an unfinished recording and no summary.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scenarios.recording.reader import read_recording
from tests.conftest import PAPER, ROOT, cli_process, wait_while_running

#: The second Ctrl-C comes this long after the first: while the run is stopping (which the run's message
#: about it confirms; an offline run of a few simulated seconds takes longer than this to write its files).
SECOND_AFTER_S = 0.02
#: Until the command says it is still stopping, further Ctrl-Cs follow at the same interval for at most
#: this long: two signals that reach a process before it is scheduled again are one (a pending signal is
#: a flag), which on a busy machine would leave the stopping run without a second Ctrl-C at all.
MORE_FOR_S = 1.0
STILL_STOPPING = b"still stopping"


def _run(out: Path, *args: str) -> contextlib.AbstractContextManager[subprocess.Popen[str]]:
    return cli_process("run", str(PAPER), "--out", str(out), "--no-report", *args)


def _interrupt_twice_once_recording(proc: subprocess.Popen[str], recording: Path, least_bytes: int,
                                    timeout_s: float) -> str:
    """Ctrl-C once the run is under way, then again while it stops; what it wrote to stderr meanwhile."""
    wait_while_running(proc, lambda: recording.exists() and recording.stat().st_size >= least_bytes,
                       timeout_s, "the run getting going")
    proc.send_signal(signal.SIGINT)
    assert proc.stderr is not None
    said = bytearray()
    until = time.monotonic() + MORE_FOR_S
    while STILL_STOPPING not in said and proc.poll() is None and time.monotonic() < until:
        time.sleep(SECOND_AFTER_S)
        while select.select([proc.stderr], [], [], 0)[0]:
            chunk = os.read(proc.stderr.fileno(), 65536)
            if not chunk:
                break
            said += chunk
        if STILL_STOPPING not in said:
            proc.send_signal(signal.SIGINT)
    return said.decode()


def _assert_stopped_and_kept(proc: subprocess.Popen[str], out: Path, timeout_s: float, said: str) -> str:
    _, rest = proc.communicate(timeout=timeout_s)
    err = said + rest
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    assert "still stopping" in err, f"the second Ctrl-C came after the run had stopped: {err}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True
    recording = read_recording(out / "recording.mcap")
    assert not recording.truncated, recording.problem
    assert len(recording.trace) > 0
    return err


@pytest.mark.realtime  # two signals 20 ms apart: under load they may merge into one
def test_a_second_ctrl_c_does_not_break_an_offline_run_that_is_stopping(tmp_path: Path) -> None:
    with _run(tmp_path, "--mode", "offline", "--set", "duration_s=120") as proc:
        said = _interrupt_twice_once_recording(proc, tmp_path / "recording.mcap", 2_000_000, 60)
        _assert_stopped_and_kept(proc, tmp_path, 60, said)


@pytest.mark.realtime
def test_a_second_ctrl_c_does_not_orphan_the_processes_of_a_realtime_run(tmp_path: Path) -> None:
    # Only the runner is signalled (as `kill -INT` would), not its children; cli_process kills the
    # whole group (the runner's children are in it) whatever happens.
    with _run(tmp_path, "--mode", "realtime", "--set", "duration_s=30") as proc:
        said = _interrupt_twice_once_recording(proc, tmp_path / "recording.mcap", 100_000, 60)
        pids = json.loads((tmp_path / "logs" / "processes.json").read_text())
        assert {"recorder", "link emulator", "master", "slave"} <= pids.keys()
        _assert_stopped_and_kept(proc, tmp_path, 60, said)
        alive = [name for name, pid in pids.items() if _alive(pid)]
    assert not alive, f"still running after the run stopped: {alive}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A child the runner has not reaped yet is a zombie, not a running process.
    stat = Path(f"/proc/{pid}/stat")
    return stat.exists() and stat.read_text().rsplit(")", 1)[-1].split()[0] != "Z"


_INTERRUPT_ONCE = """
import os, signal, sys, time
from runtime.signals import interrupt_once
if sys.argv[1] == "ignored":
    signal.signal(signal.SIGINT, signal.SIG_IGN)
with interrupt_once("prog"):
    try:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.5)
        print("not interrupted")
    except KeyboardInterrupt:
        print("interrupted")
        os.kill(os.getpid(), signal.SIGINT)  # the second: it must not raise
        time.sleep(0.5)
        print("the second did not raise")
"""


@pytest.mark.parametrize(("inherited", "expected"), [
    ("default", ["interrupted", "the second did not raise"]),
    # A process started with Ctrl-C ignored (nohup, `cmd &` in a script) must stay that way.
    ("ignored", ["not interrupted"]),
])
def test_interrupt_once_raises_once_and_keeps_an_inherited_ignore(inherited: str,
                                                                  expected: list[str]) -> None:
    done = subprocess.run([sys.executable, "-c", _INTERRUPT_ONCE, inherited], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:-1] == expected
    assert ("still stopping" in done.stderr) is (inherited == "default"), done.stderr


@pytest.mark.realtime  # timed against the command's imports, which a loaded machine slows down
def test_a_ctrl_c_while_a_command_still_imports_ends_it_with_one_line_and_status_130(tmp_path: Path) -> None:
    # The console script, not `python -m`: its entry point is what imports the command's modules.
    out = tmp_path / "out"
    with cli_process("run", str(PAPER), "--mode", "offline", "--out", str(out), console_script=True) as proc:
        # numpy is among the first modules it loads and zenoh among the last: signal in between.
        maps = Path(f"/proc/{proc.pid}/maps")
        wait_while_running(proc, lambda: "numpy" in maps.read_text(), 30, "numpy being loaded")
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert not out.exists(), "the signal came after the command had started: nothing was tested"
    assert (proc.returncode, err) == (130, "teleop-scenario: interrupted\n")
