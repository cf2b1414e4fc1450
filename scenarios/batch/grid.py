"""An offline sweep's runs through the batch engine, on this machine or on a Dask cluster.

:func:`run_grid` loads every combination (one that is not a valid scenario becomes its error), runs the
valid ones in batches, and writes each run's ``summary.json`` (and ``recording.mcap`` when asked) into
``out/runs/<i>/`` as its batch finishes. Locally the batches run on threads of this process (the
compiled tick releases the interpreter lock). With a scheduler address they are sent to a Dask
``distributed`` scheduler (``dask scheduler`` and ``dask worker ADDRESS`` on the hosts): each batch is one
task, which gets the scenarios themselves (a worker needs this package, not the scenario file) and
returns the summaries (and the recordings' bytes); a batch whose worker dies is run again on another
(Dask reschedules the tasks of a lost worker), and Ctrl-C cancels the batches not finished.
"""

from __future__ import annotations

import socket
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgspec

from common.config import Scenario
from common.scenario_file import ConfigError, load_scenarios
from runtime.pair import pair_from_name
from scenarios.batch import SchedulerError
from scenarios.batch.engine import BatchRun, batches, run_many, summary_of
from scenarios.report.summary import summarize, write_summary

#: How long to wait for a scheduler to answer a connection, and then for the Dask client to connect.
PROBE_TIMEOUT_S = 2.0
CONNECT_TIMEOUT_S = 10.0
#: Times a batch that raised is tried again on the cluster (a lost worker's batch is rescheduled anyway).
RETRIES = 2


def scheduler_problem(address: str) -> str | None:
    """Why a scheduler address cannot be used (None when a TCP connection to it succeeds at once).

    Parameters
    ----------
    address : str
        ``tcp://HOST:PORT`` or ``HOST:PORT``.

    Returns
    -------
    str or None
        The reason, with the address.
    """
    try:
        from distributed.comm.addressing import get_address_host_port, parse_address
    except ImportError:
        return ("--scheduler needs Dask's distributed, which is not installed: "
                "pip install 'sensorless-teleop[cluster]' (or -e '.[cluster]' in a clone)")
    try:
        protocol, _ = parse_address(address)
        host, port = get_address_host_port(address)
    except ValueError as error:
        return f"--scheduler {address}: not a scheduler address ({error}); give tcp://HOST:PORT"
    if protocol != "tcp":
        return None  # tls:// and others: the client's own connection says what is wrong
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S):
            return None
    except socket.gaierror as error:
        reason = f"unknown host {host!r} ({error.strerror})"
    except TimeoutError:
        reason = f"no answer within {PROBE_TIMEOUT_S:g} s"
    except OSError as error:
        reason = (error.strerror or str(error)).lower()
    return f"--scheduler {address}: cannot reach the scheduler: {reason}"


def _run_dir(out: Path, i: int) -> Path:
    path = out / "runs" / str(i)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _failed(error: Exception) -> dict[str, Any]:
    return {"error": f"{type(error).__name__}: {error}"}


def _summary(run: BatchRun | None, scenario: Scenario) -> dict[str, Any]:
    """A run's summary: a batched run's, or that of the scenario run here alone (``run`` None)."""
    if run is not None:
        return summary_of(run)
    from scenarios.batch.fast import run_offline_fast

    return summarize(run_offline_fast(scenario).trace, scenario, "offline")


def _record_to(path: Path, run: BatchRun | None, scenario: Scenario) -> Any:
    """Write a run's recording (a batched run's messages, or a single run done here); its summary."""
    from scenarios.batch.fast import run_offline_fast, send_messages
    from scenarios.recording.sink import McapSink

    # The pair of run's recordings, so that a layout made on one opens every run of the sweep.
    pair = pair_from_name(scenario.name)
    sink = McapSink(path, scenario, mode="offline", pair=pair)
    try:
        if run is None:
            done = run_offline_fast(scenario, sinks=[sink], pair=pair)
            return summarize(done.trace, scenario, "offline")
        send_messages(run, [sink], pair)
        return summary_of(run)
    finally:
        sink.close()


