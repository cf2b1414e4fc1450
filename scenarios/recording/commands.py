"""``teleop-scenario report`` and ``teleop-scenario salvage``: summaries from recordings, and repairs.

``report RECORDING.mcap [--out DIR]`` computes summary.json and report.png from the recording alone
(exit 0 stable, 1 unstable, 2 bad input); a recording that was cut off is read through its last complete
chunk, and standard error says so. ``salvage IN.mcap OUT.mcap`` rewrites a cut-off recording as a valid
MCAP file.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from common.scenario_file import ConfigError, revalidate_scenario
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from runtime.journal import journal_files
from scenarios.prog import PROG
from scenarios.realtime import RealtimeRun
from scenarios.recording.reader import Recording, RecordingError, read_recording
from scenarios.recording.salvage import salvage, salvaged_path
from scenarios.report.drawing import ReportDrawer, report_drawer
from scenarios.report.summary import describe, summarize, write_summary


def recording_summary(recording: Recording) -> dict[str, Any]:
    """The summary of a recorded run, as ``teleop-scenario run`` computes it.

    ``interrupted`` is not recorded as such: a run that ends before the scenario's duration without
    having diverged was stopped early (Ctrl-C, or a recording cut off), which is what ``run`` reports
    as interrupted.

    Parameters
    ----------
    recording : Recording
        From :func:`scenarios.recording.reader.read_recording`.

    Returns
    -------
    dict
        The summary, as :func:`scenarios.report.summary.summarize` computes it.
    """
    summary = summarize(recording.trace, recording.scenario, recording.mode)
    summary["interrupted"] = bool(summary["stable"] and not summary["completed"])
    return summary


def realtime_run_summary(run: RealtimeRun) -> tuple[Recording, dict[str, Any], str]:
    """The summary of a real-time run, from its recording and from what the runner saw.

    A recording cut off (its recorder died) whose run kept the stations' journals is salvaged with them
    beside it (:func:`scenarios.recording.salvage.salvaged_path`), and the summary is of that file: the
    whole run, the messages of the cut-off file's complete chunks and what the stations sent that they
    lack.

    Parameters
    ----------
    run : RealtimeRun
        What :func:`scenarios.realtime.run_realtime` returned.

    Returns
    -------
    (Recording, dict, str)
        The recording the summary is of (the salvaged one, if any), its summary with the runner's
        ``interrupted`` and ``failure``, and what became of a cut-off recording, for the user ("" when
        it was complete).

    Raises
    ------
    RecordingError
        When the run left no usable recording.
    """
    recording = read_recording(run.recording)
    note = ""
    if recording.truncated:
        cut = f"the recording was cut off ({recording.problem})"
        note = f"{cut}; the summary covers its complete chunks"
        if run.journals is not None and journal_files([run.journals]):
            salvaged = salvaged_path(run.recording)
            try:
                done = salvage(run.recording, salvaged, journals=[run.journals])
                recording = read_recording(salvaged)
            except RecordingError as error:
                note += f" (salvaging it with the stations' journals in {run.journals} failed: {error})"
            else:
                recovered = done.merged.total if done.merged is not None else 0
                note = (f"{cut}; {salvaged} holds its complete chunks and the {recovered} messages "
                        f"the stations' journals in {run.journals} kept and it lacks; the summary is of "
                        "that file")
    summary = recording_summary(recording)
    summary["interrupted"] = run.interrupted
    summary["failure"] = run.failure
    return recording, summary, note


#: What ``run`` adds to a real-time run's summary from the runner, which its recording cannot know.
RUNNER_KEYS = ("interrupted", "failure")


def _runner_keys(summary_path: Path, recording: Path) -> dict[str, Any]:
    """The runner's keys of the summary that a report of a run's own recording is about to replace.

    Only a summary beside the recording is the run's own; any other is left alone (it is overwritten).
    """
    if summary_path.parent.resolve() != recording.resolve().parent:
        return {}
    try:
        previous = json.loads(summary_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    if not isinstance(previous, dict):
        return {}
    return {k: previous[k] for k in RUNNER_KEYS if k in previous}


def command_report(args: argparse.Namespace) -> int:
    """Write summary.json and report.png from a recording.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``report``.

    Returns
    -------
    int
        0 stable, 1 unstable, 2 bad input.
    """
    # Started first, so that matplotlib is ready on the other core once the recording is read.
    with report_drawer(not args.no_report) as drawer:
        return _report(args, drawer)


def _report(args: argparse.Namespace, drawer: ReportDrawer | None) -> int:
    """``report``, with the process that draws report.png (None: --no-report)."""
    try:
        recording = read_recording(args.recording)
        # The recording is input like any scenario file: its metadata may have been damaged or written
        # by hand, and the summary and the plot assume a valid scenario (whole ticks, finite numbers).
        revalidate_scenario(recording.scenario, f"{args.recording}: scenario metadata")
    except (RecordingError, ConfigError) as error:
        return bad_input(PROG, str(error))
    if not len(recording.trace):
        cut = f" (cut off: {recording.problem})" if recording.truncated else ""
        return bad_input(PROG, f"{args.recording}: no master states and slave ground truth to report on "
                               f"among its {recording.messages_read} messages{cut}")
    out = Path(args.out) if args.out else Path(args.recording).resolve().parent
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return bad_input(PROG, f"--out {out}: cannot create the directory: {error.strerror}")
    if recording.truncated:
        print(f"{PROG}: warning: {args.recording} was cut off ({recording.problem}); read the "
              f"{recording.messages_read} messages of its complete chunks. 'teleop-scenario salvage' "
              "rewrites it as a valid file.", file=sys.stderr)
    elif recording.salvaged:
        print(f"{PROG}: note: {args.recording} was salvaged from a recording that was cut off",
              file=sys.stderr)
    if recording.undecodable:
        print(f"{PROG}: warning: {recording.undecodable} messages of {args.recording} could not "
              "be decoded and were left out", file=sys.stderr)
    summary = recording_summary(recording)
    summary.update(_runner_keys(out / "summary.json", Path(args.recording)))
    written = [out / "summary.json"]
    try:
        write_summary(summary, out / "summary.json")
        if drawer is not None:
            drawer.draw(recording.trace, summary, recording.scenario.controller.period_s, out / "report.png")
            written.append(out / "report.png")
    except OSError as error:
        return bad_input(PROG, f"{error.filename or out}: cannot write: {error.strerror or error}")
    if not args.quiet:
        print(describe(summary, 0.0))
        print(f"  from {recording.messages_read} recorded messages; wrote {', '.join(map(str, written))}")
    return EXIT_OK if summary["stable"] else EXIT_FAILED


def command_salvage(args: argparse.Namespace) -> int:
    """Rewrite a cut-off recording as a valid MCAP file.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line of ``salvage``.

    Returns
    -------
    int
        0 when the output was written, 2 for bad input, 130 when interrupted (Ctrl-C).
    """
    try:
        salvaged = salvage(args.recording, args.output, args.journals)
    except RecordingError as error:
        return bad_input(PROG, str(error))
    except KeyboardInterrupt:
        # salvage() has removed its temporary file, and OUT.mcap is only ever renamed into place whole.
        print(f"{PROG}: interrupted; {args.output} was not written", file=sys.stderr)
        return EXIT_INTERRUPTED
    if not args.quiet:
        print(f"salvaged {salvaged.messages} messages from {args.recording} into {args.output}")
    merged = salvaged.merged
    if merged is not None:
        if not args.quiet:
            print(merged.describe())
        if not merged.files:
            print(f"{PROG}: warning: no journal of the recording's pair in "
                  f"{', '.join(map(str, args.journals))}", file=sys.stderr)
        for problem in merged.problems:
            print(f"{PROG}: journal: {problem}", file=sys.stderr)
    return EXIT_OK


def add_recording_parsers(verbs: argparse._SubParsersAction) -> None:
    """Add the ``report`` and ``salvage`` sub-commands.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command set of ``teleop-scenario``'s parser.
    """
    report = verbs.add_parser(
        "report",
        help="summary.json and report.png from a recording",
        description="Compute DIR/summary.json and DIR/report.png from an MCAP recording alone (one that "
                    "was cut off is read through its last complete chunk). Exit 0 stable, 1 unstable, "
                    "2 bad input.",
    )
    report.add_argument("recording", metavar="RECORDING.mcap", help="the recording")
    report.add_argument("--out", metavar="DIR", help="output directory (default: the recording's folder)")
    report.add_argument("--quiet", action="store_true", help="print nothing but errors and warnings")
    report.add_argument("--no-report", action="store_true", help="skip report.png")
    report.set_defaults(handler=command_report)
    repair = verbs.add_parser(
        "salvage",
        help="rewrite a cut-off recording as a valid MCAP file",
        description="Copy every readable message, schema, channel and metadata record of a recording "
                    "that was cut off (a killed recorder) into a valid MCAP file. With --journals, add "
                    "what the killed recorder never wrote: the messages of its pair, sent from its start "
                    "on, that the stations' journals hold and the file lacks.",
    )
    repair.add_argument("recording", metavar="IN.mcap", help="the cut-off recording")
    repair.add_argument("output", metavar="OUT.mcap", help="the file to write")
    repair.add_argument("--journals", metavar="DIR", type=Path, action="append", default=[],
                        help="a directory of the stations' journals (a real-time run's OUT/logs, which "
                             "the runner keeps when the recorder died); repeatable")
    repair.add_argument("--quiet", action="store_true", help="print nothing but errors")
    repair.set_defaults(handler=command_salvage)
