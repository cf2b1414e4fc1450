"""Parameter sweeps: one run per combination of the swept values, in parallel, into one table.

``--set KEY=V1,V2,...`` sweeps KEY over the values (a single value is a fixed override);
``--zip KEY1,KEY2,...=V1,V2,...`` sets all its keys to each value together (both directions' delay), as
one axis. The grid is the product of the axes, the ``--set`` ones first. Every combination is validated
as a scenario before any run, so that a mistyped key or a bad value is refused at once (exit 2). Runs
are offline by default, in the batch engine (:mod:`scenarios.batch.grid`: many runs stepped together, on
``--jobs`` threads, or on a Dask cluster with ``--scheduler``; recordings only with ``--record``);
``--mode realtime`` runs them one after another on real processes. A run that fails (a crash, a process
that died) becomes a row with its error. Results: ``DIR/sweep.csv`` (one row per run: the swept values,
the summary's numbers, the error) and, for one or two swept axes, ``DIR/sweep.png`` (maps of stability
and of the tracking, estimate and displayed-force errors, with the values in the cells).

Ctrl-C stops the sweep: the batches not started are cancelled, those in progress stop at their next
slice of ticks (on a cluster: are cancelled), a real-time run in progress is stopped cleanly, and
sweep.csv is still written, the runs that did not finish marked ``interrupted``. :func:`run_grid` runs
other grids of single runs (``compare``'s, which keep each run's trace) on a pool of worker processes.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import gc
import itertools
import json
import os
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenario, load_scenarios
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from runtime.pair import pair_from_name
from scenarios.batch import SchedulerError
from scenarios.prog import PROG
from scenarios.progress import Progress, note_compiling
from scenarios.report.summary import summarize, write_summary
from scenarios.report.trace import Trace
from scenarios.whole_file import partial_path

if TYPE_CHECKING:
    from concurrent.futures import ProcessPoolExecutor

#: Summary keys written to sweep.csv (besides the swept values and the error).
COLUMNS = (
    "stable", "completed", "diverged_at_s", "tracking_rmse_m", "tracking_max_abs_m",
    "final_master_position_m", "final_slave_position_m", "estimate_rmse_N", "estimate_max_abs_N",
    "displayed_rmse_N", "displayed_max_abs_N",
)
#: How one run of a grid is made: ``(scenario file, overrides, the run's folder) -> summary or error``.
RunOne = Callable[[str, list[str], str], dict[str, Any]]
#: The error column of a run that Ctrl-C kept from finishing.
INTERRUPTED = "interrupted"
#: How long to wait for a terminated worker to be gone.
WORKER_EXIT_S = 2.0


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


@dataclass(frozen=True)
class Axis:
    """One axis of a sweep's grid: keys that take each of the values together (one key for a ``--set``).

    Parameters
    ----------
    keys : tuple of str
        The dotted keys.
    values : tuple of str
        The value texts, each as it would follow ``KEY=`` in ``run --set``.
    """

    keys: tuple[str, ...]
    values: tuple[str, ...]

    @property
    def label(self) -> str:
        """The keys as one name, e.g. ``link.master_to_slave.delay_ms = link.slave_to_master.delay_ms``."""
        return " = ".join(self.keys)


def split_values(text: str, option: str = "--set") -> tuple[str, list[str]]:
    """Split ``KEY=V1,V2,...`` into the key and its values, ignoring commas inside brackets and quotes.

    Parameters
    ----------
    text : str
        One ``--set`` (or ``--zip``) argument of a sweep.
    option : str
        The option it came with, for the error message.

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
        raise ValueError(f"{option} {text!r}: expected KEY=V1,V2,..., for example controller.K2=0,1,10")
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
        raise ValueError(f"{option} {text!r}: empty value in the list")
    return key.strip(), values


def _zip_axis(text: str) -> Axis:
    """The axis of one ``--zip KEY1,KEY2,...=V1,V2,...``."""
    keys, values = split_values(text, "--zip")
    names = tuple(key.strip() for key in keys.split(","))
    if not all(names):
        raise ValueError(f"--zip {text!r}: empty key in {keys!r}: expected KEY1,KEY2,...=V1,V2,...")
    return Axis(names, tuple(values))


