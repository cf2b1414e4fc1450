"""The real-time runner: a scenario end to end on real processes, on loopback.

It starts, as separate processes and in this order, the recorder, the link emulator, the slave and the
master, on ports it chooses; waits until each is ready; lets the stations run for ``duration_s`` of
operation; then stops the emulator and the recorder, which finishes the recording. The summary and the
report are computed from the recording alone (:mod:`scenarios.recording.reader`).

If a process dies or fails to start, the others are stopped, the recording is kept, and the runner says
which process it was and why (its exit code and the end of its log); the run then counts as failed.
Ctrl-C stops everything in the same order and keeps the recording. Each process's standard error is
kept in ``DIR/logs/<process>.log`` (``recorder``, ``link_emulator``, ``slave``, ``master``), and their
process ids in ``DIR/logs/processes.json``. Each station process keeps a journal of what it sends in
``DIR/logs/<station>-<epoch>.journal`` (:mod:`runtime.journal`), which the recorder merges into the
recording when it stops, so that the recording misses nothing the network dropped; the journals are
deleted once the recorder has finished cleanly (the recording then holds all they held), and kept
otherwise.

A run may be given :class:`TimedAction`s, which the fault suite (:mod:`scenarios.faults`) uses to kill,
restart or signal a process, or to load a core, at given times; what was done when (on
``CLOCK_MONOTONIC``, the clock the stations and the recorder stamp with) is kept in
``DIR/logs/events.json``.

The runner itself opens no zenoh session, so it can start its children with ``subprocess`` safely.
"""

from __future__ import annotations

import contextlib
import ctypes
import json
import select
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from common.config import Scenario
from runtime.entry import module_command
from runtime.journal import journal_files
from runtime.pair import pair_from_name
from runtime.transport import free_loopback_port

#: How long a process may take to say it is ready.
READY_TIMEOUT_S = 30.0
#: How long past ``duration_s`` the stations may take to finish (they wait for each other first).
GRACE_S = 30.0
#: How long a process may take to stop after SIGTERM before it is killed.
STOP_TIMEOUT_S = 10.0
#: How long the recorder may take: it merges the stations' journals before it finishes the file, about
#: 2.5 s for 10 minutes of a 1 kHz pair on this project's VM.
RECORDER_STOP_TIMEOUT_S = 300.0
#: How long a process that did not stop is given to print its threads' stacks (SIGUSR2) before SIGKILL.
DUMP_WAIT_S = 1.0
POLL_S = 0.05
#: The station arguments of a run whose slave is locked to the master's arrivals (``run --phase-lock``).
PHASE_LOCKED: Mapping[str, Sequence[str]] = {"slave": ("--phase-lock",)}
#: How long the slave and the recorder keep going after the master exits (which it does 0.1 s after
#: its last message, runtime.station.LINGER_S): by then the slave has answered the last master tick.
SETTLE_S = 0.05
#: The processes, in the stages they are stopped in: the stations first (they print their final
#: statistics), then the emulator, then the recorder, so that the recording sees everything. The
#: processes of a stage are stopped together.
STOP_STAGES = (("master", "slave", "cpu hog"), ("link emulator",), ("recorder",))
STOP_ORDER = tuple(name for stage in STOP_STAGES for name in stage)
#: prctl's option that sends the calling process a signal when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _stop_with_the_runner() -> None:
    """In a child, before it runs: SIGTERM it when the runner dies, however the runner dies.

    A runner killed outright (SIGKILL, a crash) would otherwise leave its children running: stations and
    a link emulator holding their ports, and a recorder that never finishes its file. With this they stop
    as on the runner's own SIGTERM, the recorder finishing the recording. Where the C library cannot be
    asked (not Linux), nothing is done.
    """
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


#: A process that spins on one core (the fault suite's CPU hog); it pins itself to the core it is given.
_HOG = "import os, sys; os.sched_setaffinity(0, {int(sys.argv[1])})\nwhile True: pass"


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
    """What happened: the recording, the failure if there was one, and the actions done."""

    recording: Path
    failure: str | None = None
    interrupted: bool = False
    #: The stations' journals' directory; they are kept there when the recorder did not finish its file.
    journals: Path | None = None
    children: list[str] = field(default_factory=list)
    #: ``(CLOCK_MONOTONIC ns, what)`` of every action done, in order.
    events: list[tuple[int, str]] = field(default_factory=list)


