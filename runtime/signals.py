"""Stopping a process cleanly on SIGINT or SIGTERM."""

from __future__ import annotations

import signal
import threading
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
