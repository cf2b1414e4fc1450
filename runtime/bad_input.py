"""How every command refuses bad input: one line on standard error naming what was wrong, exit code 2."""

from __future__ import annotations

import sys

from runtime.exit_codes import EXIT_BAD_INPUT


def help_from_docstring(docstring: str) -> tuple[str, str]:
    """A command's --help description and epilog: its module docstring's first paragraph and the rest.

    The docstrings are reStructuredText; --help is read as plain text, so the literal markup goes.

    Parameters
    ----------
    docstring : str
        The module's ``__doc__``.

    Returns
    -------
    (str, str)
        The description and the epilog.
    """
    first, _, rest = docstring.replace("``", "").partition("\n\n")
    return first, rest.strip()


def bad_input(prog: str, message: str) -> int:
    """Print ``prog: error: message`` on standard error.

    Parameters
    ----------
    prog : str
        The command, e.g. ``teleop-scenario``.
    message : str
        What was wrong: the file, the key or option, and the reason.

    Returns
    -------
    int
        :data:`EXIT_BAD_INPUT`, for the command to return.
    """
    print(f"{prog}: error: {message}", file=sys.stderr)
    return EXIT_BAD_INPUT
