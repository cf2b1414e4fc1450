"""The real-time runner: a scenario end to end on real processes, on loopback.

It starts, as separate processes and in this order, the recorder, the link emulator, the slave and the
master, on ports it chooses; waits until each is ready; lets the stations run for ``duration_s`` of
operation; then stops the emulator and the recorder, which finishes the recording. The summary and the
report are computed from the recording alone (:mod:`scenarios.recording`).

If a process dies or fails to start, the others are stopped, the recording is kept, and the runner says
which process it was and why (its exit code and the end of its log); the run then counts as failed.
Ctrl-C stops everything in the same order and keeps the recording. Each process's standard error is
kept in ``DIR/logs/<process>.log``, and their process ids in ``DIR/logs/processes.json``.

The runner itself opens no zenoh session, so it can start its children with ``subprocess`` safely.
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from common.config import Scenario
from runtime.transport import free_loopback_port

#: How long a process may take to say it is ready.
READY_TIMEOUT_S = 30.0
#: How long past ``duration_s`` the stations may take to finish (they wait for each other first).
GRACE_S = 30.0
#: How long a process may take to stop after SIGTERM before it is killed.
STOP_TIMEOUT_S = 10.0
POLL_S = 0.05
#: How long the slave and the recorder keep going after the master's last message.
SETTLE_S = 0.2


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen
    log_path: Path
    log: IO[str]

    def tail(self, lines: int = 8) -> str:
        if not self.log.closed:
            self.log.flush()
        text = self.log_path.read_text(errors="replace").strip().splitlines()
        return "\n".join(f"    {line}" for line in text[-lines:]) or "    (no output)"


@dataclass
class RealtimeRun:
    """What happened: the recording, and the failure if there was one."""

    recording: Path
    failure: str | None = None
    interrupted: bool = False
    children: list[str] = field(default_factory=list)


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class _Runner:
    def __init__(self, scenario_file: Path, overrides: Sequence[str], scenario: Scenario, out: Path) -> None:
        self.scenario_file, self.overrides, self.scenario, self.out = scenario_file, overrides, scenario, out
        self.pair = f"run-{int(time.time() * 1e3) % 10**9}"
        self.children: list[_Child] = []
        (out / "logs").mkdir(parents=True, exist_ok=True)

    def _scenario_args(self) -> list[str]:
        args = ["--config", str(self.scenario_file)]
        for text in self.overrides:
            args += ["--set", text]
        return args

    def start(self, name: str, module: str, args: list[str], wait_ready: bool) -> _Child:
        log_path = self.out / "logs" / f"{name}.log"
        log = log_path.open("w")
        proc = subprocess.Popen([sys.executable, "-m", module, *args],
                                stdout=subprocess.PIPE if wait_ready else subprocess.DEVNULL, stderr=log,
                                stdin=subprocess.DEVNULL, text=True)
        child = _Child(name, proc, log_path, log)
        self.children.append(child)
        # Who is who, for a user (or a test) who wants to look at or signal one of them.
        pids = {c.name: c.proc.pid for c in self.children}
        (self.out / "logs" / "processes.json").write_text(json.dumps(pids, indent=2) + "\n")
        if wait_ready:
            assert proc.stdout is not None
            readable, _, _ = select.select([proc.stdout], [], [], READY_TIMEOUT_S)
            line = proc.stdout.readline() if readable else ""
            if line.strip() != "ready":
                if proc.poll() is None:
                    proc.kill()
                code = proc.wait(timeout=STOP_TIMEOUT_S)
                why = f"exit code {code}" if readable else f"not ready after {READY_TIMEOUT_S:g} s"
                raise RuntimeError(f"the {name} failed to start ({why}):\n{child.tail()}")
        return child

    def stop(self, child: _Child) -> None:
        if child.proc.poll() is None:
            child.proc.send_signal(signal.SIGTERM)
            try:
                child.proc.wait(timeout=STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                child.proc.kill()
                child.proc.wait()
        child.log.close()

    def stop_all(self) -> None:
        # The stations first (they print their final statistics), then the emulator, then the recorder,
        # so that the recording sees everything.
        order = ("master", "slave", "link emulator", "recorder")
        for name in order:
            for child in self.children:
                if child.name == name:
                    self.stop(child)


def run_realtime(
    scenario_file: Path,
    overrides: Sequence[str],
    scenario: Scenario,
    out: Path,
    progress: Callable[[float], None] | None = None,
) -> RealtimeRun:
    """Run a scenario on real processes and record it to ``out/recording.mcap``.

    Parameters
    ----------
    scenario_file : Path
        The scenario file (the children read it themselves).
    overrides : sequence of str
        The ``--set`` overrides, passed on to every child.
    scenario : Scenario
        The validated scenario (for the duration and the rate).
    out : Path
        The output directory.
    progress : callable, optional
        Called with the fraction of ``duration_s`` done.

    Returns
    -------
    RealtimeRun
        Where the recording is, and what failed if anything did.
    """
    recording = out / "recording.mcap"
    runner = _Runner(scenario_file, overrides, scenario, out)
    result = RealtimeRun(recording=recording)
    record_port, master_port, slave_port = free_loopback_port(), free_loopback_port(), free_loopback_port()
    common = [*runner._scenario_args(), "--pair", runner.pair]
    # The master runs duration_s of operation; the slave runs until the master is done, so that its
    # samples cover every master tick, and is then stopped.
    master_args = ["--duration-s", str(scenario.duration_s), "--quiet"]
    try:
        runner.start("recorder", "scenarios.recorder",
                     [*common, "--mode", "realtime", "--out", str(recording), "-l", _endpoint(record_port)],
                     wait_ready=True)
        runner.start("link emulator", "scenarios.link_emulator",
                     [*common, "--master-side", _endpoint(master_port), "--slave-side", _endpoint(slave_port),
                      "--record", _endpoint(record_port)], wait_ready=True)
        runner.start("slave", "slave_station.station",
                     [*common, "--quiet", "-e", _endpoint(slave_port), "-e", _endpoint(record_port)],
                     wait_ready=False)
        master = runner.start(
            "master", "master_station.station",
            [*common, *master_args, "-e", _endpoint(master_port), "-e", _endpoint(record_port)],
            wait_ready=False,
        )
        started = time.monotonic()
        deadline = started + scenario.duration_s + GRACE_S
        while master.proc.poll() != 0:
            for child in runner.children:
                code = child.proc.poll()
                if code is not None and not (child is master and code == 0):
                    raise RuntimeError(f"the {child.name} died (exit code {code}):\n{child.tail()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the master did not finish within duration_s + {GRACE_S:g} s")
            if progress is not None:
                progress(min(1.0, (time.monotonic() - started) / scenario.duration_s))
            time.sleep(POLL_S)
        time.sleep(SETTLE_S)
    except RuntimeError as failure:
        result.failure = str(failure)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        runner.stop_all()
    result.children = [c.name for c in runner.children]
    recorder = next((c for c in runner.children if c.name == "recorder"), None)
    recorder_failed = recorder is not None and recorder.proc.returncode not in (0, -signal.SIGTERM)
    if result.failure is None and recorder_failed:
        result.failure = f"the recorder failed (exit code {recorder.proc.returncode}):\n{recorder.tail()}"
    return result
