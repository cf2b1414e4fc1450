"""Parameter sweeps: one run per combination of the swept values, in parallel, into one table.

``--set KEY=V1,V2,...`` sweeps KEY over the values (a single value is a fixed override); the grid is the
product of all swept keys. Runs are offline by default, spread over ``--jobs`` worker processes (started
with ``spawn``, never ``fork``); ``--mode realtime`` runs them one after another on real processes. A run
that fails (a combination that is not a valid scenario, or a crash) becomes a row with its error.
Results: ``DIR/sweep.csv`` (one row per run: the swept values, the summary's numbers, the error) and,
for a two-key grid, ``DIR/sweep.png`` (heatmaps of stability, tracking and estimate errors).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import multiprocessing
import os
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from common.scenario_file import ConfigError, load_scenario
from runtime.bad_input import bad_input
from scenarios.progress import Progress

#: Summary keys written to sweep.csv (besides the swept values and the error).
COLUMNS = (
    "stable", "completed", "diverged_at_s", "tracking_rmse_m", "tracking_max_abs_m",
    "final_master_position_m", "final_slave_position_m", "estimate_rmse_N", "estimate_max_abs_N",
    "displayed_rmse_N", "displayed_max_abs_N",
)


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
    """
    axes = [split_values(text) for text in sets]
    swept = [key for key, values in axes if len(values) > 1]
    combinations = itertools.product(*[[f"{key}={v}" for v in values] for key, values in axes])
    return swept, [list(c) for c in combinations]


def _run_one(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One offline run in a worker: its summary, or its error."""
    from common.loop_analysis import single_threaded_blas
    from scenarios.offline import run_offline
    from scenarios.summary import summarize, write_summary

    try:
        scenario = load_scenario(path, overrides)
    except ConfigError as error:
        return {"error": str(error)}
    try:
        # One BLAS thread per worker: with one worker per core, OpenBLAS's own threads only fight over
        # the cores for the small matrices of the exact flow (a sweep ran 1.7x faster so).
        with single_threaded_blas():
            run = run_offline(scenario)
        summary = summarize(run.trace, scenario, "offline")
        Path(out).mkdir(parents=True, exist_ok=True)
        write_summary(summary, Path(out) / "summary.json")
        return summary
    except Exception as error:  # a failing run becomes a row, whatever it raised
        return {"error": f"{type(error).__name__}: {error}"}


def _run_one_realtime(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One real-time run (as ``run --mode realtime``): its summary, with the failure if one process failed."""
    from scenarios.realtime import run_realtime
    from scenarios.recording import RecordingError
    from scenarios.recording_commands import realtime_run_summary
    from scenarios.summary import write_summary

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
    write_summary(summary, Path(out) / "summary.json")
    if run.failure:
        summary["error"] = run.failure.splitlines()[0]
    return summary


def _row(overrides: list[str], swept: list[str], result: dict[str, Any]) -> dict[str, Any]:
    values = dict(text.split("=", 1) for text in overrides)
    row: dict[str, Any] = {key: values[key] for key in swept}
    row.update({column: result.get(column, "") for column in COLUMNS})
    row["error"] = result.get("error", "")
    return row


def run_sweep(
    path: Path,
    sets: Sequence[str],
    out: Path,
    jobs: int,
    progress: Callable[[float], None] | None = None,
    run_one: Callable[[str, list[str], str], dict[str, Any]] = _run_one,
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
        Worker processes (offline runs).
    progress : callable, optional
        Called with the fraction of runs done.
    run_one : callable
        How to run one combination (the offline worker by default; the realtime mode passes its own,
        and then runs them one at a time).

    Returns
    -------
    list of dict
        The rows of sweep.csv, in grid order.
    """
    swept, runs = grid(sets)
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any] | None] = [None] * len(runs)
    done = 0
    if run_one is _run_one and jobs > 1 and len(runs) > 1:
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=jobs, mp_context=context) as pool:
            futures = {pool.submit(run_one, str(path), overrides, str(out / "runs" / str(i))): i
                       for i, overrides in enumerate(runs)}
            for future in as_completed(futures):
                results[futures[future]] = future.result()
                done += 1
                if progress is not None:
                    progress(done / len(runs))
    else:
        for i, overrides in enumerate(runs):
            results[i] = run_one(str(path), overrides, str(out / "runs" / str(i)))
            if progress is not None:
                progress((i + 1) / len(runs))
    rows = [_row(overrides, swept, result or {}) for overrides, result in zip(runs, results, strict=True)]
    with (out / "sweep.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*swept, *COLUMNS, "error"])
        writer.writeheader()
        writer.writerows(rows)
    if len(swept) == 2:
        from scenarios.sweep_plot import write_heatmaps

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


def command_sweep(args: argparse.Namespace) -> int:
    """Run ``teleop-scenario sweep``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when every run ran and was stable, 1 when one was unstable or failed, 2 on bad input.
    """
    try:
        swept, runs = grid(args.set)
        load_scenario(args.file)
    except (ValueError, ConfigError) as error:
        return bad_input("teleop-scenario", str(error))
    progress = Progress(f"sweep of {len(runs)} {args.mode} runs over {', '.join(swept) or 'no key'}",
                        enabled=not args.quiet)
    run_one = _run_one_realtime if args.mode == "realtime" else _run_one
    try:
        rows = run_sweep(Path(args.file), args.set, Path(args.out), args.jobs, progress=progress,
                         run_one=run_one)
    except KeyboardInterrupt:
        progress.finish()
        print("teleop-scenario: interrupted; the runs done so far are in "
              f"{Path(args.out) / 'runs'}, without sweep.csv", file=sys.stderr)
        return 130
    progress.finish()
    failed = [r for r in rows if r["error"]]
    unstable = [r for r in rows if not r["error"] and r["stable"] is not True]
    if not args.quiet:
        stable = len(rows) - len(failed) - len(unstable)
        print(f"{len(rows)} runs: {stable} stable, {len(unstable)} unstable, {len(failed)} failed; "
              f"wrote {Path(args.out) / 'sweep.csv'}"
              + (f" and {Path(args.out) / 'sweep.png'}" if len(swept) == 2 else ""))
        for row in failed:
            print(f"  failed: {', '.join(f'{k}={row[k]}' for k in swept)}: {row['error']}")
    return 1 if failed or unstable else 0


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
                       help=f"worker processes for offline runs (default: one per core, {default_jobs()})")
    sweep.add_argument("--mode", choices=("offline", "realtime"), default="offline",
                       help="offline (default; --jobs runs in parallel) or realtime (real processes, as "
                            "run --mode realtime, one run at a time so that runs do not share the cores; "
                            "each run's recording and logs stay in DIR/runs/<i>/)")
    sweep.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sweep.add_argument("--quiet", action="store_true", help="print nothing but errors")
    sweep.set_defaults(handler=command_sweep)
