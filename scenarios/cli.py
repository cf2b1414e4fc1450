"""``teleop-scenario``: run scenarios and turn them into summaries and reports.

Exit codes: 0, ran and stable; 1, ran but unstable (or a station failed); 2, bad command line or bad
scenario (the message names the file, the key and the reason); 130, interrupted with Ctrl-C (what ran
until then is still written).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.scenario_file import ConfigError, load_scenario
from scenarios.offline import run_offline
from scenarios.progress import Progress
from scenarios.report_plot import write_report
from scenarios.summary import summarize, write_summary

EXIT_STABLE, EXIT_UNSTABLE, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


def _error(message: str) -> int:
    print(f"teleop-scenario: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _describe(summary: dict[str, Any], wall_s: float) -> str:
    verdict = "stable" if summary["stable"] else f"UNSTABLE, diverged at t = {summary['diverged_at_s']} s"
    if not summary["completed"]:
        verdict += " (run not completed)"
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
        return _error(str(error))
    if args.mode == "realtime":
        return _error("--mode realtime is not available yet in this version (the station processes are "
                      "still to come); use --mode offline")
    out = Path(args.out) if args.out else Path("runs") / scenario.name
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return _error(f"--out {out}: cannot create the directory: {error.strerror}")
    progress = Progress(f"{scenario.name} (offline)", enabled=not args.quiet)
    start = time.perf_counter()
    run = run_offline(scenario, progress=progress)
    wall_s = time.perf_counter() - start
    progress.finish()
    summary = summarize(run.trace, scenario, "offline")
    summary["interrupted"] = run.interrupted
    write_summary(summary, out / "summary.json")
    if not args.no_report:
        write_report(run.trace, summary, scenario.controller.period_s, out / "report.png")
    if not args.quiet:
        print(_describe(summary, wall_s))
        written = [out / "summary.json"] + ([] if args.no_report else [out / "report.png"])
        print(f"  wrote {', '.join(map(str, written))}")
    if run.interrupted:
        print("teleop-scenario: interrupted; the results so far were written", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_STABLE if summary["stable"] else EXIT_UNSTABLE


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
    run.add_argument("--mode", choices=("offline", "realtime"), default="offline",
                     help="offline: both stations in one process, virtual time, deterministic (default)")
    run.add_argument("--out", metavar="DIR", help="output directory (default: runs/<scenario name>)")
    run.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                     help="override a key of the file, e.g. --set controller.K2=5 (repeatable; the value is "
                          "a TOML value, or a bare word taken as a string)")
    run.add_argument("--quiet", action="store_true", help="print nothing but errors")
    run.add_argument("--no-report", action="store_true", help="skip report.png (faster for scripted runs)")
    run.set_defaults(handler=command_run)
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
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