@dataclass(frozen=True)
class TimedAction:
    """Something done to a run ``at_s`` seconds after the master was started.

    ``act`` is called with the run's :class:`RunProcesses` and returns what it did, in words.
    """

    at_s: float
    act: Callable[[RunProcesses], str]


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class RunProcesses:
    """The processes of one run: started, watched, restarted, signalled and stopped by name.

    Parameters
    ----------
    scenario_file : Path
        The scenario every process reads.
    overrides : sequence of str
        Its ``--set`` overrides.
    scenario : Scenario
        The validated scenario.
    out : Path
        The output directory (logs go to ``out/logs``).
    pair : str
        The pair the processes run under (the recording's topics are ``teleop/<pair>/...``).
    """

    def __init__(self, scenario_file: Path, overrides: Sequence[str], scenario: Scenario, out: Path,
                 pair: str) -> None:
        self.scenario_file, self.overrides, self.scenario, self.out = scenario_file, overrides, scenario, out
        self.pair = pair
        self.children: list[_Child] = []
        #: How each process was started, for restarts: module, arguments.
        self._commands: dict[str, tuple[str, list[str]]] = {}
        #: Processes that an action stopped on purpose: their exit is not a failure.
        self.expected_exits: set[str] = set()
        (out / "logs").mkdir(parents=True, exist_ok=True)

    def scenario_args(self) -> list[str]:
        """The arguments that give a process the run's scenario and pair."""
        args = ["--config", str(self.scenario_file)]
        for text in self.overrides:
            args += ["--set", text]
        return [*args, "--pair", self.pair]

    def child(self, name: str) -> _Child | None:
        """The newest process of that name."""
        return next((c for c in reversed(self.children) if c.name == name), None)

    def _running(self, name: str) -> _Child | None:
        child = self.child(name)
        return child if child is not None and child.proc.poll() is None else None

    def spawn(self, name: str, module: str, args: list[str], wait_ready: bool) -> _Child:
        """Start a process; one started with ``wait_ready`` must print ``ready`` (see :meth:`ready`)."""
        self._commands[name] = (module, args)
        runs = sum(c.name == name for c in self.children)
        stem = name.replace(" ", "_")  # a file name without spaces: logs/link_emulator.log
        log_path = self.out / "logs" / (f"{stem}.log" if not runs else f"{stem}.restart{runs}.log")
        log = log_path.open("w")
        command = module_command(module, *args) if module else [sys.executable, "-c", *args]
        proc = subprocess.Popen(command, stdout=subprocess.PIPE if wait_ready else subprocess.DEVNULL,
                                stderr=log, stdin=subprocess.DEVNULL, text=True,
                                preexec_fn=_stop_with_the_runner)
        child = _Child(name, proc, log_path, log)
        self.children.append(child)
        # Who is who, for a user (or a test) who wants to look at or signal one of them.
        pids = {c.name: c.proc.pid for c in self.children if c.proc.poll() is None}
        (self.out / "logs" / "processes.json").write_text(json.dumps(pids, indent=2) + "\n")
        self.expected_exits.discard(name)
        return child

    def ready(self, children: Sequence[_Child]) -> None:
        """Wait until each of these processes printed ``ready``, all at once.

        Raises
        ------
        RuntimeError
            Naming the first process that exited or was not ready within :data:`READY_TIMEOUT_S`.
        """
        deadline = time.monotonic() + READY_TIMEOUT_S
        waiting = {c.proc.stdout: c for c in children if c.proc.stdout is not None}
        while waiting:
            readable, _, _ = select.select(list(waiting), [], [], max(0.0, deadline - time.monotonic()))
            if not readable:
                child = next(iter(waiting.values()))
                self._refuse(child, f"not ready after {READY_TIMEOUT_S:g} s")
            for stream in readable:
                child = waiting.pop(stream)
                if stream.readline().strip() != "ready":
                    self._refuse(child, None)

    def _refuse(self, child: _Child, why: str | None) -> None:
        if child.proc.poll() is None:
            child.proc.kill()
        code = child.proc.wait(timeout=STOP_TIMEOUT_S)
        why = why or f"exit code {code}"
        raise RuntimeError(f"the {child.name} failed to start ({why}):\n{child.tail()}")

    def kill(self, name: str, expected: bool = True) -> str:
        """SIGKILL a process.

        Parameters
        ----------
        name : str
            Which.
        expected : bool
            True: the run goes on without it (until a restart); False: its death fails the run, as an
            unexpected one would.

        Returns
        -------
        str
            What was done.
        """
        child = self._running(name)
        if child is None:
            return f"{name} not running, not killed"
        if expected:
            self.expected_exits.add(name)
        child.proc.kill()
        child.proc.wait()
        return f"killed the {name} (pid {child.proc.pid})"

    def restart(self, name: str, **replaced: str) -> str:
        """Start a process again as it was started, with some ``--flag value`` pairs replaced.

        Parameters
        ----------
        name : str
            Which.
        **replaced : str
            ``duration_s="2.5"`` replaces the value of ``--duration-s``.

        Returns
        -------
        str
            What was done.
        """
        module, args = self._commands[name]
        args = list(args)
        for option, value in replaced.items():
            flag = "--" + option.replace("_", "-")
            args[args.index(flag) + 1] = value
        child = self.spawn(name, module, args, wait_ready=False)
        return f"restarted the {name} (pid {child.proc.pid})"

    def send_signal(self, name: str, signum: int) -> str:
        """Send a signal to a process.

        Returns
        -------
        str
            What was done.
        """
        child = self._running(name)
        if child is None:
            return f"{name} not running, not signalled"
        child.proc.send_signal(signum)
        return f"sent {signal.Signals(signum).name} to the {name}"

    def start_hog(self, cpu: int) -> str:
        """Start a process that spins on one core, at normal priority.

        Returns
        -------
        str
            What was done.
        """
        self.spawn("cpu hog", "", [_HOG, str(cpu)], wait_ready=False)
        return f"started a CPU hog on core {cpu}"

    def stop_hog(self) -> str:
        """Stop the CPU hog.

        Returns
        -------
        str
            What was done.
        """
        child = self.child("cpu hog")
        if child is not None:
            self.expected_exits.add("cpu hog")
            self.stop(child)
        return "stopped the CPU hog"

    def failed(self) -> str | None:
        """Why the run has failed, if a process that should be running has exited.

        Returns
        -------
        str or None
            The process, its exit code and the end of its log; None while all is well.
        """
        for name in STOP_ORDER:
            child = self.child(name)
            if child is None or name in self.expected_exits:
                continue
            code = child.proc.poll()
            # The master exits by itself, with 0, after duration_s of operation, and the slave with 0 once
            # the master's last state has reached it.
            if code is not None and not (name in ("master", "slave") and code == 0):
                return f"the {name} died (exit code {code}):\n{child.tail()}"
        return None

    def stop(self, child: _Child) -> None:
        """Stop one process: SIGTERM; after :data:`STOP_TIMEOUT_S`, SIGUSR2 for its stacks, then SIGKILL."""
        self._stop_together([child])

    def _stop_together(self, children: Sequence[_Child]) -> None:
        for child in children:
            if child.proc.poll() is None:
                child.proc.send_signal(signal.SIGTERM)
        recorder = any(child.name == "recorder" for child in children)
        deadline = time.monotonic() + (RECORDER_STOP_TIMEOUT_S if recorder else STOP_TIMEOUT_S)
        for child in children:
            try:
                child.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                # Where it is stuck, into its log (the stations and the recorder print every thread's
                # stack on SIGUSR2), so that a process that had to be killed can be understood after.
                child.proc.send_signal(signal.SIGUSR2)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.proc.wait(timeout=DUMP_WAIT_S)
                child.proc.kill()
                child.proc.wait()
            child.log.close()

    def stop_all(self) -> None:
        """Stop every process, stage by stage (:data:`STOP_STAGES`)."""
        for stage in STOP_STAGES:
            self._stop_together([c for c in self.children if c.name in stage])


