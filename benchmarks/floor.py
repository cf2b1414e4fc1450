"""The floor the host sets for a deadline loop: the misses of bare loops that do nothing else.

Two bare deadline loops run at once, as the two stations do: the stations' own ticker
(:class:`runtime.ticker.DeadlineTicker`) under SCHED_FIFO, each tick a 50 µs busy wait, with no zenoh and
no other thread. What they miss is what the host's scheduling costs any loop (on a VM: the host taking
its CPUs away), against which a benchmark judges the stations' misses measured in the same run.
"""

from __future__ import annotations

import subprocess
import sys

BARE = """
import sys, time
from runtime.ticker import DeadlineTicker, enable_sched_fifo
fifo = enable_sched_fifo(50) is None
ticker, ticks = DeadlineTicker(1000.0), int(float(sys.argv[1]) * 1000)
for _ in range(ticks):
    ticker.wait()
    start = time.monotonic_ns()
    while time.monotonic_ns() - start < 50_000:
        pass
    ticker.done()
print(ticker.misses, ticks, fifo)
"""


def bare_loop_misses(seconds: float, loops: int = 2) -> list[tuple[int, int, bool]]:
    """Run ``loops`` bare deadline loops at once for ``seconds``.

    Parameters
    ----------
    seconds : float
        How long each loop runs (at 1 kHz).
    loops : int
        How many run at once.

    Returns
    -------
    list of (int, int, bool)
        Each loop's deadline misses, its ticks, and whether it ran under SCHED_FIFO.
    """
    procs = [subprocess.Popen([sys.executable, "-c", BARE, str(seconds)], stdout=subprocess.PIPE, text=True)
             for _ in range(loops)]
    results = []
    for proc in procs:
        out, _ = proc.communicate(timeout=seconds + 60)
        misses, ticks, fifo = out.split()
        results.append((int(misses), int(ticks), fifo == "True"))
    return results


def describe_floor(loops: list[tuple[int, int, bool]]) -> str:
    """One line for :func:`bare_loop_misses`' result.

    Parameters
    ----------
    loops : list of (int, int, bool)
        Its result.

    Returns
    -------
    str
        The line.
    """
    fifo_note = "" if all(fifo for _, _, fifo in loops) else " (NOT under SCHED_FIFO)"
    figures = ", ".join(f"{m} misses in {t} ticks ({m / t * 1e4:.1f} per 10,000)" for m, t, _ in loops)
    return f"bare deadline loops, {len(loops)} at once{fifo_note}: {figures}"
