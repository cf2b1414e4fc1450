"""``teleop-scenario``: run scenarios and turn them into summaries and reports.

Exit codes: 0, ran and stable; 1, ran but unstable (or a station failed); 2, bad command line or bad
scenario (the message names the file, the key and the reason); 130, interrupted with Ctrl-C (what ran
until then is still written).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from runtime.entry import exit_status
from runtime.exit_codes import EXIT_BROKEN_PIPE, EXIT_INTERRUPTED
from runtime.signals import interrupt_once
from scenarios.prog import PROG

#: Each command's module and the function there that adds its parser, in the order of ``--help``. A
#: command imports only its own module: the others' (the stability analysis with scipy's linear algebra,
#: the fault suite, the comparison) cost a run or a sweep a few tenths of a second for nothing.
COMMANDS = {
    "run": ("scenarios.run_command", "add_run_parser"),
    "certify": ("scenarios.stability.certify", "add_certify_parser"),
    "report": ("scenarios.recording.commands", "add_recording_parsers"),
    "salvage": ("scenarios.recording.commands", "add_recording_parsers"),
    "sweep": ("scenarios.sweeps", "add_sweep_parser"),
    "compare": ("scenarios.comparison", "add_compare_parser"),
    "faults": ("scenarios.faults.command", "add_faults_parser"),
    "layout": ("scenarios.recording.layout", "add_layout_parser"),
    "identify": ("scenarios.identification", "add_identify_parser"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The command-line parser of ``teleop-scenario``.

    Parameters
    ----------
    command : str, optional
        The command that will be parsed: only its parser is added (with those its module adds beside
        it). Default, or a name that is not a command: every command's, for ``--help`` and the message
        that names them.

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
    adders = [COMMANDS[command]] if command in COMMANDS else COMMANDS.values()
    for module, adder in dict.fromkeys(adders):
        getattr(importlib.import_module(module), adder)(verbs)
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
    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(argv[0] if argv else None).parse_args(argv)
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