def grid(sets: Sequence[str], zips: Sequence[str] = ()) -> tuple[list[Axis], list[list[str]]]:
    """The swept axes and every combination of their values, as ``KEY=VALUE`` overrides.

    Parameters
    ----------
    sets : sequence of str
        The ``--set KEY=V1,V2,...`` arguments: one axis each.
    zips : sequence of str
        The ``--zip KEY1,KEY2,...=V1,V2,...`` arguments: one axis each, whose keys all take each value.

    Returns
    -------
    (list of Axis, list of list of str)
        The axes with more than one value (the ``--set`` ones first), and one override list per run, in
        the order of the product of all axes.

    Raises
    ------
    ValueError
        When an argument is malformed, or a key is given twice (the later values would silently win).
    """
    axes = [Axis((key,), tuple(values)) for key, values in map(split_values, sets)]
    axes += [_zip_axis(text) for text in zips]
    seen: set[str] = set()
    for key in (key for axis in axes for key in axis.keys):
        if key in seen:
            raise ValueError(f"{key} given twice: give all its values once, in one --set {key}=V1,V2,... "
                             "or one --zip")
        seen.add(key)
    swept = [axis for axis in axes if len(axis.values) > 1]
    steps = [[[f"{key}={value}" for key in axis.keys] for value in axis.values] for axis in axes]
    return swept, [[text for step in run for text in step] for run in itertools.product(*steps)]


def _swept_keys(axes: Sequence[Axis]) -> list[str]:
    """Every key of the swept axes, in order: the columns of sweep.csv that name a run."""
    return [key for axis in axes for key in axis.keys]


def refused_combination(loaded: Sequence[Scenario | ConfigError]) -> str | None:
    """Why the grid cannot run, from the first combination that is not a valid scenario (None if all are).

    Every combination is loaded as ``run`` would load it (:func:`common.scenario_file.load_scenarios`),
    so that a mistyped key, a value out of range or a combination that breaks a rule between keys is
    refused before any run, not found in the table after.

    Parameters
    ----------
    loaded : sequence of Scenario or ConfigError
        Each run's scenario, or why it is not one, from ``load_scenarios(path, runs)``.

    Returns
    -------
    str or None
        The first error (the file, the overrides, the key and the reason), with how many of the
        combinations are refused; None when every one is valid.
    """
    errors = [found for found in loaded if isinstance(found, ConfigError)]
    if not errors:
        return None
    return (f"{errors[0]} ({len(errors)} of the {len(loaded)} combinations of the sweep are not valid "
            "scenarios)")