def run_grid(
    path: Path,
    runs: list[list[str]],
    out: Path,
    jobs: int,
    results: list[dict[str, Any] | None],
    progress: Callable[[float], None] | None = None,
    record: bool = False,
    scheduler: str | None = None,
    loaded: Sequence[Scenario | ConfigError] | None = None,
) -> None:
    """Run a sweep's combinations and store each one's summary (or error) into ``results`` as it comes.

    Parameters
    ----------
    path : Path
        The base scenario.
    runs : list of list of str
        The ``KEY=VALUE`` overrides of each run.
    out : Path
        The sweep's directory: run i writes ``out/runs/<i>/summary.json``.
    jobs : int
        Threads for the local batches.
    results : list
        One slot per run.
    progress : callable, optional
        Called with the fraction of the runs done, as batches finish.
    record : bool
        Also write ``out/runs/<i>/recording.mcap``.
    scheduler : str, optional
        A Dask scheduler's address: run the batches on its cluster.
    loaded : sequence of Scenario or ConfigError, optional
        The combinations already loaded (:func:`common.scenario_file.load_scenarios` of ``path`` and
        ``runs``); by default they are loaded here.

    Raises
    ------
    SchedulerError
        When the scheduler cannot be reached or used.
    """
    valid: list[tuple[int, Scenario]] = []
    for i, found in enumerate(load_scenarios(path, runs) if loaded is None else loaded):
        if isinstance(found, ConfigError):
            results[i] = {"error": str(found)}
        else:
            valid.append((i, found))
    scenarios = [scenario for _, scenario in valid]
    if scheduler is not None:
        _on_cluster(scheduler, valid, out, results, progress, record)
        return

    def keep(j: int, run: BatchRun | None, scenario: Scenario) -> dict[str, Any]:
        i = valid[j][0]
        try:
            folder = _run_dir(out, i)
            if record:
                summary = _record_to(folder / "recording.mcap", run, scenario)
            else:
                summary = _summary(run, scenario)
            write_summary(summary, folder / "summary.json")
        except Exception as error:  # a failing run becomes a row, whatever it raised
            summary = _failed(error)
        results[i] = summary
        return summary

    taken: list[Any] = [None] * len(scenarios)
    run_many(scenarios, result=lambda j, run: keep(j, run, run.scenario),
             alone=lambda j, scenario: keep(j, None, scenario), threads=jobs, progress=progress, into=taken,
             events="compiled")


def remote_batch(documents: list[bytes], record: bool) -> list[tuple[dict[str, Any], bytes | None]]:
    """One batch on a Dask worker: each run's summary (or error) and, when asked, its recording's bytes.

    Parameters
    ----------
    documents : list of bytes
        The scenarios, JSON-encoded.
    record : bool
        Return each run's recording too.

    Returns
    -------
    list of (dict, bytes or None)
        In the order of ``documents``.
    """
    scenarios = [msgspec.json.decode(d, type=Scenario) for d in documents]
    found: list[tuple[dict[str, Any], bytes | None]] = [({}, None)] * len(scenarios)

    def keep(j: int, run: BatchRun | None, scenario: Scenario) -> None:
        try:
            if not record:
                found[j] = (_summary(run, scenario), None)
                return
            with tempfile.TemporaryDirectory() as folder:
                file = Path(folder) / "recording.mcap"
                summary = _record_to(file, run, scenario)
                found[j] = (summary, file.read_bytes())
        except Exception as error:
            found[j] = (_failed(error), None)

    run_many(scenarios, result=lambda j, run: keep(j, run, run.scenario),
             alone=lambda j, scenario: keep(j, None, scenario), events="compiled")
    return found


def _on_cluster(address: str, loaded: list[tuple[int, Scenario]], out: Path,
                results: list[dict[str, Any] | None], progress: Callable[[float], None] | None,
                record: bool) -> None:
    """Send the batches to a Dask scheduler and take their results as they finish."""
    problem = scheduler_problem(address)
    if problem:
        raise SchedulerError(problem)
    from distributed import Client, as_completed

    try:
        client = Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as error:
        raise SchedulerError(f"--scheduler {address}: cannot connect: {error}") from error
    scenarios = [scenario for _, scenario in loaded]
    cut, single = batches(scenarios)
    futures = {}
    try:
        # A run the batch does not support is a batch of its own: the worker runs it alone.
        for members in [*cut, *([j] for j in single)]:
            documents = [msgspec.json.encode(scenarios[j]) for j in members]
            futures[client.submit(remote_batch, documents, record, pure=False, retries=RETRIES)] = members
        done = 0
        for future in as_completed(futures, loop=client.loop):
            members = futures[future]
            try:
                outcome = future.result()
            except Exception as error:  # the batch failed on every try (or its workers kept dying)
                outcome = [(_failed(error), None)] * len(members)
            for j, (summary, recording) in zip(members, outcome, strict=True):
                i = loaded[j][0]
                folder = _run_dir(out, i)
                if recording is not None:
                    (folder / "recording.mcap").write_bytes(recording)
                if "error" not in summary:
                    write_summary(summary, folder / "summary.json")
                results[i] = summary
            done += len(members)
            if progress is not None:
                progress(done / max(1, len(scenarios)))
    except KeyboardInterrupt:
        client.cancel(list(futures), force=True)
        raise
    finally:
        client.close()
