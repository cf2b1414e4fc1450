"""``teleop-monitor``: a live terminal view of a pair's two stations.

``teleop-monitor --pair ID -e ENDPOINT [--refresh-s S] [--once] [zenoh flags]`` shows, a few times a
second, each station's presence (its liveliness token), state, loop lateness, deadline misses, input
latency, the loop delay (the master's: its state's publish to its use of the feedback echoing it), clock
offset and rejected inputs, from the Status messages the stations publish at 10 Hz; at
the start it asks each station for its newest Status (their status queryables), so that nothing waits
for the next publication. It must reach both stations: connect to the router, or to each station's
endpoint. ``--once`` prints one view as soon as both stations have answered (or ``--timeout`` has passed)
and exits 0 when both are up, 1 otherwise: a status command for scripts. Ctrl-C ends it (exit 0).
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass

from common.messages import STATIONS, Status, key
from common.wire import WireDecoder
from runtime.bad_input import bad_input, help_from_docstring
from runtime.exit_codes import EXIT_FAILED, EXIT_OK
from runtime.pair import PAIR_HELP, pair_id
from runtime.presence import watch_presence
from runtime.signals import stop_on_signals
from runtime.transport import (
    ZenohConfigError,
    add_zenoh_arguments,
    number_in,
    open_session,
    zenoh_config,
    zenoh_options,
)

PROG = "teleop-monitor"
#: How often the view is redrawn by default, and the range allowed.
DEFAULT_REFRESH_S, MIN_REFRESH_S, MAX_REFRESH_S = 0.25, 0.05, 10.0
DEFAULT_TIMEOUT_S, MAX_TIMEOUT_S = 2.0, 60.0
#: A Status older than this is shown as stale (the stations publish at 10 Hz).
STALE_STATUS_S = 1.0
#: Clear the terminal and go home, before each view on a terminal.
_CLEAR = "\x1b[H\x1b[2J"


@dataclass
class StationView:
    """What the monitor knows of one station."""

    #: Its liveliness token: True present, False withdrawn, None never seen.
    alive: bool | None = None
    status: Status | None = None
    #: When the newest Status arrived (time.monotonic_ns).
    received_ns: int = 0


def _number(value: float, digits: int) -> str:
    return f"{value:.{digits}f}" if math.isfinite(value) else "-"


def _row(name: str, view: StationView, now_ns: int) -> list[str]:
    presence = {True: "up", False: "gone", None: "?"}[view.alive]
    status = view.status
    if status is None:
        return [name, presence, "-", "-", "-", "-", "-", "-", "-", "no status yet"]
    age_s = (now_ns - view.received_ns) / 1e9
    state = status.state if age_s < STALE_STATUS_S else f"{status.state} ({age_s:.0f} s ago)"
    lateness = "/".join(_number(v, 0) for v in (status.lateness_p50_us, status.lateness_p99_us,
                                                  status.lateness_max_us))
    latency = "/".join(_number(v, 2) for v in (status.latency_p50_ms, status.latency_p99_ms))
    loop = "/".join(_number(v, 2) for v in (status.loop_delay_p50_ms, status.loop_delay_p99_ms))
    offset = "-" if status.round_trip_ns == 0 else \
        f"{status.clock_offset_ns / 1e6:+.3f} ±{status.round_trip_ns / 2e6:.3f}"
    rejected = ", ".join(f"{count} {reason}" for reason, count in status.rejected.items() if count) or "none"
    return [name, presence, state, str(status.ticks), str(status.deadline_misses), lateness, latency, loop,
            offset, rejected]


HEADINGS = ["station", "up", "state", "ticks", "misses", "lateness p50/p99/max us", "latency p50/p99 ms",
            "loop delay p50/p99 ms", "clock offset ms", "rejected inputs"]


def render(pair: str, views: dict[str, StationView], now_ns: int) -> str:
    """One view of the pair, as text.

    Parameters
    ----------
    pair : str
        The pair.
    views : dict
        What is known of each station, by role.
    now_ns : int
        ``time.monotonic_ns()`` now, for the age of each Status.

    Returns
    -------
    str
        A table, one row per station, and each station's last state change below it.
    """
    rows = [HEADINGS] + [_row(name, views[name], now_ns) for name in STATIONS]
    widths = [max(len(row[i]) for row in rows) for i in range(len(HEADINGS) - 1)]
    lines = [f"{PROG}: pair {pair}, {time.strftime('%Y-%m-%d %H:%M:%S')}"]
    lines += ["  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=False)) + "  " + row[-1]
              for row in rows]
    for name in STATIONS:
        status = views[name].status
        if status is not None and status.transitions:
            lines.append(f"{name}: last change {status.transitions[-1].split(' ', 1)[-1]}")
    return "\n".join(lines) + "\n"


class Monitor:
    """Collects the stations' presence and Status from zenoh's threads, for :func:`render`.

    Parameters
    ----------
    pair : str
        The pair.
    """

    def __init__(self, pair: str) -> None:
        self.pair = pair
        self.views = {name: StationView() for name in STATIONS}
        self._lock = threading.Lock()
        self._decoder = WireDecoder(Status, require_finite=False)

    def on_presence(self, station: str, alive: bool) -> None:
        """A station's liveliness token appeared or disappeared."""
        if station in self.views:
            with self._lock:
                self.views[station].alive = alive

    def on_status(self, payload: bytes) -> None:
        """A Status arrived (published, or the answer to a query); the newest of each station is kept."""
        status = self._decoder.decode(payload)
        if isinstance(status, str) or status.station not in self.views:
            return
        with self._lock:
            view = self.views[status.station]
            if view.status is None or (status.epoch, status.seq) != (view.status.epoch, view.status.seq):
                view.status, view.received_ns = status, time.monotonic_ns()

    def snapshot(self) -> str:
        """The current view."""
        with self._lock:
            return render(self.pair, self.views, time.monotonic_ns())

    def complete(self) -> bool:
        """Whether both stations are up and have reported."""
        with self._lock:
            return all(v.alive and v.status is not None for v in self.views.values())


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-monitor``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 (with ``--once``: only when both stations are up), 1 with ``--once`` when one is not, 2 for bad
        input or a session that cannot be opened.
    """
    description, epilog = help_from_docstring(__doc__)
    parser = argparse.ArgumentParser(prog=PROG, description=description, epilog=epilog)
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    parser.add_argument("--refresh-s", type=number_in(MIN_REFRESH_S, MAX_REFRESH_S, "s"),
                        default=DEFAULT_REFRESH_S, metavar="S",
                        help=f"redraw every S seconds, {MIN_REFRESH_S:g} to {MAX_REFRESH_S:g} "
                             f"(default {DEFAULT_REFRESH_S:g})")
    parser.add_argument("--once", action="store_true",
                        help="print one view once both stations have answered, then exit (0: both up)")
    parser.add_argument("--timeout", type=number_in(0.0, MAX_TIMEOUT_S, "s"), default=DEFAULT_TIMEOUT_S,
                        metavar="S", help=f"with --once, wait at most S seconds, 0 to {MAX_TIMEOUT_S:g} "
                                          f"(default {DEFAULT_TIMEOUT_S:g})")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    options = zenoh_options(args)
    try:
        session = open_session(zenoh_config(options), options.config_file)
    except (ZenohConfigError, ConnectionError) as error:
        return bad_input(PROG, str(error))
    stop = stop_on_signals()
    monitor = Monitor(args.pair)
    terminal = sys.stdout.isatty()
    with session:
        watch_presence(session, args.pair, monitor.on_presence)
        status_key = key(args.pair, "*/status")
        session.declare_subscriber(status_key, lambda sample: monitor.on_status(sample.payload.to_bytes()))
        for reply in session.get(status_key, timeout=min(args.timeout, 1.0) or 0.1):
            if reply.ok is not None:
                monitor.on_status(reply.ok.payload.to_bytes())
        if args.once:
            deadline = time.monotonic() + args.timeout
            while not monitor.complete() and time.monotonic() < deadline and not stop.is_set():
                stop.wait(0.02)
            print(monitor.snapshot(), end="", flush=True)
            return EXIT_OK if monitor.complete() else EXIT_FAILED
        while not stop.is_set():
            print((_CLEAR if terminal else "") + monitor.snapshot(), end="" if terminal else "\n", flush=True)
            stop.wait(args.refresh_s)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
