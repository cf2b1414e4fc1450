"""The console commands' entry points: each imports its command first, where a Ctrl-C can be answered.

A console script imports the module of its entry point before it calls it, and ``teleop-scenario`` and
the stations import numpy, scipy, zenoh and the rest for about half a second. A Ctrl-C in that time, or
before a command has set up its own handling, printed a KeyboardInterrupt traceback. Here the command's
module is imported inside the entry point with Ctrl-C held back until the import is done (raised
inside a C extension's own import, a KeyboardInterrupt came out as numpy's ImportError and a traceback),
and an interrupt that reaches this level ends the command with one line and exit status 130, like every
command's own handling of Ctrl-C. This module imports nothing heavy itself (:mod:`runtime.exit_codes` is
constants only).

A command that starts another of this package's modules in a process of its own starts it with
:func:`module_command`.
"""

from __future__ import annotations

import gc
import importlib
import signal
import sys
from pathlib import Path
from types import FrameType, ModuleType

from runtime.exit_codes import EXIT_INTERRUPTED

#: The directory this package's top-level packages are imported from.
PACKAGE_ROOT = Path(__file__).resolve().parents[1]


def run_command(module: str, prog: str, prestart: str | None = None, quick_exit: bool = False) -> int:
    """Import a command's module and run its ``main``, turning a stray Ctrl-C into exit status 130.

    Parameters
    ----------
    module : str
        The module holding ``main() -> int``.
    prog : str
        The command's name, for the message.
    prestart : str, optional
        A light module whose ``prestart(argv)`` is called with the command's arguments before ``module``
        is imported (to start what the command will need while it imports).
    quick_exit : bool
        Exit through :func:`exit_status` (for a command that closes everything it opens).

    Returns
    -------
    int
        What ``main`` returned, or :data:`EXIT_INTERRUPTED`.
    """
    try:
        if prestart is not None:
            _import_holding_sigint(prestart).prestart(sys.argv[1:])
        status = _import_holding_sigint(module).main()
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        status = EXIT_INTERRUPTED
    return exit_status(status) if quick_exit else status


def exit_status(status: int) -> int:
    """The status a command exits with, once the garbage collector is frozen so that the exit is quick.

    At exit the interpreter walks every object the collector tracks, to free the cycles among them.
    After numba has loaded compiled code its typing and target registries are a few hundred thousand
    such objects, and the walk took 0.22 to 0.39 s on these machines, a fifth of an offline run's wall
    time (0.04 s frozen). Frozen, the modules and what they hold are not freed at all: the operating
    system frees the process. The ``atexit`` handlers still run and the standard streams are still
    flushed, but a finalizer of an object a module holds does not run, nor is a file left open
    flushed: only a command that closes what it opens (its recording, its summary, its sessions) may
    exit through this.

    Parameters
    ----------
    status : int
        What the command returned.

    Returns
    -------
    int
        The same status.
    """
    gc.freeze()
    return status


def module_command(module: str, *args: str) -> list[str]:
    """The command line that runs a module of this package in a new Python process, as ``python -m`` does.

    ``python -m`` puts the working directory first on the module path, so that a folder there named as
    one of this package's (a user's own ``scenarios/`` of scenario files) would be imported in its
    place. This command puts :data:`PACKAGE_ROOT` there instead, as a console script does with its own
    folder, and then runs the module as ``__main__``.

    Parameters
    ----------
    module : str
        The module, dotted (``slave_station.station``).
    *args : str
        Its arguments.

    Returns
    -------
    list of str
        The interpreter this one runs in, and its arguments.
    """
    # sys.path[0] is the working directory, unless Python runs with a safe path (-P), which leaves it out.
    start = (f"import runpy, sys; sys.path[:0 if sys.flags.safe_path else 1] = [{str(PACKAGE_ROOT)!r}]; "
             f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)")
    return [sys.executable, "-c", start, *args]


def _import_holding_sigint(module: str) -> ModuleType:
    """Import a module with SIGINT noted rather than raised; raise KeyboardInterrupt after, if one came."""
    came = []

    def note(signum: int, frame: FrameType | None) -> None:
        came.append(signum)

    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN:  # started with Ctrl-C ignored (nohup, cmd &): it stays so
        return importlib.import_module(module)
    signal.signal(signal.SIGINT, note)
    try:
        imported = importlib.import_module(module)
    finally:
        signal.signal(signal.SIGINT, previous)
    if came:
        raise KeyboardInterrupt
    return imported


def teleop_scenario() -> int:
    """``teleop-scenario`` (:mod:`scenarios.cli`), which may start its report's process first."""
    # Before the command's imports: a report's drawing process then prepares meanwhile, on another core.
    return run_command("scenarios.cli", "teleop-scenario", prestart="scenarios.report.prestart",
                       quick_exit=True)


def teleop_master() -> int:
    """``teleop-master`` (:mod:`master_station.station`)."""
    return run_command("master_station.station", "teleop-master")


def teleop_slave() -> int:
    """``teleop-slave`` (:mod:`slave_station.station`)."""
    return run_command("slave_station.station", "teleop-slave")


def teleop_router() -> int:
    """``teleop-router`` (:mod:`runtime.router`)."""
    return run_command("runtime.router", "teleop-router")


def teleop_estop() -> int:
    """``teleop-estop`` (:mod:`runtime.estop`)."""
    return run_command("runtime.estop", "teleop-estop")


def teleop_secure_profile() -> int:
    """``teleop-secure-profile`` (:mod:`runtime.secure_profile`)."""
    return run_command("runtime.secure_profile", "teleop-secure-profile")


def teleop_monitor() -> int:
    """``teleop-monitor`` (:mod:`runtime.monitor`)."""
    return run_command("runtime.monitor", "teleop-monitor")


def teleop_record() -> int:
    """``teleop-record`` (:mod:`scenarios.recording.recorder`)."""
    return run_command("scenarios.recording.recorder", "teleop-record")


def teleop_view() -> int:
    """``teleop-view`` (:mod:`scenarios.recording.live`)."""
    return run_command("scenarios.recording.live", "teleop-view")
