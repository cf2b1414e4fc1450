"""Parameter sweeps: one run per combination of the swept values, in parallel, into one table.

``--set KEY=V1,V2,...`` sweeps KEY over the values (a single value is a fixed override); the grid is the
product of all swept keys. Runs are offline by default, in the batch engine (:mod:`scenarios.batch.grid`:
many runs stepped together, on ``--jobs`` threads, or on a Dask cluster with ``--scheduler``; recordings
only with ``--record``); ``--mode realtime`` runs them one after another on real processes. A run that
fails (a combination that is not a valid scenario, or a crash) becomes a row with its error.
Results: ``DIR/sweep.csv`` (one row per run: the swept values, the summary's numbers, the error) and,
for a two-key grid, ``DIR/sweep.png`` (heatmaps of stability, tracking and estimate errors).

Ctrl-C stops the sweep: the batches not started are cancelled, those in progress stop at their next
slice of ticks (on a cluster: are cancelled), a real-time run in progress is stopped cleanly, and
sweep.csv is still written, the runs that did not finish marked ``interrupted``.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.scenario_file import ConfigError, load_scenario
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from scenarios.batch import SchedulerError
from scenarios.prog import PROG
from scenarios.progress import Progress
from scenarios.realtime import run_realtime
from scenarios.recording.commands import realtime_run_summary
from scenarios.recording.reader import RecordingError
from scenarios.report.summary import PARTIAL_SUFFIX, write_summary

#: Summary keys written to sweep.csv (besides the swept values and the error).
COLUMNS = (
    "stable", "completed", "diverged_at_s", "tracking_rmse_m", "tracking_max_abs_m",
    "final_master_position_m", "final_slave_position_m", "estimate_rmse_N", "estimate_max_abs_N",
    "displayed_rmse_N", "displayed_max_abs_N",
)
#: The error column of a run that Ctrl-C kept from finishing.
INTERRUPTED = "interrupted"


class SweepInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the sweep; sweep.csv was written with the runs that finished.

    Parameters
    ----------
    rows : list of dict
        The rows written, in grid order; the runs that did not finish have ``error`` ``"interrupted"``.
    """

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        super().__init__("sweep interrupted")
        self.rows = rows


def split_values(text: str) -> tuple[str, list[str]]:
    """Split ``KEY=V1,V2,...`` into the key and its values, ignoring commas inside brackets and quotes.

    Parameters
    ----------
    text : str
        One ``--set`` argument of a sweep.

    Returns
    -------
    (str, list of str)
        The key and the value texts (each as it would follow ``KEY=`` in ``run --set``).

    Raises
    ------
    ValueError
        When there is no ``=`` or a value is empty.
    """
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"--set {text!r}: expected KEY=V1,V2,..., for example controller.K2=0,1,10")
    values, depth, quote, current = [], 0, "", ""
    for char in raw:
        if quote:
            quote = "" if char == quote else quote
        elif char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            values.append(current.strip())
            current = ""
            continue
        current += char
    values.append(current.strip())
    if any(not v for v in values):
        raise ValueError(f"--set {text!r}: empty value in the list")
    return key.strip(), values


def grid(sets: Sequence[str]) -> tuple[list[str], list[list[str]]]:
    """The swept keys and every combination of their values, as ``KEY=VALUE`` overrides.

    Parameters
    ----------
    sets : sequence of str
        The ``--set`` arguments.

    Returns
    -------
    (list of str, list of list of str)
        The keys swept over more than one value, and one override list per run.

    Raises
    ------
    ValueError
        When an argument is malformed, or a key is given twice (the later values would silently win).
    """
    axes = [split_values(text) for text in sets]
    seen: set[str] = set()
    for key, _ in axes:
        if key in seen:
            raise ValueError(f"--set {key} given twice: give all its values in one --set {key}=V1,V2,...")
        seen.add(key)
    swept = [key for key, values in axes if len(values) > 1]
    combinations = itertools.product(*[[f"{key}={v}" for v in values] for key, values in axes])
    return swept, [list(c) for c in combinations]


