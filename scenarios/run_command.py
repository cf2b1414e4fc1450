"""``teleop-scenario run FILE``: one scenario, offline or on real processes, into a run's folder.

It writes ``DIR/recording.mcap``, ``DIR/summary.json`` and ``DIR/report.png``. Offline, both stations run
in this process (:mod:`scenarios.offline`) and their messages go straight to the recording; in real
time, the processes of :mod:`scenarios.realtime` run it and the summary is computed from the recording
alone. Exit codes: 0, ran and stable; 1, ran but unstable (or a process failed); 2, bad command line or
bad scenario (the message names the file, the key and the reason); 130, interrupted with Ctrl-C (what
ran until then is still written).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenario
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from runtime.pair import PAIR_RULE, pair_from_name, pair_id
from runtime.transport import free_loopback_port
from scenarios.prog import PROG
from scenarios.progress import Progress, note_compiling
from scenarios.realtime import PHASE_LOCKED, run_realtime
from scenarios.recorded_run import CREATE, WRITE, RecordingWriteError, recorded_offline_run
from scenarios.recording.commands import realtime_run_summary
from scenarios.recording.reader import RecordingError
from scenarios.recording.recorder import DEFAULT_PORT, live_port
from scenarios.report.drawing import ReportDrawer, report_drawer
from scenarios.report.plot import write_report
from scenarios.report.summary import describe, write_summary
from scenarios.report.trace import Trace

#: The mode of a run without --mode: the system as it is deployed, on real processes.
DEFAULT_MODE = "realtime"


def _write_outputs(args: argparse.Namespace, scenario: Scenario, out: Path, trace: Trace,
                   summary: dict[str, Any], wall_s: float, more: str = "",
                   drawer: ReportDrawer | None = None) -> str | None:
    """Write summary.json and report.png of a run (by ``drawer`` if given), and say what was written.

    Returns None, or why a file could not be written (a directory in its place, a full disk).
    """
    try:
        write_summary(summary, out / "summary.json")
        if not args.no_report:
            draw = drawer.draw if drawer is not None else write_report
            draw(trace, summary, scenario.controller.period_s, out / "report.png")
    except OSError as error:
        return f"{error.filename or out}: cannot write: {error.strerror or error}"
    if not args.quiet:
        print(describe(summary, wall_s))
        written = [out / "summary.json", out / "recording.mcap"]
        written += [] if args.no_report else [out / "report.png"]
        print(f"  wrote {', '.join(map(str, written))}{more}")


def command_run(args: argparse.Namespace) -> int:
    """Run one scenario and write summary.json and report.png.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``run``.

    Returns
    -------
    int
        The exit code.
    """
    try:
        scenario = load_scenario(args.file, args.set)
    except ConfigError as error:
        return bad_input(PROG, str(error))
    out = Path(args.out) if args.out else Path("runs") / scenario.name
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return bad_input(PROG, f"--out {out}: cannot create the directory: {error.strerror}")
    mode = args.mode or DEFAULT_MODE
    if not args.quiet:
        # run's default differs from sweep's and from the quick start's --mode offline: say which it is.
        why = f"--mode {mode}" if args.mode else (
            "run's default; --mode offline runs the deterministic simulation in one process, as sweep does "
            "by default")
        print(f"{scenario.name}: {mode} run ({why})", flush=True)
    pair = args.pair or pair_from_name(scenario.name)
    if mode == "realtime":
        return _command_run_realtime(args, scenario, out, pair)
    if args.live is not None:
        return bad_input(PROG, "--live: only a real-time run has a live view (--mode realtime); open an "
                               "offline run's recording.mcap in Foxglove instead")
    if args.phase_lock:
        return bad_input(PROG, "--phase-lock: only a real-time run has a slave clock to lock (--mode "
                               "realtime); offline, both stations tick on one virtual clock")
    # Started first, so that matplotlib is ready on the other core when the run ends.
    with report_drawer(not args.no_report) as drawer:
        return _command_run_offline(args, scenario, out, pair, drawer)


def _command_run_offline(args: argparse.Namespace, scenario: Scenario, out: Path, pair: str,
                         drawer: ReportDrawer | None) -> int:
    """``run --mode offline``: the run and its recording, then the summary and the report."""
    note_compiling(not args.quiet, [scenario])
    progress = Progress(f"{scenario.name} (offline)", enabled=not args.quiet)
    start = time.perf_counter()
    recording = out / "recording.mcap"

    def start_report(trace: Trace, summary: dict[str, Any]) -> None:
        # Drawn by the drawer's process while this one writes the recording.
        if drawer is not None:
            drawer.start(trace, summary, scenario.controller.period_s, out / "report.png")

    try:
        run = recorded_offline_run(scenario, recording, pair, progress, simulated=start_report)
    except RecordingWriteError as error:
        progress.finish()
        if error.stage == CREATE:
            return bad_input(PROG, f"--out {out}: cannot create recording.mcap: {error.reason}")
        if error.stage == WRITE:
            print(f"{PROG}: error: {recording}: cannot write: {error.reason}; the messages written before "
                  "it are readable with 'teleop-scenario report'", file=sys.stderr)
        else:
            print(f"{PROG}: error: {recording}: cannot finish the file: {error.reason}; "
                  "'teleop-scenario salvage' recovers its complete chunks", file=sys.stderr)
        return EXIT_FAILED
    except BaseException:
        progress.finish()
        raise
    wall_s = time.perf_counter() - start
    progress.finish()
    summary = run.summary
    problem = _write_outputs(args, scenario, out, run.trace, summary, wall_s, drawer=drawer)
    if problem:
        return bad_input(PROG, problem)
    if run.interrupted:
        print(f"{PROG}: interrupted; the results so far were written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if summary["stable"] else EXIT_FAILED


def _command_run_realtime(args: argparse.Namespace, scenario: Scenario, out: Path, pair: str) -> int:
    """``run --mode realtime``: the processes, then the summary and report from the recording."""
    live_port = None
    if args.live is not None:
        live_port = args.live or free_loopback_port()
        if not args.quiet:
            print(f"{PROG}: live view of pair {pair} on ws://127.0.0.1:{live_port} (in Foxglove: Open "
                  "connection, Foxglove WebSocket)", file=sys.stderr)
    progress = Progress(f"{scenario.name} (realtime)", enabled=not args.quiet)
    start = time.perf_counter()
    run = run_realtime(Path(args.file), args.set, scenario, out, progress, pair=pair, live_port=live_port,
                       station_args=PHASE_LOCKED if args.phase_lock else None)
    wall_s = time.perf_counter() - start
    progress.finish()
    if run.failure:
        print(f"{PROG}: run failed: {run.failure}", file=sys.stderr)
    try:
        recording, summary, note = realtime_run_summary(run)
    except RecordingError as error:
        print(f"{PROG}: no usable recording: {error}", file=sys.stderr)
        return EXIT_FAILED
    if note:
        print(f"{PROG}: {note}", file=sys.stderr)
    problem = _write_outputs(args, scenario, out, recording.trace, summary, wall_s,
                             f"; process logs in {out / 'logs'}")
    if problem:
        return bad_input(PROG, problem)
    if run.interrupted:
        print(f"{PROG}: interrupted; the recording and the results so far were written",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_OK if summary["stable"] and not run.failure else EXIT_FAILED


def add_run_parser(verbs: argparse._SubParsersAction) -> None:
    """Add the ``run`` sub-command.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command set of ``teleop-scenario``'s parser.
    """
    run = verbs.add_parser(
        "run",
        help="run one scenario file",
        description="Run one scenario and write DIR/summary.json and DIR/report.png.",
    )
    run.add_argument("file", metavar="FILE", help="the scenario (TOML), e.g. scenarios/paper_example.toml")
    run.add_argument("--mode", choices=("offline", "realtime"),
                     help="realtime (the default): the stations, the link emulator and the recorder as "
                          "processes on loopback; offline: both stations in one process, virtual time, "
                          "deterministic")
    run.add_argument("--out", metavar="DIR", help="output directory (default: runs/<scenario name>)")
    run.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                     help="override a key of the file, e.g. --set controller.K2=5 (repeatable; the value is "
                          "a TOML value, or a bare word taken as a string)")
    run.add_argument("--pair", type=pair_id, metavar="ID",
                     help="the pair: the recording's topics are teleop/<ID>/... (default: the scenario's "
                          "name, with any character a pair id may not hold replaced by '_'); " + PAIR_RULE)
    run.add_argument("--live", type=live_port, nargs="?", const=DEFAULT_PORT, metavar="PORT",
                     help="real time only: serve the live view (Foxglove WebSocket) on 127.0.0.1:PORT while "
                          f"the run goes on (default {DEFAULT_PORT}; 0: any free port). Give it after FILE")
    run.add_argument("--phase-lock", action="store_true",
                     help="real time only: lock the slave's ticks to the master's arrivals (teleop-slave "
                          "--phase-lock): a tick less of loop delay, more deadline misses where the "
                          "stations, the link emulator and the recorder share few cores")
    run.add_argument("--quiet", action="store_true", help="print nothing but errors")
    run.add_argument("--no-report", action="store_true", help="skip report.png (faster for scripted runs)")
    run.set_defaults(handler=command_run)