def _ignore_sigint() -> None:
    """Pool initializer: a worker ignores Ctrl-C, which reaches the whole process group.

    The parent decides what Ctrl-C does (cancel, end the workers, write the table); a worker that took it
    itself would cut its run short and report it as an ordinary, incomplete one.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextlib.contextmanager
def _sigint_held() -> Iterator[None]:
    """Hold back SIGINT in this thread while the workers are started.

    A spawned worker inherits the blocked signal, so that a Ctrl-C during its start-up, before its
    initializer runs, neither kills it with a traceback; the parent gets the signal once this ends.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _write_run_summary(summary: dict[str, Any], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_summary(summary, out / "summary.json")


def offline_run(path: str, overrides: list[str], out: str, record: bool = False
                ) -> tuple[dict[str, Any], Trace | None]:
    """One offline run into its folder: its summary (or its error) and its trace.

    Raises KeyboardInterrupt when Ctrl-C cut the run short (only when it runs in the grid's own process:
    workers ignore SIGINT), writing no summary for it.

    Parameters
    ----------
    path : str
        The scenario file.
    overrides : list of str
        ``KEY=VALUE`` overrides.
    out : str
        The run's folder: ``summary.json``, and ``recording.mcap`` with ``record``.
    record : bool
        Also write the recording.

    Returns
    -------
    (dict, Trace or None)
        The summary, or ``{"error": ...}`` and None.
    """
    # Imported in the worker only: the parent of an offline sweep, and a real-time one, need neither the
    # simulator nor the linear algebra, which take a while to import.
    from scenarios.offline import run_offline
    from scenarios.recording.sink import McapSink
    from scenarios.stability.blas import single_threaded_blas

    try:
        scenario = load_scenario(path, overrides)
    except ConfigError as error:
        return {"error": str(error)}, None
    try:
        folder = Path(out)
        folder.mkdir(parents=True, exist_ok=True)
        # The pair of run's recordings, so that a layout made on one opens every run of the grid.
        pair = pair_from_name(scenario.name)
        sinks = [McapSink(folder / "recording.mcap", scenario, mode="offline", pair=pair)] if record else []
        try:
            # One BLAS thread per worker: with one worker per core, OpenBLAS's own threads only fight
            # over the cores for the small matrices of the exact flow (a sweep ran 1.7x faster so).
            with single_threaded_blas():
                run = run_offline(scenario, sinks=sinks, pair=pair)
        finally:
            for sink in sinks:
                sink.close()
        if run.interrupted:  # run_offline keeps a partial trace; a grid's row is a finished run or none
            raise KeyboardInterrupt
        summary = summarize(run.trace, scenario, "offline")
        _write_run_summary(summary, folder)
        return summary, run.trace
    except Exception as error:  # a failing run becomes a row, whatever it raised
        return {"error": f"{type(error).__name__}: {error}"}, None


def realtime_run(path: str, overrides: list[str], out: str) -> tuple[dict[str, Any], Trace | None]:
    """One real-time run (as ``run --mode realtime``) into its folder: its summary and its trace.

    Parameters
    ----------
    path : str
        The scenario file.
    overrides : list of str
        ``KEY=VALUE`` overrides.
    out : str
        The run's folder (recording, logs, ``summary.json``).

    Returns
    -------
    (dict, Trace or None)
        The summary, with the failure as ``error`` if one process failed, or ``{"error": ...}`` and None.

    Raises
    ------
    KeyboardInterrupt
        When Ctrl-C stopped the run.
    """
    # Imported here: an offline sweep, the usual one, needs neither the stations' transport nor MCAP.
    from scenarios.realtime import run_realtime
    from scenarios.recording.commands import realtime_run_summary
    from scenarios.recording.reader import RecordingError

    try:
        scenario = load_scenario(path, overrides)
    except ConfigError as error:
        return {"error": str(error)}, None
    run = run_realtime(Path(path), overrides, scenario, Path(out))
    if run.interrupted:
        raise KeyboardInterrupt
    try:
        recording, summary, _ = realtime_run_summary(run)
    except RecordingError as error:
        return {"error": f"{run.failure or 'no usable recording'}: {error}".splitlines()[0]}, None
    _write_run_summary(summary, Path(out))
    if run.failure:
        summary["error"] = run.failure.splitlines()[0]
    return summary, recording.trace


def run_one_realtime(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One real-time run of a sweep into its folder.

    Parameters
    ----------
    path : str
        The scenario file.
    overrides : list of str
        ``KEY=VALUE`` overrides.
    out : str
        The run's folder.

    Returns
    -------
    dict
        Its summary, with the failure as ``error`` if one process failed, or ``{"error": ...}``.
    """
    return realtime_run(path, overrides, out)[0]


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


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the runs not started and end the workers, rather than wait for the runs they are in."""
    # Python 3.11 has no public way to end a pool's workers (terminate_workers() is 3.14); _processes is
    # the pid -> Process map the pool keeps, and shutdown() drops it, so it is taken first.
    workers = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for worker in workers:
        worker.terminate()
    for worker in workers:
        worker.join(WORKER_EXIT_S)
        if worker.is_alive():
            worker.kill()


def _run_in_pool(path: Path, runs: list[list[str]], dirs: list[Path], jobs: int, run_one: RunOne,
                 results: list[dict[str, Any] | None], progress: Callable[[float], None] | None) -> None:
    """The offline runs on ``jobs`` spawned workers, each result stored into ``results`` as it comes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(runs)), mp_context=context,
                               initializer=_ignore_sigint)
    try:
        with _sigint_held():  # the workers are started by submit()
            futures = {pool.submit(run_one, str(path), overrides, str(dirs[i])): i
                       for i, overrides in enumerate(runs)}
        for done, future in enumerate(as_completed(futures), start=1):
            try:
                results[futures[future]] = future.result()
            except Exception as error:  # a worker that died (killed, out of memory) fails its run only
                results[futures[future]] = {"error": f"{type(error).__name__}: {error}"}
            if progress is not None:
                progress(done / len(runs))
    except KeyboardInterrupt:
        _stop_pool(pool)
        raise
    finally:
        pool.shutdown()  # after _stop_pool too: it then only returns


def _write_table(out: Path, swept: list[str], rows: list[dict[str, Any]]) -> None:
    with (out / "sweep.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*swept, *COLUMNS, "error"])
        writer.writeheader()
        writer.writerows(rows)


def _draws_maps(axes: Sequence[Axis]) -> bool:
    """Whether a sweep over these swept axes draws sweep.png: a map has one or two axes."""
    return 1 <= len(axes) <= 2


class GridInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a grid of runs, once the runs in progress were stopped.

    Parameters
    ----------
    results : list of dict
        Every run's result, in grid order; a run that did not finish has ``{"error": "interrupted"}``.
    """

    def __init__(self, results: list[dict[str, Any]]) -> None:
        super().__init__("runs interrupted")
        self.results = results


def run_grid(
    path: Path,
    runs: list[list[str]],
    dirs: list[Path],
    jobs: int,
    run_one: RunOne,
    parallel: bool,
    progress: Callable[[float], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every override list into its own folder, on a pool of workers or one after another.

    Parameters
    ----------
    path : Path
        The base scenario.
    runs : list of list of str
        One list of ``KEY=VALUE`` overrides per run.
    dirs : list of Path
        Each run's folder. A ``summary.json`` already there is removed first, so that none from an
        earlier grid passes for this one's should this one be interrupted.
    jobs : int
        Worker processes, when ``parallel``.
    run_one : callable
        How to make one run, ``run_one(path, overrides, folder) -> summary or {"error": ...}``; with
        ``parallel`` a module-level function (the workers are spawned).
    parallel : bool
        Run on ``jobs`` workers (offline runs); else one at a time in this process (real-time runs,
        which must not share the cores).
    progress : callable, optional
        Called with the fraction of runs done.

    Returns
    -------
    list of dict
        Each run's result, in grid order.

    Raises
    ------
    GridInterrupted
        On Ctrl-C, with the results so far.
    """
    for folder in dirs:
        (folder / "summary.json").unlink(missing_ok=True)
    results: list[dict[str, Any] | None] = [None] * len(runs)
    try:
        if parallel and jobs > 1 and len(runs) > 1:
            _run_in_pool(path, runs, dirs, jobs, run_one, results, progress)
        else:
            for i, overrides in enumerate(runs):
                results[i] = run_one(str(path), overrides, str(dirs[i]))
                if progress is not None:
                    progress((i + 1) / len(runs))
    except KeyboardInterrupt:
        raise GridInterrupted(_so_far(results, dirs)) from None
    return [result or {} for result in results]


def _so_far(results: list[dict[str, Any] | None], dirs: list[Path]) -> list[dict[str, Any]]:
    """The results of a grid that Ctrl-C stopped: a run not reported finished or was interrupted."""
    # Under teleop-scenario further Ctrl-Cs no longer raise (runtime.signals.interrupt_once).
    for i, result in enumerate(results):
        if result is None:
            results[i] = _finished_summary(dirs[i]) or {"error": INTERRUPTED}
            partial_path(dirs[i] / "summary.json").unlink(missing_ok=True)
    return [result or {} for result in results]


def _in_batches(path: Path, runs: list[list[str]], out: Path, dirs: list[Path], jobs: int,
                progress: Callable[[float], None] | None, record: bool, scheduler: str | None,
                loaded: Sequence[Scenario | ConfigError] | None) -> list[dict[str, Any]]:
    """A sweep's offline runs in the batch engine; on Ctrl-C, GridInterrupted with what finished."""
    from scenarios.batch.grid import run_grid as run_batches  # the batch engine: numba, numpy

    for folder in dirs:
        (folder / "summary.json").unlink(missing_ok=True)
    results: list[dict[str, Any] | None] = [None] * len(runs)
    try:
        run_batches(path, runs, out, jobs, results, progress, record=record, scheduler=scheduler,
                    loaded=loaded)
    except KeyboardInterrupt:
        raise GridInterrupted(_so_far(results, dirs)) from None
    return [result or {} for result in results]


def run_sweep(
    path: Path,
    sets: Sequence[str],
    out: Path,
    jobs: int,
    progress: Callable[[float], None] | None = None,
    run_one: RunOne | None = None,
    zips: Sequence[str] = (),
    record: bool = False,
    scheduler: str | None = None,
    loaded: Sequence[Scenario | ConfigError] | None = None,
) -> list[dict[str, Any]]:
    """Run the whole grid and write sweep.csv (and sweep.png for one or two swept axes).

    A combination that is not a valid scenario becomes a row with its error here; ``teleop-scenario
    sweep`` refuses such a grid before it starts (:func:`refused_combination`).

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
    zips : sequence of str
        The ``--zip`` arguments (keys that take each value together).
    record : bool
        Offline: also write each run's ``recording.mcap``.
    scheduler : str, optional
        Offline: a Dask scheduler's address, to run the batches on its cluster.
    loaded : sequence of Scenario or ConfigError, optional
        Offline: every combination of the grid, in order, as :func:`common.scenario_file.load_scenarios`
        loaded them (the command has, to refuse a bad one), so that they are not loaded again.

    Returns
    -------
    list of dict
        The rows of sweep.csv, in grid order.

    Raises
    ------
    SweepInterrupted
        On Ctrl-C, once the runs in progress are stopped and sweep.csv is written (without sweep.png,
        which takes too long to draw for a prompt exit).
    SchedulerError
        When the scheduler cannot be reached or used.
    """
    axes, runs = grid(sets, zips)
    swept = _swept_keys(axes)
    out.mkdir(parents=True, exist_ok=True)
    # What DIR holds from an earlier sweep must not pass for this one's, should this one be interrupted.
    (out / "sweep.png").unlink(missing_ok=True)
    dirs = [out / "runs" / str(i) for i in range(len(runs))]
    try:
        if run_one is None:
            results = _in_batches(path, runs, out, dirs, jobs, progress, record, scheduler, loaded)
        else:
            results = run_grid(path, runs, dirs, jobs, run_one, False, progress)
    except GridInterrupted as stopped:
        rows = [_row(overrides, swept, result)
                for overrides, result in zip(runs, stopped.results, strict=True)]
        _write_table(out, swept, rows)
        raise SweepInterrupted(rows) from None
    rows = [_row(overrides, swept, result) for overrides, result in zip(runs, results, strict=True)]
    _write_table(out, swept, rows)
    if _draws_maps(axes):
        from scenarios.report.sweep_plot import write_heatmaps  # matplotlib: only a sweep that draws

        write_heatmaps(rows, [(axis.keys[0], axis.label) for axis in axes], out / "sweep.png")
    return rows


def default_jobs() -> int:
    """Worker processes by default: one per core.

    Returns
    -------
    int
        ``os.cpu_count()``, at least 1.
    """
    return max(1, os.cpu_count() or 1)


def check_out(out: Path) -> str | None:
    """Why ``--out`` cannot hold the runs (None when it can): checked before any run, not after them.

    Parameters
    ----------
    out : Path
        The output directory; it is created.

    Returns
    -------
    str or None
        The reason, for :func:`runtime.bad_input.bad_input`.
    """
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a directory"
    try:
        out.mkdir(parents=True, exist_ok=True)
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
    if not args.set and not args.zip:
        return bad_input(PROG, "nothing to sweep: give at least one --set KEY=V1,V2,... or --zip "
                               "KEY1,KEY2=V1,V2,...")
    try:
        axes, runs = grid(args.set, args.zip)
        load_scenario(args.file)
    except (ValueError, ConfigError) as error:
        return bad_input(PROG, str(error))
    loaded = load_scenarios(args.file, runs)
    refused = refused_combination(loaded)
    if refused:
        return bad_input(PROG, refused)
    out = Path(args.out)
    problem = check_out(out)
    if problem:
        return bad_input(PROG, problem)
    mode = args.mode or "offline"
    over = " × ".join(axis.label for axis in axes) or "no key"
    if not args.quiet:
        why = f"--mode {mode}" if args.mode else "sweep's default; --mode realtime runs real processes"
        print(f"sweep of {len(runs)} {mode} runs over {over} ({why})", flush=True)
    if args.scheduler is not None and mode == "realtime":
        return bad_input(PROG, "--scheduler runs offline sweeps; a realtime sweep runs on this machine")
    if args.scheduler is not None:
        from scenarios.batch.grid import scheduler_problem

        problem = scheduler_problem(args.scheduler)
        if problem:
            return bad_input(PROG, problem)
    progress = Progress(f"sweep of {len(runs)} {mode} runs", enabled=not args.quiet)
    run_one = run_one_realtime if mode == "realtime" else None
    if run_one is None:
        import scenarios.batch.grid  # noqa: F401 (the engine, imported before the freeze below)

        if args.scheduler is None:  # a cluster's workers compile, or load, their own
            note_compiling(not args.quiet, [s for s in loaded if isinstance(s, Scenario)])
    # Every object of the modules lives until the process ends: frozen, they are not walked again by
    # the collections of the run (the oldest generation's took 0.1 s of an offline sweep, 0.03 s frozen).
    gc.freeze()
    swept = _swept_keys(axes)
    try:
        rows = run_sweep(Path(args.file), args.set, out, args.jobs, progress=progress, run_one=run_one,
                         zips=args.zip, record=args.record, scheduler=args.scheduler,
                         loaded=loaded)
    except SweepInterrupted as interrupted:
        progress.finish()
        stopped = sum(1 for row in interrupted.rows if row["error"] == INTERRUPTED)
        print(f"{PROG}: interrupted; wrote {out / 'sweep.csv'} with the "
              f"{len(interrupted.rows) - stopped} of {len(interrupted.rows)} runs that finished, the other "
              f"{stopped} marked interrupted" + (" (no sweep.png)" if _draws_maps(axes) else "")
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
              + (f" and {out / 'sweep.png'}" if _draws_maps(axes) else ""))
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
                    "fixed override), --zip KEY1,KEY2=V1,V2,... sweeps keys together; the grid is the "
                    "product of the axes. Every combination is checked before any run. Writes "
                    "DIR/sweep.csv, and DIR/sweep.png for one or two swept axes.",
    )
    sweep.add_argument("file", metavar="FILE", help="the base scenario (TOML)")
    sweep.add_argument("--set", metavar="KEY=V1,V2,...", action="append", default=[],
                       help="a key and the values to sweep it over (repeatable)")
    sweep.add_argument("--zip", metavar="KEY1,KEY2,...=V1,V2,...", action="append", default=[],
                       help="keys that all take each of the values together, as one axis of the grid, e.g. "
                            "link.master_to_slave.delay_ms,link.slave_to_master.delay_ms=0,20,50 "
                            "(repeatable)")
    sweep.add_argument("--jobs", type=int, default=default_jobs(), metavar="N",
                       help=f"threads for offline batches (default: one per core, {default_jobs()})")
    sweep.add_argument("--record", action="store_true",
                       help="offline: also write each run's recording, DIR/runs/<i>/recording.mcap")
    sweep.add_argument("--scheduler", metavar="ADDRESS",
                       help="offline: run the batches on a Dask cluster (tcp://HOST:PORT of a 'dask "
                            "scheduler'; its workers need this package: pip install '.[cluster]')")
    sweep.add_argument("--mode", choices=("offline", "realtime"),
                       help="offline (the default; --jobs runs in parallel) or realtime (real processes, as "
                            "run --mode realtime, one run at a time so that runs do not share the cores; "
                            "each run's recording and logs stay in DIR/runs/<i>/)")
    sweep.add_argument("--out", required=True, metavar="DIR", help="output directory")
    sweep.add_argument("--quiet", action="store_true", help="print nothing but errors")
    sweep.set_defaults(handler=command_sweep)
