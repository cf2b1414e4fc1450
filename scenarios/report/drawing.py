"""A run's report drawn by a process of its own, started with the run.

Drawing report.png costs about a second of matplotlib on these machines, half of it importing matplotlib
and loading its fonts, which do not depend on the run. :class:`ReportDrawer` starts a Python process that
does that while the run goes on, on another core (``teleop-scenario`` starts it before its own imports,
:mod:`scenarios.report.prestart`), and then draws the run's report when it is handed the
trace: by :meth:`ReportDrawer.start` as soon as an offline run is simulated, so that it is drawn while the
run's recording is written, or by :meth:`ReportDrawer.draw`, which waits for it. Should that process fail
for any reason but the file itself (it could not start, or died), the report is drawn in the calling
process instead, so that a run never loses its report to the helper.

Run as ``python -m scenarios.report.drawing`` (or through :func:`main`), it is that process: it
prepares, reads the pickled ``(trace, summary, period_s, path)`` from its standard input, draws (in one
step: :func:`scenarios.whole_file.write_whole`), and exits 0; or exits :data:`EXIT_FILE` with
``errno<TAB>strerror`` on standard error when the PNG cannot be written; an empty input (nothing to draw)
ends it at once.
"""

from __future__ import annotations

import contextlib
import io
import pickle
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO, Any, NamedTuple

from runtime.entry import exit_status
from scenarios.report import prestart
from scenarios.report.plot import write_report
from scenarios.report.trace import Trace
from scenarios.whole_file import partial_path

#: The drawing process's exit code when the PNG cannot be written (the file's own error, reported as such).
EXIT_FILE = 3
#: How long draw() waits for the report once it is handed over (a report takes about a second).
DRAW_TIMEOUT_S = 120.0


class _HandedOver(NamedTuple):
    """A report handed to the drawing process: what it is of, where it goes, and the thread writing it."""

    trace: Trace
    summary: dict[str, Any]
    path: Path
    writer: threading.Thread


class ReportDrawer:
    """A process that prepares matplotlib now and draws one run's report later (see the module docstring)."""

    def __init__(self) -> None:
        # The one teleop-scenario started before its imports, else a new one; None: drawn here.
        self._process = prestart.take() or prestart.spawn()
        #: What start() handed over.
        self._started: _HandedOver | None = None

    def start(self, trace: Trace, summary: dict[str, Any], period_s: float, path: Path) -> None:
        """Hand the report over to be drawn while the caller goes on; :meth:`draw` of the same ends it.

        Parameters
        ----------
        trace : Trace
            The run's signals.
        summary : dict
            Its summary.
        period_s : float
            The switching period T, for the zoom.
        path : Path
            The PNG to write.
        """
        process = self._process
        if process is None or self._started is not None:
            return
        data = pickle.dumps((trace, summary, period_s, path))
        # On a thread: the pipe takes 64 kB until the process, still importing matplotlib, reads. The
        # input is the thread's from now on (communicate() must not flush or close it meanwhile).
        stdin, process.stdin = process.stdin, None
        writer = threading.Thread(target=_hand_over, args=(stdin, data), name="report-hand-over", daemon=True)
        writer.start()
        self._started = _HandedOver(trace, summary, path, writer)

    def draw(self, trace: Trace, summary: dict[str, Any], period_s: float, path: Path) -> None:
        """Draw the report, as :func:`scenarios.report.plot.write_report` does.

        The report :meth:`start` began with these very objects is waited for, at most
        :data:`DRAW_TIMEOUT_S` in all; one begun with others (a run cut short after it started) is
        abandoned, and this one drawn.

        Parameters
        ----------
        trace, summary, period_s, path
            As for :meth:`start`.

        Raises
        ------
        OSError
            When the PNG cannot be written.
        """
        started = self._started
        if started is not None and not (started.trace is trace and started.summary is summary
                                        and started.path == path):
            self.close()
        self.start(trace, summary, period_s, path)
        process, started = self._process, self._started
        if process is not None and started is not None:
            deadline = time.monotonic() + DRAW_TIMEOUT_S
            err = b""
            try:
                started.writer.join(DRAW_TIMEOUT_S)
                _, err = process.communicate(timeout=max(0.0, deadline - time.monotonic()))
            except (OSError, subprocess.TimeoutExpired):
                pass  # it died before it read the trace, or hangs: drawn here
            finally:
                if process.poll() is None:  # it hangs, or Ctrl-C came while it drew
                    self.close()
                self._process = self._started = None
            # Only an exit after the drawing is 0 (an interrupted process exits 1, with its traceback).
            if process.returncode == 0:
                return
            if process.returncode == EXIT_FILE:
                number, _, reason = err.decode(errors="replace").partition("\t")
                raise OSError(int(number) if number.isdigit() else 0, reason.strip(), str(path))
            with contextlib.suppress(OSError):  # what a process that died while it drew left
                partial_path(path).unlink()
        write_report(trace, summary, period_s, path)

    def close(self) -> None:
        """End the process at once if it drew no report (a run that failed, or bad input).

        A report it had begun is abandoned with it: its file is removed, whole or not, so that a failed
        run leaves no report, nor an earlier run's under its name.
        """
        process, self._process = self._process, None
        started, self._started = self._started, None
        if process is None:
            return
        process.kill()
        if started is not None:
            started.writer.join()  # the pipe to the killed process breaks, which ends the hand-over
        process.communicate()
        if started is not None:
            for stale in (started.path, partial_path(started.path)):
                with contextlib.suppress(OSError):
                    stale.unlink()

    def __enter__(self) -> ReportDrawer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _hand_over(stdin: IO[bytes] | None, data: bytes) -> None:
    """Write the pickled report to the drawing process's input and close it (a dead one: drawn here)."""
    if stdin is None:
        return
    with contextlib.suppress(OSError):
        stdin.write(data)
    with contextlib.suppress(OSError):
        stdin.close()


def report_drawer(enabled: bool) -> contextlib.AbstractContextManager[ReportDrawer | None]:
    """A started :class:`ReportDrawer` for a ``with`` block, or None when no report is drawn.

    Parameters
    ----------
    enabled : bool
        False for ``--no-report``: no process is started.

    Returns
    -------
    context manager
        Of the drawer, or of None.
    """
    if not enabled:
        unused = prestart.take()  # started for a command that turned out to draw nothing
        if unused is not None:
            unused.kill()
            unused.communicate()
        return contextlib.nullcontext()
    return ReportDrawer()


def _prepare() -> None:
    """Import matplotlib and draw a small figure to a buffer, which loads its fonts and its PNG writer."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(2, 2))
    axes = figure.subplots()
    axes.plot([0.0, 1.0], [0.0, 1.0], label="x")
    axes.set_title("x")
    axes.legend()
    figure.savefig(io.BytesIO(), format="png", dpi=30)


def main() -> int:
    """Be the drawing process (see the module docstring).

    Returns
    -------
    int
        0 when drawn (or given nothing to draw), :data:`EXIT_FILE` when the PNG cannot be written.
    """
    _prepare()
    data = sys.stdin.buffer.read()
    if not data:
        return 0
    trace, summary, period_s, path = pickle.loads(data)  # from the run that started this process
    try:
        write_report(trace, summary, period_s, path)
    except OSError as error:
        sys.stderr.write(f"{error.errno or 0}\t{error.strerror or error}")
        return EXIT_FILE
    return 0


if __name__ == "__main__":
    sys.exit(exit_status(main()))
