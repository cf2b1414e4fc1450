"""``teleop-scenario compare FILE``: every method at every slave mass, the scenario otherwise unchanged.

One run per (``controller.method``, ``plant.slave_mass_kg``) pair, each into its own folder
``DIR/<method>_<mass>kg/`` (``summary.json`` and ``recording.mcap``, which ``teleop-scenario report``
draws), offline on a pool of workers (:func:`scenarios.sweeps.run_grid`) or in real time one after
another. Results: ``DIR/compare.csv`` (one row per run: the method, the mass, every figure of its
summary, and the spectral radius of its linearised loop), ``DIR/compare.md`` (the same as readable
tables, one per mass) and ``DIR/compare.png`` (per mass: positions, and each method's estimate against
the true force; and every run's estimate error against its tracking error).

Exit codes: 0 when every run ran and was stable, 1 otherwise, 2 on bad input (an unknown method, a mass
outside ``controller.mass_range_kg``, a ``--set`` of a key that compare sets itself), 130 on Ctrl-C
(the tables are written with the runs that finished).
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, get_args

import numpy as np

from common.config import SAMPLED_METHODS, Method
from common.scenario_file import ConfigError, load_scenario
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from scenarios.prog import PROG
from scenarios.progress import Progress
from scenarios.report.trace import Trace
from scenarios.sweeps import (
    INTERRUPTED,
    GridInterrupted,
    check_out,
    default_jobs,
    offline_run,
    realtime_run,
    run_grid,
)

#: Every method, in the order the tables list them.
METHODS: tuple[str, ...] = get_args(Method)
#: The masses compared by default: the ends and the centre of the paper's range.
DEFAULT_MASSES_KG = (0.1, 1.0, 10.0)
#: The keys compare sets for each run; a --set may not set them too.
OWN_KEYS = ("controller.method", "plant.slave_mass_kg")
#: The columns of compare.csv that come before the summary's figures, and the last ones.
LEADING = ("method", "slave_mass_kg")
TRAILING = ("linear_spectral_radius", "linear_time_constant_s", "error")
#: The key of a run's result that carries its signals for compare.png (not a column).
SERIES = "series"
#: Samples per signal kept for compare.png.
SERIES_POINTS = 2000
#: The signals kept for compare.png.
SERIES_SIGNALS = ("time_s", "reference_m", "master_position_m", "slave_position_m", "environment_force_N",
                  "held_estimate_N")


def parse_list(text: str, option: str) -> list[str]:
    """Split a comma-separated option value, refusing empty and repeated items.

    Parameters
    ----------
    text : str
        The value, e.g. ``switching,dob``.
    option : str
        The option's name, for the message.

    Returns
    -------
    list of str
        The items, in order.

    Raises
    ------
    ValueError
        When an item is empty or given twice.
    """
    items = [item.strip() for item in text.split(",")]
    if any(not item for item in items):
        raise ValueError(f"{option} {text!r}: empty item in the list")
    for item in items:
        if items.count(item) > 1:
            raise ValueError(f"{option} {text!r}: {item} is given twice")
    return items


def run_folder(method: str, mass_kg: float) -> str:
    """The folder name of one run, e.g. ``cruise_0.1kg``.

    Parameters
    ----------
    method : str
        The method.
    mass_kg : float
        The slave's mass.

    Returns
    -------
    str
        ``<method>_<mass>kg``.
    """
    return f"{method}_{mass_kg:g}kg"


def _series(trace: Trace) -> dict[str, list[float]]:
    """The signals compare.png draws, thinned to :data:`SERIES_POINTS` samples."""
    keep = np.unique(np.linspace(0, len(trace) - 1, min(len(trace), SERIES_POINTS)).round().astype(int))
    return {name: getattr(trace, name)[keep].tolist() for name in SERIES_SIGNALS}


def _with_series(result: tuple[dict[str, Any], Trace | None]) -> dict[str, Any]:
    summary, trace = result
    if trace is not None and len(trace):
        summary[SERIES] = _series(trace)
    return summary


def _compare_offline(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One offline run of a comparison in a worker: its summary and signals, with its recording written."""
    return _with_series(offline_run(path, overrides, out, record=True))


def _compare_realtime(path: str, overrides: list[str], out: str) -> dict[str, Any]:
    """One real-time run of a comparison: its summary and signals."""
    return _with_series(realtime_run(path, overrides, out))


