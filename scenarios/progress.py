"""Progress display for long runs: silent for short ones, one updating line on a terminal."""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING, TextIO

if TYPE_CHECKING:
    from common.config import Scenario

#: Wall time after which a run starts to show progress: short runs stay quiet.
SHOW_AFTER_S = 2.0
#: Least wall time between two updates.
UPDATE_EVERY_S = 0.5


class Progress:
    """Prints ``label: 42% done, 1.3 s elapsed, about 1.8 s left`` while a long run goes on.

    Parameters
    ----------
    label : str
        What is running.
    enabled : bool
        False for ``--quiet``.
    stream : TextIO
        Where to print (standard error by default, so that standard output stays clean for scripts).
    """

    def __init__(self, label: str, enabled: bool = True, stream: TextIO | None = None) -> None:
        self._label = label
        self._enabled = enabled
        self._stream = stream or sys.stderr
        self._start = time.monotonic()
        self._last = 0.0
        self._shown = False

    def __call__(self, fraction: float) -> None:
        """Report that ``fraction`` (0 to 1) of the work is done.

        Parameters
        ----------
        fraction : float
            Share of the work done.
        """
        now = time.monotonic()
        elapsed = now - self._start
        if not self._enabled or elapsed < SHOW_AFTER_S or now - self._last < UPDATE_EVERY_S:
            return
        self._last = now
        left = elapsed * (1.0 - fraction) / fraction if fraction > 0 else float("nan")
        line = f"{self._label}: {fraction:4.0%} done, {elapsed:.1f} s elapsed, about {left:.1f} s left"
        if self._stream.isatty():
            self._stream.write("\r" + line)
        else:
            self._stream.write(line + "\n")
        self._stream.flush()
        self._shown = True

    def finish(self) -> None:
        """End the progress line, if one was shown."""
        if self._shown and self._stream.isatty():
            self._stream.write("\n")
            self._stream.flush()


def note_compiling(enabled: bool, scenarios: Sequence[Scenario], stream: TextIO | None = None) -> None:
    """Say that the batch engine's loops are about to be compiled, when they are (their first use).

    Parameters
    ----------
    enabled : bool
        False for ``--quiet``.
    scenarios : sequence of Scenario
        What the command runs offline: only a scenario the batch engine runs compiles its loops.
    stream : TextIO
        Where to print (standard error by default).
    """
    if not enabled:
        return
    # numba: only the commands that run offline import it, and they do anyway.
    from scenarios.batch.compiled import cached
    from scenarios.batch.engine import unsupported

    if cached() is False and any(unsupported(scenario) is None for scenario in scenarios):
        # A line of work begun, as the commands' progress lines are: it ends with " ...".
        print("compiling the batch engine's loops with numba, once for this installation (about half a "
              "minute; later runs load them from its cache) ...", file=stream or sys.stderr, flush=True)
