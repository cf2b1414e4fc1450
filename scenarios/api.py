"""The Python API: load a scenario, run it, sweep it, compare the methods, certify it, read and plot runs.

The names here are the project's public interface for scripts and notebooks (``from scenarios import
load_scenario, run``); they are also in ``docs/api.md``, which ``python -m scenarios.api_docs`` writes
from these docstrings. They do what the ``teleop-scenario`` commands do, through the same code: the same
validation and messages, the same engines, the same files when an output folder is given.

Examples
--------
The paper's example at three slave masses, offline, with its slave position against time:

>>> from scenarios import load_scenario, run
>>> for mass_kg in (0.1, 1.0, 10.0):
...     scenario = load_scenario("scenarios/paper_example.toml",
...                              {"plant.slave_mass_kg": mass_kg, "duration_s": 2})
...     result = run(scenario)
...     print(mass_kg, result.summary.tracking_rmse_m, result.trace.slave_position_m[-1])
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenarios, scenario_from_text, scenario_toml, toml_value
from common.scenario_file import load_scenario as _load_file
from scenarios.recording.reader import Recording, RecordingError
from scenarios.recording.reader import read_recording as _read_recording
from scenarios.recording.salvage import Salvaged
from scenarios.recording.salvage import salvage as _salvage
from scenarios.report.summary import summarize, write_summary
from scenarios.report.trace import Trace

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "Certificate",
    "CompareResult",
    "Recording",
    "RecordingError",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "Summary",
    "SweepResult",
    "Trace",
    "certify",
    "compare",
    "load_scenario",
    "plot_report",
    "read_recording",
    "run",
    "salvage",
    "sweep",
]

#: The one exception for a scenario that cannot be used: ``source`` (the file, or the text, and the
#: overrides), ``key`` (dotted) and ``reason``, as the commands print them.
ScenarioError = ConfigError

#: What a scenario file of a run's folder is called: the scenario as it ran.
SCENARIO_FILE = "scenario.toml"


def _overrides(overrides: Mapping[str, Any] | Sequence[str] | None) -> list[str]:
    """``KEY=VALUE`` strings from a mapping of dotted keys to values (or such strings already)."""
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        return [f"{key}={toml_value(value)}" for key, value in overrides.items()]
    if isinstance(overrides, str):
        raise TypeError("overrides: give a mapping {'controller.K2': 5} or a list of 'KEY=VALUE' strings")
    return list(overrides)


def load_scenario(source: str | Path | Scenario,
                  overrides: Mapping[str, Any] | Sequence[str] | None = None) -> Scenario:
    """Load and validate a scenario, as ``teleop-scenario run FILE --set KEY=VALUE`` does.

    Parameters
    ----------
    source : str, Path or Scenario
        A scenario file; or the text of one (a string with a newline or an ``=`` in it that names no
        file; named ``scenario`` unless it says ``name = ...``); or a scenario, to override.
    overrides : mapping or sequence of str, optional
        Dotted keys and their values, ``{"controller.K2": 5, "link.master_to_slave.delay_ms": 20}``,
        applied in order; or ``"KEY=VALUE"`` strings as ``--set`` takes them.

    Returns
    -------
    Scenario
        The validated scenario (a frozen msgspec struct: ``scenario.controller.K2``).

    Raises
    ------
    ScenarioError
        With the file, the key and the reason, as the commands print it.

    Examples
    --------
    >>> scenario = load_scenario("scenarios/paper_example.toml", {"controller.K2": 5})
    >>> scenario.controller.K2
    5.0
    """
    texts = _overrides(overrides)
    if isinstance(source, Scenario):
        return scenario_from_text(scenario_toml(source), texts, source=f"scenario {source.name!r}")
    text = str(source)
    if isinstance(source, str) and ("\n" in text or "=" in text) and not _is_file(text):
        return scenario_from_text(text, texts, default_name="scenario")
    return _load_file(Path(source), texts)


def _is_file(text: str) -> bool:
    """Whether a string names an existing file (a long TOML text names none, and may be too long to ask)."""
    try:
        return Path(text).is_file()
    except OSError:
        return False


@dataclasses.dataclass(frozen=True)
class Summary:
    """A run's summary: the keys of ``summary.json`` (see docs/commands.md), typed.

    Figures that are not finite (no sample, a diverged run) are NaN here and null in ``summary.json``;
    ``link`` and ``safety`` are the nested tables of the file.
    """

    scenario: str
    mode: str
    duration_s: float
    rate_hz: float
    seed: int
    stable: bool
    completed: bool
    samples: int
    master_restarts: int
    diverged_at_s: float | None
    ticks: int
    method: str
    feedback: str
    master_mass_kg: float
    slave_mass_kg: float
    tracking_rmse_m: float
    tracking_max_abs_m: float
    final_master_position_m: float
    final_slave_position_m: float
    estimate_rmse_N: float
    estimate_max_abs_N: float
    displayed_rmse_N: float
    displayed_max_abs_N: float
    final_environment_force_N: float
    final_held_estimate_N: float
    final_displayed_force_N: float
    safety: dict[str, dict[str, Any]]
    link: dict[str, dict[str, Any]]
    interrupted: bool = False
    failure: str | None = None

    @classmethod
    def of(cls, summary: Mapping[str, Any]) -> Summary:
        """The typed form of a summary dictionary (as ``summary.json`` holds it).

        Parameters
        ----------
        summary : mapping
            The summary's keys (unknown keys are refused, so that a new key cannot go unnoticed).

        Returns
        -------
        Summary
            The same figures.
        """
        return cls(**summary)

    def as_dict(self) -> dict[str, Any]:
        """The summary as ``summary.json`` holds it.

        Returns
        -------
        dict
            Every key (``failure`` only for a real-time run, as in the file).
        """
        document = dataclasses.asdict(self)
        if self.mode != "realtime":
            document.pop("failure")
        return document


@dataclasses.dataclass(frozen=True)
class RunResult:
    """What :func:`run` returns.

    Attributes
    ----------
    scenario : Scenario
        The scenario that ran.
    summary : Summary
        Its figures.
    trace : Trace
        Its signals as numpy arrays on the master's tick grid: ``time_s``, ``reference_m``,
        ``master_position_m``, ``slave_position_m``, ``master_velocity_m_per_s``,
        ``slave_velocity_m_per_s``, ``environment_force_N``, ``held_estimate_N``, ``displayed_force_N``,
        ``phase``; each station's state changes in ``stations[name].changes``.
    recording : Path or None
        The recording, when the run wrote one (``out`` given, or real time): for a real-time run whose
        recorder died, the file salvaged with the stations' journals (``salvaged.mcap``), which the summary
        is of.
    out : Path or None
        The folder of the run's files.
    """

    scenario: Scenario
    summary: Summary
    trace: Trace
    recording: Path | None
    out: Path | None


def _folder(out: str | Path | None, prefix: str) -> Path:
    """The output folder (made), or a new temporary one."""
    if out is None:
        return Path(tempfile.mkdtemp(prefix=f"teleop-{prefix}-"))
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _scenario_file(scenario: Scenario, folder: Path) -> Path:
    """Write the scenario into the folder as a scenario file, for the processes and grids that read one."""
    path = folder / SCENARIO_FILE
    path.write_text(scenario_toml(scenario), encoding="utf-8")
    return path


def run(scenario: Scenario, mode: str = "offline", out: str | Path | None = None,
        report: bool = False, phase_lock: bool = False) -> RunResult:
    """Run a scenario, as ``teleop-scenario run`` does.

    Parameters
    ----------
    scenario : Scenario
        From :func:`load_scenario`.
    mode : str
        ``"offline"`` (the deterministic simulation in this process, through the batch engine where it
        applies) or ``"realtime"`` (the stations, the link emulator and the recorder as processes on
        loopback, for as long as the scenario lasts).
    out : str or Path, optional
        A folder for ``recording.mcap``, ``summary.json`` and ``scenario.toml`` (and ``report.png`` with
        ``report``). Offline without it, nothing is written; a real-time run always records, into a new
        temporary folder by default.
    report : bool
        Also draw ``report.png`` (needs ``out``).
    phase_lock : bool
        Real time only: lock the slave's ticks to the master's arrivals (``run --phase-lock``).

    Returns
    -------
    RunResult
        The summary, the trace and where the files are.

    Raises
    ------
    ValueError
        For an unknown mode, ``report`` without ``out``, or ``phase_lock`` offline.
    RecordingError
        When a real-time run left no usable recording.
    OSError
        When the recording cannot be written (:class:`scenarios.recorded_run.RecordingWriteError`:
        what reached the file stays readable).
    KeyboardInterrupt
        On Ctrl-C, once what ran is written to ``out``.
    """
    if mode not in ("offline", "realtime"):
        raise ValueError(f"mode {mode!r}: the modes are 'offline' and 'realtime'")
    if report and out is None:
        raise ValueError("report=True draws report.png into out: give out")
    if phase_lock and mode != "realtime":
        raise ValueError("phase_lock=True locks the slave's clock of a real-time run: give mode='realtime'")
    from runtime.pair import pair_from_name

    pair = pair_from_name(scenario.name)
    # A real-time run always has a folder: its processes read the scenario file in it.
    folder = _folder(out, "run") if out is not None or mode == "realtime" else None
    scenario_file = None if folder is None else _scenario_file(scenario, folder)
    if mode == "realtime":
        from scenarios.realtime import PHASE_LOCKED, run_realtime
        from scenarios.recording.commands import realtime_run_summary

        done = run_realtime(scenario_file, [], scenario, folder, pair=pair,
                            station_args=PHASE_LOCKED if phase_lock else None)
        recording, summary, _ = realtime_run_summary(done)
        trace, interrupted, path = recording.trace, done.interrupted, recording.path
    else:
        from scenarios.recorded_run import recorded_offline_run

        offline = recorded_offline_run(scenario, None if folder is None else folder / "recording.mcap", pair)
        trace, summary, interrupted, path = (offline.trace, offline.summary, offline.interrupted,
                                             offline.recording)
    if folder is not None:
        write_summary(summary, folder / "summary.json")
        if report:
            from scenarios.report.plot import write_report

            write_report(trace, summary, scenario.controller.period_s, folder / "report.png")
    if interrupted:
        raise KeyboardInterrupt
    return RunResult(scenario=scenario, summary=Summary.of(summary), trace=trace, recording=path, out=folder)


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """What :func:`sweep` returns.

    Attributes
    ----------
    rows : list of dict
        One per run, in grid order, as in ``sweep.csv``: the swept keys' values, the summary's figures
        and ``error`` (empty when the run ran).
    out : Path
        The folder with ``sweep.csv`` (and ``sweep.png`` for one or two swept axes) and ``runs/<i>/``.
    """

    rows: list[dict[str, Any]]
    out: Path

    def to_pandas(self) -> Any:
        """The rows as a pandas DataFrame (pandas is not a dependency: install it to use this).

        Returns
        -------
        pandas.DataFrame
            One row per run.
        """
        try:
            import pandas
        except ImportError:
            raise ImportError("SweepResult.to_pandas needs pandas: pip install pandas") from None
        return pandas.DataFrame(self.rows)


def sweep(scenario: Scenario, axes: Mapping[str, Sequence[Any]], jobs: int | None = None,
          out: str | Path | None = None, mode: str = "offline", record: bool = False) -> SweepResult:
    """Run a grid of variants of a scenario, as ``teleop-scenario sweep`` does.

    Parameters
    ----------
    scenario : Scenario
        The base scenario.
    axes : mapping of str to sequence
        Each dotted key and the values it takes, ``{"plant.slave_mass_kg": [0.1, 1, 10]}``. Keys joined
        by commas take each value together, as one axis (``--zip``):
        ``{"link.master_to_slave.delay_ms,link.slave_to_master.delay_ms": [0, 20, 50]}``. The grid is
        the product of the axes, the single keys' first, in order.
    jobs : int, optional
        Threads for the offline batches (default: one per core).
    out : str or Path, optional
        The folder for ``sweep.csv``, ``sweep.png`` and each run's ``summary.json`` (default: a new
        temporary folder).
    mode : str
        ``"offline"`` (the batch engine) or ``"realtime"`` (one run at a time, on real processes).
    record : bool
        Offline: also write each run's ``recording.mcap``.

    Returns
    -------
    SweepResult
        The rows and the folder.

    Raises
    ------
    ScenarioError
        When a combination is not a valid scenario (before any run).
    ValueError
        For an unknown mode, or an axis without values.
    KeyboardInterrupt
        On Ctrl-C, once ``sweep.csv`` is written with the runs that finished.
    """
    from scenarios.sweeps import default_jobs, grid, refused_combination, run_one_realtime, run_sweep

    if mode not in ("offline", "realtime"):
        raise ValueError(f"mode {mode!r}: the modes are 'offline' and 'realtime'")
    arguments = {key: f"{key}={','.join(toml_value(v) for v in values)}" for key, values in axes.items()}
    sets = [text for key, text in arguments.items() if "," not in key]
    zips = [text for key, text in arguments.items() if "," in key]
    folder = _folder(out, "sweep")
    path = _scenario_file(scenario, folder)
    _, runs = grid(sets, zips)
    loaded = load_scenarios(path, runs)
    refused = refused_combination(loaded)
    if refused:
        raise ConfigError(str(path), "", refused)
    rows = run_sweep(path, sets, folder, jobs or default_jobs(),
                     run_one=run_one_realtime if mode == "realtime" else None, zips=zips, record=record,
                     loaded=loaded)
    return SweepResult(rows=rows, out=folder)


@dataclasses.dataclass(frozen=True)
class CompareResult:
    """What :func:`compare` returns.

    Attributes
    ----------
    rows : list of dict
        One per method and mass, methods first, as in ``compare.csv`` (each run's signals under
        ``series``).
    out : Path
        The folder with ``compare.csv``, ``compare.md``, ``compare.png`` and each run's folder.
    """

    rows: list[dict[str, Any]]
    out: Path


def compare(scenario: Scenario, methods: Sequence[str] = ("switching", "cruise", "dob", "force_sensor"),
            masses_kg: Sequence[float] = (0.1, 1.0, 10.0), jobs: int | None = None,
            out: str | Path | None = None, mode: str = "offline") -> CompareResult:
    """Run every method at every slave mass, as ``teleop-scenario compare`` does.

    Parameters
    ----------
    scenario : Scenario
        The scenario every run starts from.
    methods : sequence of str
        ``controller.method`` values.
    masses_kg : sequence of float
        Slave masses, inside the scenario's ``controller.mass_range_kg``.
    jobs : int, optional
        Worker processes for the offline runs (default: one per core).
    out : str or Path, optional
        The output folder (default: a new temporary folder).
    mode : str
        ``"offline"`` or ``"realtime"``.

    Returns
    -------
    CompareResult
        The table's rows and the folder.

    Raises
    ------
    ScenarioError
        When a method or a mass makes the scenario invalid (before any run).
    KeyboardInterrupt
        On Ctrl-C, once the tables are written with the runs that finished.
    """
    from scenarios.comparison import check_runs, run_compare
    from scenarios.sweeps import default_jobs

    folder = _folder(out, "compare")
    path = _scenario_file(scenario, folder)
    masses = [float(m) for m in masses_kg]
    check_runs(path, methods, masses, [])
    rows = run_compare(path, list(methods), masses, [], folder, jobs or default_jobs(), mode=mode)
    return CompareResult(rows=rows, out=folder)


@dataclasses.dataclass(frozen=True)
class Certificate:
    """What :func:`certify` returns.

    Attributes
    ----------
    verdict : str
        The configured variant's verdict (``certified``, ``inconclusive`` or ``unstable``, as the
        command's report names it).
    certified : bool
        Whether the loop is certified stable over the scenario's mass range and delays.
    tracking_time_constant_s : float
        The slowest closed-loop time constant over the mass range (NaN on a sampled drive, whose
        analysis does not compute it).
    warnings : list of str
        What the report warns about (slow tracking, among others).
    document : dict
        The whole report, as ``certify --json`` writes it (docs/stability.md says what it claims).
    """

    verdict: str
    certified: bool
    tracking_time_constant_s: float
    warnings: list[str]
    document: dict[str, Any]


def certify(scenario: Scenario, **options: Any) -> Certificate:
    """Certify a scenario's loop, as ``teleop-scenario certify`` does.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    **options
        The analysis options of :func:`scenarios.stability.certify.certify` (``both``, ``suggest_k1``,
        ``slow_s``, ``max_delay_ticks``, ``simulate``, ``time_budget_s``, ...).

    Returns
    -------
    Certificate
        The verdict, the key figures and the whole report.

    Raises
    ------
    ValueError
        When the method cannot be analysed, or the theorems reject the inputs.
    """
    from scenarios.stability.certify import certify as certify_document

    document = certify_document(scenario, source=f"scenario {scenario.name!r}", **options)
    verdict = document["verdict"]
    return Certificate(verdict=verdict["verdict"], certified=bool(verdict["certified"]),
                       tracking_time_constant_s=document.get("tracking", {}).get("worst_s", math.nan),
                       warnings=list(document["warnings"]), document=document)


def read_recording(path: str | Path) -> Recording:
    """Read any recording the project writes, complete, cut off or salvaged.

    Parameters
    ----------
    path : str or Path
        An MCAP file (``recording.mcap`` of a run, or of ``teleop-record``).

    Returns
    -------
    Recording
        ``trace`` (a :class:`Trace`, as in :class:`RunResult`), ``scenario``, ``mode``, and whether the
        file was cut off (``truncated``, ``problem``).

    Raises
    ------
    RecordingError
        When the file holds nothing that can be read.
    """
    return _read_recording(path)


def salvage(recording: str | Path, output: str | Path, journals: Sequence[str | Path] = ()) -> Salvaged:
    """Rewrite a cut-off recording (a killed recorder) as a valid one, as ``teleop-scenario salvage`` does.

    Parameters
    ----------
    recording : str or Path
        The cut-off recording.
    output : str or Path
        The file to write (written beside itself and renamed into place); not ``recording``.
    journals : sequence of str or Path
        Directories of the stations' journals (a real-time run's ``logs`` folder, which the runner keeps
        when the recorder died): what they hold of the recording's pair and it lacks is added.

    Returns
    -------
    Salvaged
        ``messages`` (copied from the recording) and ``merged`` (what the journals gave back: ``files``,
        ``recovered`` per stream, ``problems``; None without journals).

    Raises
    ------
    RecordingError
        When the recording cannot be read, the output cannot be written, a journal directory is not one,
        or journals are given for a recording that is not a real-time one of a pair.
    """
    return _salvage(recording, output, [Path(d) for d in journals])


def plot_report(result: RunResult | Recording) -> Figure:
    """The figure of ``report.png`` for a run or a recording, for a notebook.

    Parameters
    ----------
    result : RunResult or Recording
        What :func:`run` or :func:`read_recording` returned.

    Returns
    -------
    matplotlib.figure.Figure
        The report's six panels.
    """
    from scenarios.report.plot import report_figure

    if isinstance(result, RunResult):
        summary = result.summary.as_dict()
    else:
        summary = summarize(result.trace, result.scenario, result.mode)
    return report_figure(result.trace, summary, result.scenario.controller.period_s)
