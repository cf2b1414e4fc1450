"""A document generated from the code: written by its module's command, or checked against it by a test."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

from runtime.exit_codes import EXIT_FAILED, EXIT_OK


def write_or_check(document: Path, render: Callable[[], str], prog: str, argv: list[str] | None) -> int:
    """Write a generated document, or with ``--check`` say whether it is what the code gives.

    Parameters
    ----------
    document : Path
        The file.
    render : callable
        Makes its text from the code.
    prog : str
        The command that writes it (``python -m ...``), for the help and the message.
    argv : list of str, optional
        The command line (``--check``, or nothing).

    Returns
    -------
    int
        0, or 1 when ``--check`` finds the file out of date.
    """
    parser = argparse.ArgumentParser(prog=prog, description=f"write {document.name} from the code")
    parser.add_argument("--check", action="store_true", help=f"exit 1 if {document.name} is out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = document.read_text(encoding="utf-8") if document.exists() else ""
        if current != text:
            print(f"{document} is out of date: run {prog}", file=sys.stderr)
            return EXIT_FAILED
        return EXIT_OK
    document.write_text(text, encoding="utf-8")
    return EXIT_OK
