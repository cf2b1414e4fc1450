"""``run --mode offline``'s fast path: one run through the batch engine, its messages to the recording.

:func:`run_offline_fast` takes the arguments of :func:`scenarios.offline.run_offline` and returns what it
returns; the sinks get the same messages in the same order (:mod:`scenarios.batch.messages`), an MCAP
sink in batches. A scenario the batch engine does not support runs in the single-run engine.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from common.config import Scenario
from scenarios.batch.engine import BatchRun, simulate, trace_of, unsupported
from scenarios.batch.messages import WRITE_BATCH, messages
from scenarios.offline import OfflineRun, run_offline
from scenarios.recording.sink import MessageSink


def run_offline_fast(
    scenario: Scenario,
    sinks: Sequence[MessageSink] = (),
    pair: str = "offline",
    progress: Callable[[float], None] | None = None,
) -> OfflineRun:
    """Run a scenario in virtual time, as :func:`scenarios.offline.run_offline` does, in the batch engine.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    sinks : sequence of MessageSink
        Where to send every message (a recorder); those with ``write_many`` get them in batches.
    pair : str
        The pair id in the message keys.
    progress : callable, optional
        Called with the fraction of the run done.

    Returns
    -------
    OfflineRun
        The trace and whether the run was interrupted (Ctrl-C: what ran until then is kept).
    """
    if unsupported(scenario) is not None:
        return run_offline(scenario, sinks, pair, progress)
    [run] = simulate([scenario], progress, keep_interrupted=True)
    if sinks:
        send_messages(run, sinks, pair)
    return OfflineRun(trace=trace_of(run), interrupted=run.interrupted)


def send_messages(run: BatchRun, sinks: Sequence[MessageSink], pair: str = "offline") -> None:
    """Send a batched run's messages to sinks, :data:`WRITE_BATCH` at a time.

    Parameters
    ----------
    run : BatchRun
        The run.
    sinks : sequence of MessageSink
        Where to send them; those with ``write_many`` get them in batches.
    pair : str
        The pair id in the message keys.
    """
    batch = []
    for item in messages(run, pair):
        batch.append(item)
        if len(batch) >= WRITE_BATCH:
            _write(sinks, batch)
            batch = []
    _write(sinks, batch)


def _write(sinks: Sequence[MessageSink], batch: list) -> None:
    """Hand a batch of (key, message, log time) to every sink."""
    for sink in sinks:
        many = getattr(sink, "write_many", None)
        if many is not None:
            many(batch)
        else:
            for key, message, log_time_ns in batch:
                sink.write(key, message, log_time_ns)