def _flat(summary: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """The summary's figures with nested tables flattened to dotted keys (``link.master_to_slave.sent``)."""
    flat: dict[str, Any] = {}
    for key, value in summary.items():
        if key == SERIES:
            continue
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _linear_stability(path: Path, overrides: list[str]) -> tuple[float, float]:
    """The linearised loop's spectral radius per period of its law, and ``period / -ln rho`` (< 0: grows).

    NaN for both when the loop is not linear (friction, a compensated method): no linearisation of it
    is made.
    """
    from scenarios.stability.blas import single_threaded_blas
    from scenarios.stability.loop import LinearLoop, nonlinear_setting

    scenario = load_scenario(path, overrides)
    if nonlinear_setting(scenario):
        return math.nan, math.nan
    with single_threaded_blas():
        loop = LinearLoop(scenario)
    rho, period_s = loop.spectral_radius, loop.period_ticks * scenario.tick_s
    return rho, (-period_s / math.log(rho) if 0.0 < rho != 1.0 else math.inf)


def run_compare(
    path: Path,
    methods: Sequence[str],
    masses_kg: Sequence[float],
    sets: Sequence[str],
    out: Path,
    jobs: int,
    mode: str = "offline",
    progress: Callable[[float], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every method at every mass, and write compare.csv, compare.md and compare.png.

    Parameters
    ----------
    path : Path
        The scenario.
    methods : sequence of str
        The methods (``controller.method`` values).
    masses_kg : sequence of float
        The slave masses, inside the scenario's ``controller.mass_range_kg``.
    sets : sequence of str
        ``KEY=VALUE`` overrides applied to every run.
    out : Path
        The output directory.
    jobs : int
        Worker processes for offline runs.
    mode : str
        ``"offline"`` or ``"realtime"``.
    progress : callable, optional
        Called with the fraction of runs done.

    Returns
    -------
    list of dict
        One row per run (as in compare.csv, plus the run's signals under ``series``), methods first.

    Raises
    ------
    CompareInterrupted
        On Ctrl-C, once the tables are written with the runs that finished (compare.png is not drawn).
    """
    pairs = [(method, mass) for method in methods for mass in masses_kg]
    runs = [run_overrides(sets, method, mass) for method, mass in pairs]
    dirs = [out / run_folder(method, mass) for method, mass in pairs]
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.png").unlink(missing_ok=True)
    run_one = _compare_realtime if mode == "realtime" else _compare_offline
    try:
        results = run_grid(path, runs, dirs, jobs, run_one, mode == "offline", progress)
        interrupted = None
    except GridInterrupted as stopped:
        results, interrupted = stopped.results, stopped
    rows = []
    for (method, mass), overrides, result in zip(pairs, runs, results, strict=True):
        row = {"method": method, "slave_mass_kg": mass, **_flat(result)}
        row["linear_spectral_radius"], row["linear_time_constant_s"] = _linear_stability(path, overrides)
        row["error"] = result.get("error", "")
        row[SERIES] = result.get(SERIES)
        rows.append(row)
    _write_csv(out / "compare.csv", rows)
    _write_markdown(out / "compare.md", rows, load_scenario(path, sets).name, sets, mode)
    if interrupted is not None:
        raise CompareInterrupted(rows) from None
    from scenarios.report.compare_plot import write_comparison  # matplotlib: only once the runs are done

    write_comparison(rows, out / "compare.png")
    return rows


class CompareInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped the comparison; compare.csv and compare.md hold the runs that finished.

    Parameters
    ----------
    rows : list of dict
        The rows written; the runs that did not finish have ``error`` ``"interrupted"``.
    """

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        super().__init__("compare interrupted")
        self.rows = rows


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    figures: dict[str, None] = {}
    for row in rows:
        figures.update(dict.fromkeys(k for k in row if k not in (*LEADING, *TRAILING, SERIES)))
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=[*LEADING, *figures, *TRAILING], extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def _number(value: Any, digits: int = 4) -> str:
    """A figure for a table: ``-`` when missing, ``inf`` when not finite."""
    if value is None or value == "":
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    value = float(value)
    return f"{value:.{digits}g}" if math.isfinite(value) else "inf"


def _mode(time_constant_s: float) -> str:
    """The slowest mode in words: how fast it decays, or that it grows."""
    if math.isnan(time_constant_s):
        return "not linear"
    if not math.isfinite(time_constant_s):
        return "neither decays nor grows"
    if time_constant_s < 0:
        return f"GROWS e-fold in {-time_constant_s:.3g} s"
    return f"decays in {time_constant_s:.3g} s"


def _ok(row: dict[str, Any]) -> bool:
    """Whether a run finished, stable, with finite figures."""
    return not row["error"] and row.get("stable") is True and math.isfinite(float(row["tracking_rmse_m"]))


def _write_markdown(path: Path, rows: list[dict[str, Any]], name: str, sets: Sequence[str],
                    mode: str) -> None:
    masses = list(dict.fromkeys(row["slave_mass_kg"] for row in rows))
    lines = [f"# compare: {name} ({mode})", "",
             "Each method at each slave mass, the scenario otherwise unchanged"
             + (f" (with {', '.join(sets)})" if sets else "") + ". Errors are RMS over the tick grid; "
             "`slowest mode` is the time constant of the linearised loop's slowest mode (`not linear` with "
             "friction or a compensated method; the operator's "
             "own is about 1 s), which tells a growing loop whose run is too short to leave the position "
             "bound; `x best` is the tracking RMSE over the best stable run's at that mass.", ""]
    best: dict[float, float] = {}
    for mass in masses:
        stable = [float(r["tracking_rmse_m"]) for r in rows if r["slave_mass_kg"] == mass and _ok(r)]
        best[mass] = min(stable) if stable else math.nan
        lines += [f"## m_S = {mass:g} kg", "", "| method | stable | slowest mode | tracking RMSE [m] | "
                  "x best | estimate RMSE [N] | displayed RMSE [N] |", "|" + " --- |" * 7]
        for row in (r for r in rows if r["slave_mass_kg"] == mass):
            if row["error"]:
                lines.append(f"| {row['method']} | {row['error']} | | | | | |")
                continue
            ratio = float(row["tracking_rmse_m"]) / best[mass] if _ok(row) and best[mass] > 0 else math.nan
            cells = [row["method"], _number(row.get("stable")), _mode(row["linear_time_constant_s"]),
                     _number(row["tracking_rmse_m"]), _number(ratio, 3), _number(row["estimate_rmse_N"]),
                     _number(row["displayed_rmse_N"])]
            lines.append(f"| {' | '.join(cells)} |")
        lines.append("")
    lines += ["## Over all masses", "",
              "| method | stable at every mass | worst estimate RMSE [N] | worst x best |",
              "| --- | --- | --- | --- |"]
    for method in dict.fromkeys(row["method"] for row in rows):
        own = [r for r in rows if r["method"] == method]
        # A loop that is not linear is judged by its runs alone.
        every = all(_ok(r) and not float(r["linear_spectral_radius"]) >= 1.0 for r in own)
        estimate = max((float(r["estimate_rmse_N"]) if _ok(r) else math.inf) for r in own)
        ratio = max((float(r["tracking_rmse_m"]) / best[r["slave_mass_kg"]] if _ok(r) else math.inf)
                    for r in own)
        lines.append(f"| {method} | {_number(every)} | {_number(estimate)} | {_number(ratio, 3)} |")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _check(args: argparse.Namespace) -> tuple[list[str], list[float]] | str:
    """The methods and masses, or why the command line cannot be run (every run checked before any)."""
    if args.jobs < 1:
        return f"--jobs must be at least 1, not {args.jobs}"
    try:
        methods = parse_list(args.methods, "--methods") if args.methods is not None else None
        masses_text = parse_list(args.masses, "--masses")
    except ValueError as error:
        return str(error)
    if methods is None:
        try:
            sampled = load_scenario(args.file, args.set).drive.kind == "sampled"
        except ConfigError as error:
            return str(error)
        methods = [m for m in METHODS if sampled or m not in SAMPLED_METHODS]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        return (f"--methods: controller.method: unknown method {unknown[0]!r}; the methods are "
                f"{', '.join(METHODS)}")
    masses = []
    for text in masses_text:
        try:
            mass = float(text)
        except ValueError:
            return f"--masses: plant.slave_mass_kg: {text!r} is not a number of kilograms"
        if not (math.isfinite(mass) and mass > 0):
            return f"--masses: plant.slave_mass_kg: {text!r} must be a positive number of kilograms"
        if mass in masses:
            return f"--masses {args.masses!r}: {text} is given twice"
        masses.append(mass)
    for text in args.set:
        key = text.partition("=")[0].strip()
        if key in OWN_KEYS:
            return f"--set {text}: {key} is what compare varies; give it with --methods or --masses"
    try:
        check_runs(Path(args.file), methods, masses, args.set)
    except ConfigError as error:
        return str(error)
    return methods, masses


def run_overrides(sets: Sequence[str], method: str, mass_kg: float) -> list[str]:
    """The overrides of one run of a comparison: ``sets``, then its method and its slave mass."""
    return [*sets, f"controller.method={method}", f"plant.slave_mass_kg={mass_kg!r}"]


def check_runs(path: Path, methods: Sequence[str], masses_kg: Sequence[float], sets: Sequence[str]) -> None:
    """Load every run of a comparison as a scenario, before any runs.

    Parameters
    ----------
    path : Path
        The scenario.
    methods : sequence of str
        The methods.
    masses_kg : sequence of float
        The slave masses.
    sets : sequence of str
        ``KEY=VALUE`` overrides of every run.

    Raises
    ------
    ConfigError
        For the first run that is not a valid scenario.
    """
    for method in methods:
        for mass in masses_kg:
            load_scenario(path, run_overrides(sets, method, mass))


def command_compare(args: argparse.Namespace) -> int:
    """Run ``teleop-scenario compare``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when every run ran and was stable, 1 when one was not or failed, 2 on bad input, 130 when
        interrupted (compare.csv and compare.md are written all the same).
    """
    checked = _check(args)
    if isinstance(checked, str):
        return bad_input(PROG, checked)
    methods, masses = checked
    scenario = load_scenario(args.file, args.set)
    out = Path(args.out) if args.out else Path("runs") / f"{scenario.name}_compare"
    problem = check_out(out)
    if problem:
        return bad_input(PROG, problem)
    count = len(methods) * len(masses)
    progress = Progress(f"compare of {count} {args.mode} runs", enabled=not args.quiet)
    try:
        rows = run_compare(Path(args.file), methods, masses, args.set, out, args.jobs, args.mode, progress)
    except CompareInterrupted as interrupted:
        progress.finish()
        stopped = sum(1 for row in interrupted.rows if row["error"] == INTERRUPTED)
        print(f"{PROG}: interrupted; wrote {out / 'compare.csv'} and {out / 'compare.md'} with the "
              f"{count - stopped} of {count} runs that finished, the other {stopped} marked interrupted "
              "(no compare.png)", file=sys.stderr)
        return EXIT_INTERRUPTED
    except KeyboardInterrupt:  # before the first run, or while compare.png is drawn
        progress.finish()
        print(f"{PROG}: interrupted; what was written so far is in {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    progress.finish()
    failed = [row for row in rows if row["error"]]
    unstable = [row for row in rows if not row["error"] and row.get("stable") is not True]
    if not args.quiet:
        print(f"{scenario.name}: {len(methods)} methods at {len(masses)} slave masses ({args.mode})")
        for row in rows:
            state = row["error"] or ("stable" if row.get("stable") is True else "UNSTABLE")
            figures = (f"tracking {_number(row.get('tracking_rmse_m'))} m, "
                       f"estimate {_number(row.get('estimate_rmse_N'))} N, "
                       f"displayed {_number(row.get('displayed_rmse_N'))} N, "
                       f"slowest mode {_mode(row['linear_time_constant_s'])}")
            print(f"  {row['method']:13s} {row['slave_mass_kg']:6g} kg: {state}; {figures}")
        written = ", ".join(str(out / name) for name in ("compare.csv", "compare.md", "compare.png"))
        print(f"{count} runs: {count - len(failed) - len(unstable)} stable, {len(unstable)} unstable, "
              f"{len(failed)} failed; wrote {written}")
    return EXIT_FAILED if failed or unstable else EXIT_OK


def add_compare_parser(verbs: argparse._SubParsersAction) -> None:
    """Register ``teleop-scenario compare``.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command registry of ``teleop-scenario``.
    """
    compare = verbs.add_parser(
        "compare", help="every method at every slave mass, in one table and one figure",
        description="Run the scenario once per controller.method and slave mass, the scenario otherwise "
                    "unchanged (--set applies to every run). Writes DIR/compare.csv, DIR/compare.md, "
                    "DIR/compare.png and each run's folder DIR/<method>_<mass>kg/.",
    )
    compare.add_argument("file", metavar="FILE", help="the scenario (TOML)")
    compare.add_argument("--methods", default=None, metavar="A,B,...",
                         help=f"the methods (default: every one the drive runs, {','.join(METHODS)}; "
                              f"{','.join(SAMPLED_METHODS)} on a sampled drive only)")
    masses = ",".join(f"{m:g}" for m in DEFAULT_MASSES_KG)
    compare.add_argument("--masses", default=masses, metavar="M1,M2,...",
                         help=f"slave masses in kg, inside controller.mass_range_kg (default: {masses})")
    compare.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                         help="override a key for every run, as for run (repeatable)")
    compare.add_argument("--out", metavar="DIR",
                         help="output directory (default: runs/<scenario name>_compare)")
    compare.add_argument("--jobs", type=int, default=default_jobs(), metavar="N",
                         help=f"worker processes for offline runs (default: one per core, {default_jobs()})")
    compare.add_argument("--mode", choices=("offline", "realtime"), default="offline",
                         help="offline (default; --jobs runs in parallel) or realtime (real processes, one "
                              "run at a time, as run --mode realtime)")
    compare.add_argument("--quiet", action="store_true", help="print nothing but errors")
    compare.set_defaults(handler=command_compare)
