"""An offline run with its messages recorded to an MCAP file, and its summary.

``teleop-scenario run --mode offline`` and :func:`scenarios.api.run` both run through
:func:`recorded_offline_run`: what a disk that fills up or a file that cannot be created does to a run is
decided here once, and each caller says it in its own way.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import Scenario
from scenarios.report.summary import summarize
from scenarios.report.trace import Trace

if TYPE_CHECKING:
    from scenarios.offline import OfflineRun

#: What failed: the file could not be created, a write failed during the run, or the footer failed.
CREATE, WRITE, FINISH = "create", "write", "finish"


class RecordingWriteError(OSError):
    """The recording of an offline run could not be written.

    Parameters
    ----------
    path : Path
        The recording.
    stage : str
        :data:`CREATE`, :data:`WRITE` or :data:`FINISH`. After a failed write the messages written
        before it are readable (``teleop-scenario report``); after a failed footer the complete chunks
        are (``teleop-scenario salvage``).
    error : OSError
        What the system said.
    """

    def __init__(self, path: Path, stage: str, error: OSError) -> None:
        super().__init__(error.errno, error.strerror or str(error))
        self.path, self.stage, self.reason = path, stage, error.strerror or str(error)


@dataclass(frozen=True)
class RecordedRun:
    """An offline run that was recorded: its trace, its summary (``interrupted`` included) and file."""

    trace: Trace
    summary: dict[str, Any]
    interrupted: bool
    recording: Path | None


def recorded_offline_run(scenario: Scenario, recording: Path | None, pair: str,
                         progress: Callable[[float], None] | None = None,
                         simulated: Callable[[Trace, dict[str, Any]], None] | None = None) -> RecordedRun:
    """Run a scenario offline (the batch engine where it applies), recording its messages.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    recording : Path or None
        The MCAP file to write (None: no recording).
    pair : str
        The pair id of the recording's topics.
    progress : callable, optional
        Called with the fraction of the run done.
    simulated : callable, optional
        ``simulated(trace, summary)`` once the batch engine has simulated the run, before its recording is
        written (its report can be drawn meanwhile). Unless Ctrl-C cut the writing short, the run returned
        has these very objects.

    Returns
    -------
    RecordedRun
        The run; on Ctrl-C what ran until then (``interrupted``), with the file closed.

    Raises
    ------
    RecordingWriteError
        When the file cannot be created, written or finished (what reached it stays readable).
    """
    # Imported here: a real-time run does not need the simulator, which takes a while to import.
    from scenarios.batch.fast import run_offline_fast
    from scenarios.recording.sink import McapSink
    from scenarios.recording.timeline import VirtualTimeline

    sinks = []
    if recording is not None:
        try:
            sinks.append(McapSink(recording, scenario, mode="offline", pair=pair, timeline=VirtualTimeline()))
        except OSError as error:
            raise RecordingWriteError(recording, CREATE, error) from None
    early: list[tuple[OfflineRun, dict[str, Any]]] = []  # the simulated run and its summary

    def summarise_early(whole: OfflineRun) -> None:
        summary = _summary(whole, scenario)
        early.append((whole, summary))
        if simulated is not None:
            simulated(whole.trace, summary)

    try:
        run = run_offline_fast(scenario, sinks=sinks, pair=pair, progress=progress, simulated=summarise_early)
    except BaseException as error:
        # Whatever ended the run early, what reached the file stays readable; a full disk may refuse the
        # footer too, and then the complete chunks are what is left.
        for sink in sinks:
            with contextlib.suppress(OSError):
                sink.close()
        if isinstance(error, OSError) and recording is not None:
            raise RecordingWriteError(recording, WRITE, error) from None
        raise
    for sink in sinks:
        try:
            sink.close()
        except OSError as error:
            raise RecordingWriteError(recording, FINISH, error) from None
    summary = early[0][1] if early and early[0][0] is run else _summary(run, scenario)
    return RecordedRun(trace=run.trace, summary=summary, interrupted=run.interrupted, recording=recording)


def _summary(run: OfflineRun, scenario: Scenario) -> dict[str, Any]:
    """The summary of an offline run, with whether it was interrupted."""
    summary = summarize(run.trace, scenario, "offline")
    summary["interrupted"] = run.interrupted
    return summary
