"""Stopping a process cleanly on SIGINT or SIGTERM, and seeing where a stuck one is (SIGUSR2)."""

from __future__ import annotations

import contextlib
import faulthandler
import io
import os
import signal
import sys
import threading
from collections.abc import Iterator
from types import FrameType


def stop_on_signals() -> threading.Event:
    """An event that SIGINT and SIGTERM set, for a process whose main thread waits on it.

    Returns
    -------
    threading.Event
        Set by the first SIGINT or SIGTERM; the process then finishes what it holds (a session, a file).
    """
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return stop


def dump_threads_on_sigusr2() -> None:
    """Have SIGUSR2 print every thread's Python stack to standard error; the process goes on.

    For a process that seems stuck (``kill -USR2 PID``): the stacks say where it waits. The dump is
    written by the C signal handler, so it comes even when the main thread is blocked in a call. A
    standard error without a file descriptor (closed, or a caller capturing it in memory) gets no dump.
    """
    # faulthandler raises RuntimeError for a closed standard error (None), the others for one in memory.
    with contextlib.suppress(io.UnsupportedOperation, ValueError, AttributeError, RuntimeError):
        faulthandler.register(signal.SIGUSR2, all_threads=True)


@contextlib.contextmanager
def interrupt_once(prog: str) -> Iterator[None]:
    """Within the block, the first SIGINT raises KeyboardInterrupt and later ones do not.

    A command that catches the first Ctrl-C then stops its processes, closes its recording and writes what
    it has. A second Ctrl-C, which impatient users press, would otherwise raise again in the middle of that
    (in a ``wait`` for a child, while a file is written) and leave orphans and unfinished files. Later ones
    only say that the command is still stopping; SIGQUIT (Ctrl-backslash) or SIGTERM still end it at once.
    The previous handler is restored at the end of the block unless a SIGINT came: the command is then
    on its way out, and one more Ctrl-C would only turn its exit status 130 into a death by SIGINT.
    Outside the main thread, where Python delivers no signals, and in a process started with SIGINT
    ignored, it does nothing.

    Parameters
    ----------
    prog : str
        The command's name, for the message.
    """
    if threading.current_thread() is not threading.main_thread() or \
            signal.getsignal(signal.SIGINT) is signal.SIG_IGN:  # started with Ctrl-C ignored (nohup, cmd &)
        yield
        return
    message = f"{prog}: still stopping and saving what was done (Ctrl-\\ abandons it)\n".encode()

    def later(signum: int, frame: FrameType | None) -> None:
        # os.write, not print: the signal may land while the main thread is inside a print to stderr,
        # and a reentrant print raises RuntimeError there.
        os.write(sys.stderr.fileno(), message)

    def first(signum: int, frame: FrameType | None) -> None:
        signal.signal(signal.SIGINT, later)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, first)
    try:
        yield
    finally:
        if signal.getsignal(signal.SIGINT) is first:
            signal.signal(signal.SIGINT, previous)