def _write_run_summary(summary: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_summary(summary, out / "summary.json")


def _run_one_realtime(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One real-time run (as ``run --mode realtime``): its summary, with the failure if one process failed."""
    try:
        scenario = load_scenario(path, overrides)
    except ConfigError as error:
        return {"error": str(error)}
    run = run_realtime(Path(path), overrides, scenario, Path(out))
    if run.interrupted:
        raise KeyboardInterrupt
    try:
        _, summary = realtime_run_summary(run)
    except RecordingError as error:
        return {"error": f"{run.failure or 'no usable recording'}: {error}".splitlines()[0]}
    _write_run_summary(summary, Path(out))
    if run.failure:
        summary["error"] = run.failure.splitlines()[0]
    return summary


def _row(overrides: list[str], swept: list[str], result: dict[str, Any]) -> dict[str, Any]:
    values = dict(text.split("=", 1) for text in overrides)
    row: dict[str, Any] = {key: values[key] for key in swept}
    row.update({column: result.get(column, "") for column in COLUMNS})
    row["error"] = result.get("error", "")
    return row


def _finished_summary(out: Path) -> dict[str, Any] | None:
    """The summary a run wrote before the sweep was stopped, if it wrote one.

    Its result may not have come back from the worker in time; run_sweep removed any older summary first.
    """
    try:
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return summary if isinstance(summary, dict) else None


def _write_table(out: Path, swept: list[str], rows: list[dict[str, Any]]) -> None:
    with (out / "sweep.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*swept, *COLUMNS, "error"])
        writer.writeheader()
        writer.writerows(rows)


def run_sweep(
    path: Path,
    sets: Sequence[str],
    out: Path,
    jobs: int,
    progress: Callable[[float], None] | None = None,
    run_one: Callable[[str, list[str], str], dict[str, Any]] | None = None,
    record: bool = False,
    scheduler: str | None = None,
) -> list[dict[str, Any]]:
    """Run the whole grid and write sweep.csv (and sweep.png for two swept keys).

    Parameters
    ----------
    path : Path
        The base scenario.
    sets : sequence of str
        The ``--set`` arguments (lists of values to sweep, or fixed overrides).
    out : Path
        The output directory; run i writes ``out/runs/<i>/summary.json``.
    jobs : int
        Threads for the offline batches (:mod:`scenarios.batch.grid`).
    progress : callable, optional
        Called with the fraction of runs done.
    run_one : callable, optional
        How to run one combination, one at a time (the realtime mode passes its own); None: the offline
        runs, in the batch engine.
    record : bool
        Offline: also write each run's ``recording.mcap``.
    scheduler : str, optional
        Offline: a Dask scheduler's address, to run the batches on its cluster.

    Returns
    -------
    list of dict
        The rows of sweep.csv, in grid order.

    Raises
    ------
    SweepInterrupted
        On Ctrl-C, once the runs in progress are stopped and sweep.csv is written (without sweep.png,
        which takes too long to draw for a prompt exit).
    """
    swept, runs = grid(sets)
    out.mkdir(parents=True, exist_ok=True)
    # What DIR holds from an earlier sweep must not pass for this one's, should this one be interrupted.
    (out / "sweep.png").unlink(missing_ok=True)
    for i in range(len(runs)):
        (out / "runs" / str(i) / "summary.json").unlink(missing_ok=True)
    results: list[dict[str, Any] | None] = [None] * len(runs)
    try:
        if run_one is None:
            from scenarios.batch.grid import run_grid  # the batch engine: numba, numpy, the maps

            run_grid(path, runs, out, jobs, results, progress, record=record, scheduler=scheduler)
        else:
            for i, overrides in enumerate(runs):
                results[i] = run_one(str(path), overrides, str(out / "runs" / str(i)))
                if progress is not None:
                    progress((i + 1) / len(runs))
    except KeyboardInterrupt:
        # Under teleop-scenario further Ctrl-Cs no longer raise (runtime.signals.interrupt_once).
        for i, result in enumerate(results):
            if result is None:
                results[i] = _finished_summary(out / "runs" / str(i)) or {"error": INTERRUPTED}
                (out / "runs" / str(i) / f"summary.json{PARTIAL_SUFFIX}").unlink(missing_ok=True)
        rows = [_row(overrides, swept, result or {})
                for overrides, result in zip(runs, results, strict=True)]
        _write_table(out, swept, rows)
        raise SweepInterrupted(rows) from None
    rows = [_row(overrides, swept, result or {}) for overrides, result in zip(runs, results, strict=True)]
    _write_table(out, swept, rows)
    if len(swept) == 2:
        from scenarios.report.sweep_plot import write_heatmaps  # matplotlib: only a two-key sweep draws

        write_heatmaps(rows, swept, out / "sweep.png")
    return rows


def default_jobs() -> int:
    """Worker processes by default: one per core.

    Returns
    -------
    int
        ``os.cpu_count()``, at least 1.
    """
    return max(1, os.cpu_count() or 1)


def _check_out(out: Path) -> str | None:
    """Why ``--out`` cannot hold the sweep (None when it can): checked before any run, not after them."""
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a directory"
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return f"--out {out}: cannot create the directory: {error.strerror or error}"
    if not os.access(out, os.W_OK):
        return f"--out {out}: the directory is not writable"
    return None


def command_sweep(args: argparse.Namespace) -> int:
    """Run ``teleop-scenario sweep``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when every run ran and was stable, 1 when one was unstable or failed, 2 on bad input, 130 when
        interrupted (sweep.csv is written all the same).
    """
    if args.jobs < 1:
        return bad_input(PROG, f"--jobs must be at least 1, not {args.jobs}")
    try:
        swept, runs = grid(args.set)
        load_scenario(args.file)
    except (ValueError, ConfigError) as error:
        return bad_input(PROG, str(error))
    out = Path(args.out)
    problem = _check_out(out)
    if problem:
        return bad_input(PROG, problem)
    progress = Progress(f"sweep of {len(runs)} {args.mode} runs over {', '.join(swept) or 'no key'}",
                        enabled=not args.quiet)
    if args.scheduler is not None and args.mode == "realtime":
        return bad_input(PROG, "--scheduler runs offline sweeps; a realtime sweep runs on this machine")
    if args.scheduler is not None:
        from scenarios.batch.grid import scheduler_problem

        problem = scheduler_problem(args.scheduler)
        if problem:
            return bad_input(PROG, problem)
    run_one = _run_one_realtime if args.mode == "realtime" else None
    try:
        rows = run_sweep(Path(args.file), args.set, out, args.jobs, progress=progress, run_one=run_one,
                         record=args.record, scheduler=args.scheduler)
    except SweepInterrupted as interrupted:
        progress.finish()
        stopped = sum(1 for row in interrupted.rows if row["error"] == INTERRUPTED)
        print(f"{PROG}: interrupted; wrote {out / 'sweep.csv'} with the "
              f"{len(interrupted.rows) - stopped} of {len(interrupted.rows)} runs that finished, the other "
              f"{stopped} marked interrupted" + (" (no sweep.png)" if len(swept) == 2 else "")
              + f"; each run's files are in {out / 'runs'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SchedulerError as error:
        progress.finish()
        return bad_input(PROG, str(error))
    except KeyboardInterrupt:  # outside the runs: before the first, or while sweep.png is drawn
        progress.finish()
        print(f"{PROG}: interrupted; what was written so far is in {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    progress.finish()
    failed = [r for r in rows if r["error"]]
    unstable = [r for r in rows if not r["error"] and r["stable"] is not True]
    if not args.quiet:
        stable = len(rows) - len(failed) - len(unstable)
        print(f"{len(rows)} runs: {stable} stable, {len(unstable)} unstable, {len(failed)} failed; "
              f"wrote {out / 'sweep.csv'}"
              + (f" and {out / 'sweep.png'}" if len(swept) == 2 else ""))
        for row in failed:
            print(f"  failed: {', '.join(f'{k}={row[k]}' for k in swept)}: {row['error']}")
    return EXIT_FAILED if failed or unstable else EXIT_OK


def add_sweep_parser(verbs: argparse._SubParsersAction) -> None:
    """Register ``teleop-scenario sweep``.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command registry of ``teleop-scenario``.
    """
    sweep = verbs.add_parser(
        "sweep", help="one run per combination of swept values, in a table",
        description="Run a grid of scenarios: --set KEY=V1,V2,... sweeps a key (a single value is a "
                    "fixed override). Writes DIR/sweep.csv, and DIR/sweep.png for a two-key grid.",
    )
    sweep.add_argument("file", metavar="FILE", help="the base scenario (TOML)")
    sweep.add_argument("--set", metavar="KEY=V1,V2,...", action="append", default=[], required=True,
                       help="a key and the values to sweep it over (repeatable)")
    sweep.add_argument("--jobs", type=int, default=default_jobs(), metavar="N",
                       help=f"threads for offline batches (default: one per core, {default_jobs()})")
    sweep.add_argument("--record", action="store_true",
                       help="offline: also write each run's recording, DIR/runs/<i>/recording.mcap")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="offline: run the batches on a Dask cluster (tcp://HOST:PORT of a 'dask "
                            "scheduler'; its workers need this package: pip install '.[cluster]')")
    sweep.add_argument("--mode", choices=("offline", "realtime"), default="offline",
                       help="offline (default; --jobs runs in parallel) or realtime (real processes, as "
                            "run --mode realtime, one run at a time so that runs do not share the cores; "
                            "each run's recording and logs stay in DIR/runs/<i>/)")
    sweep.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sweep.add_argument("--quiet", action="store_true", help="print nothing but errors")
    sweep.set_defaults(handler=command_sweep)