def run_realtime(
    scenario_file: Path,
    overrides: Sequence[str],
    scenario: Scenario,
    out: Path,
    progress: Callable[[float], None] | None = None,
    actions: Sequence[TimedAction] = (),
    station_args: Mapping[str, Sequence[str]] | None = None,
    pair: str | None = None,
    live_port: int | None = None,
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
    actions : sequence of TimedAction
        Done in order of ``at_s`` while the run goes on (the fault suite's faults).
    station_args : mapping, optional
        More arguments for ``"master"`` or ``"slave"`` (e.g. ``--clock-step-ms``, or
        :data:`PHASE_LOCKED`).
    pair : str, optional
        The pair (default: made from the scenario's name, :func:`runtime.pair.pair_from_name`), so that
        every run of a scenario has the same topics.
    live_port : int, optional
        Have the recorder serve the live view (:mod:`scenarios.recording.live`) on this port.

    Returns
    -------
    RealtimeRun
        Where the recording is, what failed if anything did, and the actions done.
    """
    recording = out / "recording.mcap"
    journals = out / "logs"
    run = RunProcesses(scenario_file, overrides, scenario, out, pair or pair_from_name(scenario.name))
    result = RealtimeRun(recording=recording, journals=journals)
    record_port, master_port, slave_port = free_loopback_port(), free_loopback_port(), free_loopback_port()
    common = run.scenario_args()
    pending = sorted(actions, key=lambda a: a.at_s)
    try:
        # The recorder and the emulator start together; the stations only once both are ready, so that
        # the recording misses nothing and the stations' first connection attempt succeeds.
        run.ready([
            run.spawn("recorder", "scenarios.recording.recorder",
                      [*common, "--out", str(recording), "--journals", str(journals),
                       "-l", _endpoint(record_port),
                       *(() if live_port is None else ("--live", str(live_port)))],
                      wait_ready=True),
            run.spawn("link emulator", "scenarios.link.emulator",
                      [*common, "--master-side", _endpoint(master_port),
                       "--slave-side", _endpoint(slave_port), "--record", _endpoint(record_port)],
                      wait_ready=True),
        ])
        # The master runs duration_s of operation; the slave runs until the master is done, so that its
        # samples cover every master tick, and is then stopped.
        extra = station_args or {}
        run.spawn("slave", "slave_station.station",
                  [*common, "--journal-dir", str(journals), "--quiet", "--link-emulated",
                   "-e", _endpoint(slave_port), "-e", _endpoint(record_port), *extra.get("slave", ())],
                  wait_ready=False)
        run.spawn("master", "master_station.station",
                  [*common, "--journal-dir", str(journals), "--duration-s", str(scenario.duration_s),
                   "--quiet", "--link-emulated",
                   "-e", _endpoint(master_port), "-e", _endpoint(record_port), *extra.get("master", ())],
                  wait_ready=False)
        started = time.monotonic()
        deadline = started + scenario.duration_s + GRACE_S + max((a.at_s for a in pending), default=0.0)
        while True:
            now = time.monotonic()
            while pending and now - started >= pending[0].at_s:
                done = pending.pop(0).act(run)
                result.events.append((time.monotonic_ns(), done))
            failure = run.failed()
            if failure is not None:
                raise RuntimeError(failure)
            master = run.child("master")
            if master is not None and "master" not in run.expected_exits and master.proc.poll() == 0:
                break
            if now > deadline:
                raise RuntimeError(f"the master did not finish within duration_s + {GRACE_S:g} s")
            if progress is not None:
                progress(min(1.0, (now - started) / scenario.duration_s))
            time.sleep(POLL_S)
        time.sleep(SETTLE_S)
    except RuntimeError as failure:
        result.failure = str(failure)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        run.stop_all()
        _write_events(out, result.events)
    result.children = [c.name for c in run.children]
    recorder = run.child("recorder")
    recorder_failed = recorder is not None and recorder.proc.returncode not in (0, -signal.SIGTERM)
    if result.failure is None and recorder_failed:
        result.failure = f"the recorder failed (exit code {recorder.proc.returncode}):\n{recorder.tail()}"
    if recorder is not None and recorder.proc.returncode == 0:
        # The recording now holds every message of the journals: they would only double the run's size.
        for journal in journal_files([journals]):
            journal.unlink()
    return result


def _write_events(out: Path, events: list[tuple[int, str]]) -> None:
    entries: list[dict[str, Any]] = [{"mono_ns": at, "what": what} for at, what in events]
    (out / "logs" / "events.json").write_text(json.dumps(entries, indent=2) + "\n")
