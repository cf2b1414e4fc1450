"""``teleop-scenario``: run scenarios and turn them into summaries and reports.

Exit codes: 0, ran and stable; 1, ran but unstable (or a station failed); 2, bad command line or bad
scenario (the message names the file, the key and the reason); 130, interrupted with Ctrl-C (what ran
until then is still written).
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from runtime.entry import exit_status
from runtime.exit_codes import EXIT_BROKEN_PIPE, EXIT_INTERRUPTED
from runtime.signals import interrupt_once
from scenarios.comparison import add_compare_parser
from scenarios.faults.command import add_faults_parser
from scenarios.identification import add_identify_parser
from scenarios.prog import PROG
from scenarios.recording.commands import add_recording_parsers
from scenarios.recording.layout import add_layout_parser
from scenarios.run_command import add_run_parser
from scenarios.stability.certify import add_certify_parser
from scenarios.sweeps import add_sweep_parser


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser of ``teleop-scenario``.

    Returns
    -------
    argparse.ArgumentParser
        The parser, with one sub-command per verb.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Run sensorless-teleop scenarios and report on them.",
        epilog="Exit codes: 0 stable, 1 unstable or a station failed, 2 bad input, 130 interrupted.",
    )
    verbs = parser.add_subparsers(dest="verb", required=True, metavar="COMMAND")
    add_run_parser(verbs)
    add_certify_parser(verbs)
    add_recording_parsers(verbs)
    add_sweep_parser(verbs)
    add_compare_parser(verbs)
    add_faults_parser(verbs)
    add_layout_parser(verbs)
    add_identify_parser(verbs)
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
    sys.exit(exit_status(main()))
