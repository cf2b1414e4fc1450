"""``teleop-scenario``: run scenarios and turn them into summaries and reports.

Exit codes: 0, ran and stable; 1, ran but unstable (or a station failed); 2, bad command line or bad
scenario (the message names the file, the key and the reason); 130, interrupted with Ctrl-C (what ran
until then is still written).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenario
from runtime.bad_input import bad_input
from runtime.signals import EXIT_INTERRUPTED, interrupt_once
from scenarios.faults import add_faults_parser
from scenarios.progress import Progress
from scenarios.realtime import run_realtime
from scenarios.recording import McapSink, RecordingError
from scenarios.recording_commands import add_recording_parsers, realtime_run_summary
from scenarios.report_plot import write_report
from scenarios.stability.certify import add_certify_parser
from scenarios.summary import summarize, write_summary
from scenarios.sweep import add_sweep_parser
from scenarios.trace import Trace

PROG = "teleop-scenario"
EXIT_STABLE, EXIT_UNSTABLE, EXIT_BROKEN_PIPE = 0, 1, 141


def _describe(summary: dict[str, Any], wall_s: float) -> str:
    verdict = "stable" if summary["stable"] else f"UNSTABLE, diverged at t = {summary['diverged_at_s']} s"
    if not summary["completed"]:
        verdict += " (run not completed)"
    if summary.get("master_restarts"):
        verdict += (f"; the master restarted {summary['master_restarts']} time(s): the figures are its "
                    "longest run's")
    speed = f", {summary['duration_s'] / wall_s:.0f}x real time" if wall_s > 0 else ""
    return "\n".join([
        f"{summary['scenario']} ({summary['mode']}, {summary['duration_s']:g} s at {summary['rate_hz']:g} Hz"
        f"{speed}): {verdict}",
        f"  tracking   RMSE {summary['tracking_rmse_m']:.4g} m, max {summary['tracking_max_abs_m']:.4g} m; "
        f"final x_M = {summary['final_master_position_m']:.4g} m, "
        f"x_S = {summary['final_slave_position_m']:.4g} m",
        f"  estimate   RMSE {summary['estimate_rmse_N']:.4g} N, max {summary['estimate_max_abs_N']:.4g} N",
        f"  displayed  RMSE {summary['displayed_rmse_N']:.4g} N, max {summary['displayed_max_abs_N']:.4g} N",
    ])


def _write_outputs(args: argparse.Namespace, scenario: Scenario, out: Path, trace: Trace,
                   summary: dict[str, Any], wall_s: float, more: str = "") -> str | None:
    """Write summary.json and report.png of a run, and say what was written (unless --quiet).

    Returns None, or why a file could not be written (a directory in its place, a full disk).
    """
    try:
        write_summary(summary, out / "summary.json")
        if not args.no_report:
            write_report(trace, summary, scenario.controller.period_s, out / "report.png")
    except OSError as error:
        return f"{error.filename or out}: cannot write: {error.strerror or error}"
    if not args.quiet:
        print(_describe(summary, wall_s))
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
    if args.mode == "realtime":
        return _command_run_realtime(args, scenario, out)
    progress = Progress(f"{scenario.name} (offline)", enabled=not args.quiet)
    start = time.perf_counter()
    try:
        recorder = McapSink(out / "recording.mcap", scenario, mode="offline", pair="offline")
    except OSError as error:
        return bad_input(PROG, f"--out {out}: cannot create recording.mcap: {error.strerror}")
    try:
        from scenarios.offline import run_offline  # a real-time run does not need the simulator

        run = run_offline(scenario, sinks=[recorder], pair="offline", progress=progress)
    except BaseException as error:
        # Whatever ended the run early, what reached the file stays readable; a full disk may refuse the
        # footer too, and then the complete chunks are what is left.
        progress.finish()
        with contextlib.suppress(OSError):
            recorder.close()
        if not isinstance(error, OSError):
            raise
        print(f"{PROG}: error: {out / 'recording.mcap'}: cannot write: {error.strerror or error}; the "
              "messages written before it are readable with 'teleop-scenario report'", file=sys.stderr)
        return EXIT_UNSTABLE
    try:
        recorder.close()
    except OSError as error:
        print(f"{PROG}: error: {out / 'recording.mcap'}: cannot finish the file: {error.strerror or error}; "
              "'teleop-scenario salvage' recovers its complete chunks", file=sys.stderr)
        return EXIT_UNSTABLE
    wall_s = time.perf_counter() - start
    progress.finish()
    summary = summarize(run.trace, scenario, "offline")
    summary["interrupted"] = run.interrupted
    problem = _write_outputs(args, scenario, out, run.trace, summary, wall_s)
    if problem:
        return bad_input(PROG, problem)
    if run.interrupted:
        print("teleop-scenario: interrupted; the results so far were written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_STABLE if summary["stable"] else EXIT_UNSTABLE


def _command_run_realtime(args: argparse.Namespace, scenario: Scenario, out: Path) -> int:
    """``run --mode realtime``: the processes, then the summary and report from the recording."""
    progress = Progress(f"{scenario.name} (realtime)", enabled=not args.quiet)
    start = time.perf_counter()
    run = run_realtime(Path(args.file), args.set, scenario, out, progress)
    wall_s = time.perf_counter() - start
    progress.finish()
    if run.failure:
        print(f"teleop-scenario: run failed: {run.failure}", file=sys.stderr)
    try:
        recording, summary = realtime_run_summary(run)
    except RecordingError as error:
        print(f"teleop-scenario: no usable recording: {error}", file=sys.stderr)
        return EXIT_UNSTABLE
    if recording.truncated:
        print(f"teleop-scenario: the recording was cut off ({recording.problem}); "
              "the summary covers its complete chunks", file=sys.stderr)
    problem = _write_outputs(args, scenario, out, recording.trace, summary, wall_s,
                             f"; process logs in {out / 'logs'}")
    if problem:
        return bad_input(PROG, problem)
    if run.interrupted:
        print("teleop-scenario: interrupted; the recording and the results so far were written",
              file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_STABLE if summary["stable"] and not run.failure else EXIT_UNSTABLE


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``teleop-scenario``.

    Returns
    -------
    argparse.ArgumentParser
        The parser, with one sub-command per verb.
    """
    parser = argparse.ArgumentParser(
        prog="teleop-scenario",
        description="Run sensorless-teleop scenarios and report on them.",
        epilog="Exit codes: 0 stable, 1 unstable or a station failed, 2 bad input, 130 interrupted.",
    )
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="COMMAND")
    run = verbs.add_parser(
        "run",
        help="run one scenario file",
        description="Run one scenario and write DIR/summary.json and DIR/report.png.",
    )
    run.add_argument("file", metavar="FILE", help="the scenario (TOML), e.g. scenarios/paper_example.toml")
    run.add_argument("--mode", choices=("offline", "realtime"), default="realtime",
                     help="realtime (default): the stations, the link emulator and the recorder as "
                          "processes on loopback; offline: both stations in one process, virtual time, "
                          "deterministic")
    run.add_argument("--out", metavar="DIR", help="output directory (default: runs/<scenario name>)")
    run.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                     help="override a key of the file, e.g. --set controller.K2=5 (repeatable; the value is "
                          "a TOML value, or a bare word taken as a string)")
    run.add_argument("--quiet", action="store_true", help="print nothing but errors")
    run.add_argument("--no-report", action="store_true", help="skip report.png (faster for scripted runs)")
    run.set_defaults(handler=command_run)
    add_certify_parser(verbs)
    add_recording_parsers(verbs)
    add_sweep_parser(verbs)
    add_faults_parser(verbs)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``teleop-scenario``.

    Parameters
    ----------
    argv : sequence of str, optional
        The arguments (default: ``sys.argv[1:]``).

    Returns
    -------
    int
        The exit code.
    """
    args = build_parser().parse_args(argv)
    try:
        with interrupt_once(PROG):
            return args.handler(args)
    except KeyboardInterrupt:
        # A command that has something to keep catches Ctrl-C itself and says what it kept.
        print(f"{PROG}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # The reader of our output went away (``| head``); the files are written by then. Exit as a
        # process killed by SIGPIPE would, without a traceback, and keep Python from failing at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == "__main__":
    sys.exit(main())
