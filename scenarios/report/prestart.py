"""The process that draws report.png, started at the command's first instant.

:class:`scenarios.report.drawing.ReportDrawer` draws a run's report in a process of its own, which spends
most of a second importing matplotlib and loading its fonts before it can draw. Started when the command
has parsed its arguments, it begins a third of a second late: the time ``teleop-scenario`` takes to import
its own modules (numpy, scipy, numba's wrappers). ``teleop-scenario`` therefore calls :func:`prestart`
with its raw arguments before it imports anything heavy: for a command that will draw a report it starts
the process at once, and the drawer takes that one (:func:`take`) instead of starting its own.

The arguments are only looked at, not parsed: a command the look gets wrong costs no correctness. A
process started for nothing reads an empty input when this one exits, and ends; a command it missed
starts its own, as without this module. This module imports nothing heavy.
"""

from __future__ import annotations

import subprocess
from collections.abc import Sequence

from runtime.entry import module_command

#: The module the process runs.
DRAWING_MODULE = "scenarios.report.drawing"

_started: subprocess.Popen[bytes] | None = None


def spawn() -> subprocess.Popen[bytes] | None:
    """Start a drawing process (:func:`scenarios.report.drawing.main`).

    Returns
    -------
    subprocess.Popen or None
        The process, its input and standard error piped; None when it cannot be started.
    """
    try:
        return subprocess.Popen(module_command(DRAWING_MODULE), stdin=subprocess.PIPE,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    except OSError:
        return None


def draws_a_report(argv: Sequence[str]) -> bool:
    """Whether ``teleop-scenario argv`` looks like a command that draws report.png soon.

    ``report`` and ``run --mode offline`` do, unless ``--no-report`` (or ``--help``) is given. A real-time
    run draws its report only at its end, and is left to start its own process then.

    Parameters
    ----------
    argv : sequence of str
        The command's arguments, without the program's name.

    Returns
    -------
    bool
        True when it looks so.
    """
    if not argv or {"--no-report", "-h", "--help"} & set(argv):
        return False
    if argv[0] == "report":
        return True
    offline = any(a == "--mode=offline" or (a == "--mode" and b == "offline")
                  for a, b in zip(argv, [*argv[1:], ""], strict=True))
    return argv[0] == "run" and offline


def prestart(argv: Sequence[str]) -> None:
    """Start the drawing process now if ``argv`` looks like a command that will draw a report.

    Parameters
    ----------
    argv : sequence of str
        The command's arguments, without the program's name.
    """
    global _started
    if _started is None and draws_a_report(argv):
        _started = spawn()


def take() -> subprocess.Popen[bytes] | None:
    """The process :func:`prestart` started, handed over once (None when there is none).

    Returns
    -------
    subprocess.Popen or None
        The process, which the caller now owns.
    """
    global _started
    process, _started = _started, None
    return process
