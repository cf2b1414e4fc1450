"""``run --mode offline``'s fast path: one run through the batch engine, its messages to the recording.

:func:`run_offline_fast` takes the arguments of :func:`scenarios.offline.run_offline` and returns what it
returns; the sinks get the same messages in the same order (:mod:`scenarios.batch.messages`), an MCAP
sink in batches. A scenario the batch engine does not support runs in the single-run engine.

Ctrl-C during the simulation keeps the ticks simulated, as the single-run engine does; during the
writing of the recording it stops the writing, and the run returned is what reached the sinks, so that
its summary and a report made later from the recording agree.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence

from common.config import Scenario
from scenarios.batch.engine import BatchRun, simulate, trace_of, unsupported
from scenarios.batch.messages import WRITE_BATCH, messages
from scenarios.offline import OfflineRun, run_offline
from scenarios.recording.sink import MessageSink
from scenarios.report.trace import TraceBuilder


class SendInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the sending of a run's messages.

    Parameters
    ----------
    sent : int
        How many of the run's messages (in order) every sink was handed before it.
    """

    def __init__(self, sent: int) -> None:
        super().__init__("sending interrupted")
        self.sent = sent


def run_offline_fast(
    scenario: Scenario,
    sinks: Sequence[MessageSink] = (),
    pair: str = "offline",
    progress: Callable[[float], None] | None = None,
    simulated: Callable[[OfflineRun], None] | None = None,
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
    simulated : callable, optional
        Called with the run once it is simulated, before its messages go to the sinks (so that its report
        can be drawn meanwhile); the run returned is that very object unless Ctrl-C stopped the sending.
        Not called when the scenario runs in the single-run engine, which sends as it simulates.

    Returns
    -------
    OfflineRun
        The trace and whether the run was interrupted (Ctrl-C: what ran until then is kept).
    """
    if unsupported(scenario) is not None:
        return run_offline(scenario, sinks, pair, progress)
    [run] = simulate([scenario], progress, keep_interrupted=True)
    whole = OfflineRun(trace=trace_of(run), interrupted=run.interrupted)
    try:
        if simulated is not None:
            simulated(whole)
        if sinks:
            send_messages(run, sinks, pair)
    except KeyboardInterrupt as stopped:
        if not sinks:
            return OfflineRun(trace=whole.trace, interrupted=True)
        # A plain KeyboardInterrupt came from the hook, before anything was sent.
        sent = stopped.sent if isinstance(stopped, SendInterrupted) else 0
        builder = TraceBuilder()
        for key, message, log_time_ns in itertools.islice(messages(run, pair), sent):
            builder.write(key, message, log_time_ns)
        return OfflineRun(trace=builder.trace(), interrupted=True)
    return whole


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

    Raises
    ------
    SendInterrupted
        On Ctrl-C, with how many messages had been handed to the sinks.
    """
    batch: list = []
    sent = 0
    try:
        for item in messages(run, pair):
            batch.append(item)
            if len(batch) >= WRITE_BATCH:
                _write(sinks, batch)
                sent, batch = sent + len(batch), []
        _write(sinks, batch)
    except KeyboardInterrupt:
        raise SendInterrupted(sent) from None


def _write(sinks: Sequence[MessageSink], batch: list) -> None:
    """Hand a batch of (key, message, log time) to every sink."""
    for sink in sinks:
        many = getattr(sink, "write_many", None)
        if many is not None:
            many(batch)
        else:
            for key, message, log_time_ns in batch:
                sink.write(key, message, log_time_ns)
