"""The batch engine: many offline runs stepped together, each as :func:`scenarios.offline.run_offline` would.

What is batched (compiled, :mod:`scenarios.batch.compiled`): both stations' tick protocols with their
safety logic (the master's watchdog and fade, the slave's watchdog and safe hold), the input judgement,
and both cores' exact flows whenever a tick is one piece that ends in the mode it started in. The
link is decided up front (:mod:`scenarios.batch.schedule`). A tick that needs an event located (the
operator's or the actuator's saturation, a wall contact that begins or ends inside it) or that an input
breakpoint splits is handed to the run's own scalar flow, a core of the run's settings
(``MasterCore.step``, ``IdealDrive.advance``), which locates it by bisection exactly as it does alone.

What falls back to the single-run engine, whole: a run whose settings this engine does not model
(:func:`unsupported` says which; a control law not in :data:`BATCHED_METHODS`, a key it does not know
with a value other than its default).

Each run's trace is assembled from the batch's arrays by :func:`scenarios.report.trace.assemble_trace`
and summarised by the same :func:`scenarios.report.summary.summarize`.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import msgspec
import numpy as np

from common.config import Scenario
from common.controller import control_law
from common.exact_flow import DEFAULT_LEVELS, FIT
from common.safety import FADING, RUNNING, SAFE, StateChange
from common.wire import REJECTIONS
from master_station.core import MASTER_CHANNELS, MasterCore
from scenarios.batch import plan
from scenarios.batch.plan import BatchCancelled
from scenarios.batch.program import NotRecordableError
from scenarios.batch.schedule import JUDGEMENTS, LinkSchedule, StreamJudgement, decided_streams
from scenarios.link.impairment import DRAWS
from scenarios.report.summary import summarize
from scenarios.report.trace import LinkRecord, StationRecord, Trace, assemble_trace
from scenarios.stability.blas import single_threaded_blas
from slave_station.core import SAFE_HOLD, SlaveCore
from slave_station.drive import SLAVE_CHANNELS

#: Control laws the batch steps (those its equality tests cover); others run alone.
BATCHED_METHODS = frozenset({"switching"})
#: Ticks per call of the compiled loop: between calls the engine reports progress and Ctrl-C lands.
SLICE_TICKS = 1024
#: Run-ticks of one batch: its arrays (some 160 bytes a run-tick) then take about 80 MB.
BATCH_RUN_TICKS = 1 << 19
#: The safety states by the compiled loop's codes.
STATES = {1: RUNNING, 2: FADING, 3: SAFE}
_DIRECTIONS = ("master_to_slave", "slave_to_master")
T = TypeVar("T")


def unsupported(scenario: Scenario) -> str | None:
    """Why a run cannot be batched (None when it can).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    str or None
        The reason, naming the setting.
    """
    method = control_law(scenario).name
    if method not in BATCHED_METHODS:
        return f"controller.method {method!r} is not batched"
    unknown = _unknown_setting(scenario, Scenario(duration_s=scenario.duration_s), "")
    if unknown:
        return unknown
    try:
        plan.slave_model(scenario)
    except NotRecordableError as error:
        return f"the control law cannot be recorded: {error}"
    return None


#: The settings the batch models, per table: a key outside them must keep its default.
_MODELLED = {
    "": {"duration_s", "name", "seed", "timing", "plant", "controller", "operator", "environment", "link",
         "limits", "safety"},
    "timing": {"rate_hz"},
    "plant": {"master_mass_kg", "slave_mass_kg", "slave_force_limit_N"},
    "controller": {"period_s", "estimation_s", "K0", "K1", "K2", "feedback", "mass_range_kg"},
    "safety": {"watchdog_ms", "fade_ms", "stale_ms", "hold_force_limit_N", "hold_damping_Ns_per_m"},
}


def _unknown_setting(value: msgspec.Struct, default: msgspec.Struct, prefix: str) -> str | None:
    """The first key of a modelled table that the batch does not know and that is not at its default."""
    known = _MODELLED.get(prefix.rstrip("."))
    for name in value.__struct_fields__:
        mine, theirs = getattr(value, name), getattr(default, name, None)
        if known is not None and name not in known and mine != theirs:
            return f"{prefix}{name} is not batched"
        if f"{prefix}{name}" in _MODELLED and isinstance(mine, msgspec.Struct):
            found = _unknown_setting(mine, type(mine)(), f"{prefix}{name}.")
            if found:
                return found
    return None


@dataclass
class BatchRun:
    """One run's result: its signals on the tick grid and what its link and stations did."""

    scenario: Scenario
    end_tick: int
    interrupted: bool
    now_ns: np.ndarray
    master: np.ndarray  # (5, ticks): x_M, v_M, F_H, applied force, x_ref
    slave: np.ndarray  # (5, ticks): x_S, v_S, F_E, F_bar, live estimate
    display: np.ndarray  # the force the slave asked to display at each boundary
    phase: np.ndarray
    valid: np.ndarray  # the slave's feedback was valid (it was running) at each boundary
    master_state: np.ndarray  # the master's state code after its decision at each boundary
    schedules: dict[str, LinkSchedule] = field(default_factory=dict)
    judgements: dict[str, StreamJudgement] = field(default_factory=dict)


def trace_of(run: BatchRun) -> Trace:
    """The trace the single-run engine's messages would give.

    Parameters
    ----------
    run : BatchRun
        The run.

    Returns
    -------
    Trace
        Its trace.
    """
    count = run.end_tick + 1
    now = run.now_ns[:count]
    master = {"position_m": run.master[0, :count], "velocity_m_per_s": run.master[1, :count],
              "operator_force_N": run.master[2, :count], "feedback_force_N": run.master[3, :count],
              "reference_m": run.master[4, :count]}
    truth = {"slave_position_m": run.slave[0, :count], "slave_velocity_m_per_s": run.slave[1, :count],
             "environment_force_N": run.slave[2, :count], "held_estimate_N": run.slave[3, :count],
             "instantaneous_estimate_N": run.slave[4, :count], "phase": run.phase[:count].astype(float)}
    links = {d: _link_record(run, d) for d in _DIRECTIONS}
    return assemble_trace(now, np.arange(count, dtype=np.int64), master, now, truth, links=links,
                          stations=station_records(run))


def _link_record(run: BatchRun, direction: str) -> LinkRecord:
    """The trace's record of one direction: the copies sent by the run's end, as TraceBuilder counts them."""
    from scenarios.batch.compiled import stream_record

    schedule = run.schedules[direction]
    sent_ns, latency_ns, dropped, in_flight = stream_record(schedule.message, schedule.dropped,
                                                            schedule.due_ns, run.now_ns, run.end_tick)
    return LinkRecord(sent_ns=sent_ns, latency_ns=latency_ns, dropped=dropped, in_flight=in_flight)


def state_changes(run: BatchRun) -> dict[str, list[tuple[int, StateChange]]]:
    """Each station's state changes, with the tick they happened at, as its Status messages list them.

    Parameters
    ----------
    run : BatchRun
        The run.

    Returns
    -------
    dict
        ``{"master": [(tick, change), ...], "slave": [...]}``.
    """
    watchdog = f"{run.scenario.safety.watchdog_ms:g} ms"
    end = run.end_tick
    feedback = run.judgements["slave_to_master"].latest
    master: list[tuple[int, StateChange]] = []
    before = RUNNING
    for k in np.flatnonzero(np.diff(run.master_state[: end + 1], prepend=1)):
        after = STATES[int(run.master_state[k])]
        if after == RUNNING:
            why = "valid feedback from the slave"
        elif not run.valid[feedback[k]]:
            why = "feedback flagged invalid"
        else:
            why = f"no feedback for {watchdog}"
        master.append((int(k), StateChange(before, after, why)))
        before = after
    slave: list[tuple[int, StateChange]] = []
    before = RUNNING
    # The slave's state after its decision at tick k is its feedback's validity at tick k + 1.
    for k in np.flatnonzero(np.diff(run.valid[1 : end + 1].astype(np.int8), prepend=1)):
        after = RUNNING if run.valid[k + 1] else SAFE
        why = "master state stream is back" if after == RUNNING else f"no master state for {watchdog}"
        slave.append((int(k), StateChange(before, after, why)))
        before = after
    return {"master": master, "slave": slave}


def rejections(run: BatchRun, direction: str) -> dict[str, int]:
    """The receiving station's rejected inputs by reason, over the run.

    Parameters
    ----------
    run : BatchRun
        The run.
    direction : str
        The stream.

    Returns
    -------
    dict
        Every reason of :data:`common.wire.REJECTIONS`.
    """
    from scenarios.batch.compiled import judgement_counts

    judgement = run.judgements[direction]
    counts = judgement_counts(judgement.boundary, judgement.judged, run.end_tick, len(JUDGEMENTS))
    found = {name: int(counts[i]) for i, name in enumerate(JUDGEMENTS) if name is not None}
    return {reason: found.get(reason, 0) for reason in REJECTIONS}


def station_records(run: BatchRun) -> dict[str, StationRecord]:
    """Each station's record as its Status messages give it.

    Parameters
    ----------
    run : BatchRun
        The run.

    Returns
    -------
    dict
        ``{"master": StationRecord, "slave": StationRecord}``.
    """
    changes = state_changes(run)
    inputs = {"master": "slave_to_master", "slave": "master_to_slave"}
    return {station: StationRecord(
                tuple((int(run.now_ns[k]) / 1e9, change) for k, change in changes[station]),
                rejections(run, inputs[station]))
            for station in ("master", "slave")}


class _Fallbacks:
    """The scalar cores that locate events, one per distinct setting, for one batch's ticks in order."""

    def __init__(self) -> None:
        self._masters: dict[bytes, MasterCore] = {}
        self._slaves: dict[bytes, SlaveCore] = {}

    def master(self, scenario: Scenario) -> MasterCore:
        key = msgspec.json.encode((scenario.plant.master_mass_kg, scenario.operator, scenario.timing))
        core = self._masters.get(key)
        if core is None:
            core = self._masters[key] = MasterCore(scenario)
        return core

    def slave(self, scenario: Scenario) -> SlaveCore:
        key = plan.slave_key(scenario)
        core = self._slaves.get(key)
        if core is None:
            core = self._slaves[key] = SlaveCore(scenario)
        return core


def _stack(items: Sequence[np.ndarray], shape: tuple[int, ...], fill: float = 0.0) -> np.ndarray:
    """Stack arrays of smaller or equal shapes into one, padding with ``fill``."""
    out = np.full((len(items), *shape), fill, dtype=np.asarray(items[0]).dtype)
    for i, item in enumerate(items):
        out[(i, *(slice(0, s) for s in np.shape(item)))] = item
    return out


def simulate(scenarios: Sequence[Scenario], progress: Callable[[float], None] | None = None,
             cancel: threading.Event | None = None, keep_interrupted: bool = False,
             events: str = "scalar") -> list[BatchRun]:
    """Run scenarios of one rate, length and loop size together.

    Parameters
    ----------
    scenarios : sequence of Scenario
        Supported scenarios (see :func:`unsupported`) with equal ``timing.rate_hz``, ``ticks`` and slave
        loop shape (:attr:`scenarios.batch.plan.SlaveModel.shape`).
    progress : callable, optional
        Called with the fraction of the ticks done.
    cancel : threading.Event, optional
        Once set, the batch stops at its next slice of ticks (:class:`BatchCancelled`).
    keep_interrupted : bool
        On Ctrl-C, return the runs as far as they ran (``interrupted`` true) instead of raising.
    events : str
        How a tick with an event inside it is stepped: ``"scalar"``, by the run's own scalar flow (the
        single run's result to the bit); ``"compiled"``, by the compiled bisection over the same maps
        (to rounding, some hundred times faster).

    Returns
    -------
    list of BatchRun
        One per scenario, in order.

    Raises
    ------
    BatchCancelled
        When ``cancel`` was set.
    """
    # One BLAS thread: the maps are small exponentials, for which OpenBLAS's thread hand-off costs many
    # times the arithmetic (see scenarios.stability.blas).
    with single_threaded_blas():
        return _simulate(scenarios, progress, cancel, keep_interrupted, events)


def _simulate(scenarios: Sequence[Scenario], progress: Callable[[float], None] | None,
              cancel: threading.Event | None, keep_interrupted: bool, events: str) -> list[BatchRun]:
    from scenarios.batch import compiled

    if compiled.SAFE_HOLD != SAFE_HOLD:
        raise RuntimeError("the compiled loop's safe-hold mode differs from the slave core's")
    first = scenarios[0]
    ticks = first.ticks
    count = ticks + 1
    # As the single-run engine computes them, round(k * 1e9 / rate_hz) and (k + 1) h - k h: the same
    # IEEE operations elementwise, and rint rounds half to even as round does.
    k_float = np.arange(count, dtype=np.float64)
    now_ns = np.rint(k_float * 1e9 / first.timing.rate_hz).astype(np.int64)
    tick_s = first.tick_s
    dt = (k_float + 1.0) * tick_s - k_float * tick_s
    masters = [plan.master_model(s) for s in scenarios]
    slaves = [plan.slave_model(s) for s in scenarios]
    master_models, master_group = _groups(masters)
    slave_models, slave_group = _groups(slaves)
    references, ref_group = _groups([plan.reference_table(s, cancel) for s in scenarios])
    environments, env_group = _groups([plan.environment_table(s, cancel) for s in scenarios])
    scratch = np.zeros((count, DRAWS))
    schedules, judgements = decided_streams(scenarios, _DIRECTIONS, now_ns, scratch)
    runs, (n, registers) = len(scenarios), slaves[0].shape
    law_modes = max(m.modes.shape[0] for m in slaves)
    drive_modes = max(m.maps.shape[0] for m in slaves)
    period = max(m.law_mode.size for m in slaves)
    arrays = dict(
        now_ns=now_ns, dt=dt,
        master_maps=np.array([m.maps for m in masters]), operator=np.array([m.operator for m in masters]),
        ref_group=ref_group, ref_value=np.array([t.value for t in references]),
        ref_features=np.array([t.features for t in references]),
        ref_special=np.array([t.special for t in references]),
        slave_maps=_stack([m.maps for m in slaves], (drive_modes, n, n + 8)),
        modes=_stack([m.modes for m in slaves], (law_modes, *slaves[0].modes.shape[1:])),
        state_dependent=_stack([m.state_dependent for m in slaves], (law_modes,)),
        force_state=_stack([m.force_state for m in slaves], (law_modes, n)),
        force_input=_stack([m.force_input for m in slaves], (law_modes, 4)),
        force_limit=_stack([m.force_limit for m in slaves], (law_modes,), math.nan),
        walls=np.array([m.walls for m in slaves]), wall_count=np.array([m.wall_count for m in slaves]),
        env_group=env_group, env_value=np.array([t.value for t in environments]),
        env_features=np.array([t.features for t in environments]),
        env_special=np.array([t.special for t in environments]),
        period=np.array([m.law_mode.size for m in slaves], dtype=np.int64),
        law_mode=_stack([m.law_mode for m in slaves], (period,)),
        **_programs(slaves),
        safety_ns=np.array([[round(s.safety.watchdog_ms * 1e6), round(s.safety.fade_ms * 1e6)]
                            for s in scenarios], dtype=np.int64),
        bound=np.array([s.limits.position_bound_m for s in scenarios]),
        # Each distinct master's and slave's maps over the tick's binary fractions, built at its first
        # event (_fall_back), after which the compiled loop locates its events itself.
        master_group=master_group, master_ready=np.zeros(len(master_models), dtype=np.bool_),
        master_levels=np.zeros((len(master_models), 0, 0, 0, 0)),
        slave_group=slave_group, slave_ready=np.zeros(len(slave_models), dtype=np.bool_),
        slave_levels=np.zeros((len(slave_models), 0, 0, 0, 0)),
        master_kinds=_KINDS[0], slave_kinds=_KINDS[1], fit=FIT, levels=DEFAULT_LEVELS,
        **_held_inputs(judgements, "slave_to_master", "fb"),
        **_held_inputs(judgements, "master_to_slave", "ms"),
    )
    state = dict(
        xm=np.zeros((runs, 3)), xs=np.zeros((runs, n)), registers=np.zeros((runs, registers)),
        xm_next=np.zeros((runs, 3)), xs_next=np.zeros((runs, n)), fader=np.zeros((runs, 3)),
        fade_start=np.zeros(runs, dtype=np.int64), m_state=np.full(runs, compiled.RUNNING, dtype=np.int8),
        s_state=np.full(runs, compiled.RUNNING, dtype=np.int8), hold_m=np.zeros(runs),
        active=np.ones(runs, dtype=np.bool_), end_tick=np.full(runs, ticks, dtype=np.int64),
        need_master=np.zeros(runs, dtype=np.bool_), need_slave=np.zeros(runs, dtype=np.bool_),
        applied=np.zeros(runs), step_mode=np.zeros(runs, dtype=np.int64), sample=np.zeros((runs, 2)),
        tr_master=np.zeros((count, runs, 5)), tr_slave=np.zeros((count, runs, 5)),
        tr_display=np.zeros((count, runs)), tr_phase=np.zeros((count, runs), dtype=np.int64),
        tr_valid=np.zeros((count, runs), dtype=np.bool_), tr_m_state=np.zeros((count, runs), dtype=np.int8),
    )
    fallbacks = _Fallbacks()
    k, resume = 0, False
    recorded = -1  # the last tick whose boundary every active run has published
    interrupted = False
    try:
        while k < count:
            if cancel is not None and cancel.is_set():
                raise BatchCancelled
            stop = min(k + SLICE_TICKS, count)
            at = compiled.run_ticks(k, stop, resume, ticks, **arrays, **state)
            if at == compiled.DIVIDED_BY_ZERO:
                raise ZeroDivisionError("a run's control law divided by zero")
            if at == compiled.DONE:
                k, resume, recorded = stop, False, stop - 1
                if progress is not None:
                    progress(k / count)
                continue
            recorded = at
            _fall_back(at, scenarios, state, arrays, fallbacks, events)
            k, resume = at, True
    except KeyboardInterrupt:
        if not keep_interrupted or recorded < 0:
            raise
        # As run_offline keeps a run stopped by Ctrl-C: what ran until then.
        interrupted = True
        state["end_tick"][state["active"]] = recorded
    master, slave, display, phase, valid, master_state = (
        _run_major(state[name]) for name in ("tr_master", "tr_slave", "tr_display", "tr_phase", "tr_valid",
                                             "tr_m_state"))
    return [BatchRun(scenario=s, end_tick=int(state["end_tick"][r]), interrupted=interrupted, now_ns=now_ns,
                     master=master[r], slave=slave[r], display=display[r], phase=phase[r], valid=valid[r],
                     master_state=master_state[r], schedules=schedules[r], judgements=judgements[r])
            for r, s in enumerate(scenarios)]


#: Ticks transposed at a time by _run_major: a block of every run's columns stays in the cache.
_TRANSPOSE_TICKS = 256


def _run_major(tick_major: np.ndarray) -> np.ndarray:
    """A (tick, run, ...) array as (run, ..., tick), copied in blocks of ticks (3x faster than whole)."""
    order = (*range(1, tick_major.ndim), 0)
    out = np.empty(tuple(tick_major.shape[i] for i in order), dtype=tick_major.dtype)
    for start in range(0, tick_major.shape[0], _TRANSPOSE_TICKS):
        block = tick_major[start:start + _TRANSPOSE_TICKS]
        out[..., start:start + block.shape[0]] = block.transpose(order)
    return out


def _held_inputs(judgements: list[dict[str, StreamJudgement]], direction: str, prefix: str
                 ) -> dict[str, np.ndarray]:
    """What each distinct judgement of a stream held at each tick, indexed (tick, judgement), and each run's.

    Runs of one link and seed share their judgements (:func:`scenarios.batch.schedule.decided_streams`),
    so a sweep's batch holds a few, not one per run.
    """
    distinct, group = _groups([per_run[direction] for per_run in judgements])
    return {f"{prefix}_group": group,
            f"{prefix}_latest": np.stack([j.latest for j in distinct], axis=1),
            f"{prefix}_silent": np.stack([j.silent_ns for j in distinct], axis=1)}


def _programs(slaves: Sequence[plan.SlaveModel]) -> dict[str, np.ndarray]:
    """The runs' recorded law methods, stacked (padded to the longest)."""
    parts = list(zip(*(m.programs for m in slaves), strict=True))
    programs = max(p.shape[0] for p in parts[0])
    length = max(p.shape[1] for p in parts[0])
    width = max(p.shape[1] for p in parts[2])
    return {"prog_ops": _stack(parts[0], (programs, length, 3)),
            "prog_values": _stack(parts[1], (programs, length)),
            "prog_outputs": _stack(parts[2], (programs, width)),
            "prog_sizes": _stack(parts[3], (programs, 3))}


def _groups(tables: list[T]) -> tuple[list[T], np.ndarray]:
    """The distinct tables or models (by identity: the cache shares them) and each run's index among them."""
    distinct: dict[int, int] = {}
    unique: list[T] = []
    index = []
    for table in tables:
        if id(table) not in distinct:
            distinct[id(table)] = len(unique)
            unique.append(table)
        index.append(distinct[id(table)])
    return unique, np.array(index, dtype=np.int64)


def _fall_back(tick: int, scenarios: Sequence[Scenario], state: dict[str, np.ndarray],
               arrays: dict[str, np.ndarray], fallbacks: _Fallbacks, events: str) -> None:
    """Step the flagged runs' tick where it has an event (or an input breakpoint).

    ``events="scalar"``: by the run's own scalar flow, which locates the event by bisection; else by the
    compiled bisection over the same maps (:func:`scenarios.batch.compiled.locate`), except in a tick
    that an input breakpoint splits, which only the scalar flow splits. A run met here with compiled
    events has its master's (or slave's) maps built for the bisection, so that the compiled loop
    locates that master's later events itself.
    """
    from scenarios.batch.compiled import locate

    kinds_m, kinds_s = _KINDS
    for r in np.flatnonzero(state["need_master"]):
        scenario = scenarios[r]
        if events == "scalar" or arrays["ref_special"][arrays["ref_group"][r], tick]:
            core = fallbacks.master(scenario)
            core.tick = tick
            core.state = tuple(state["xm"][r])
            core.step(float(state["applied"][r]))
            state["xm_next"][r] = core.state
            continue
        maps = _levels(arrays, "master", r, lambda scenario=scenario: plan.master_levels(scenario))
        reference = arrays["ref_features"][arrays["ref_group"][r], tick]
        features = np.append(reference, (state["applied"][r], 1.0))
        state["xm_next"][r] = locate(maps, kinds_m, FIT, DEFAULT_LEVELS,
                                     state["xm"][r], features, True, arrays["operator"][r], 0,
                                     *_slave_mode_arrays(arrays), r)
    for r in np.flatnonzero(state["need_slave"]):
        scenario, mode = scenarios[r], int(state["step_mode"][r])
        x_m, v_m = float(state["sample"][r, 0]), float(state["sample"][r, 1])
        if events == "scalar" or arrays["env_special"][arrays["env_group"][r], tick]:
            drive = fallbacks.slave(scenario).drive
            drive.state = tuple(state["xs"][r])
            drive.advance(tick, mode, x_m, v_m)
            state["xs_next"][r] = drive.state
            continue
        maps = _levels(arrays, "slave", r, lambda scenario=scenario: plan.slave_levels(scenario))
        features = np.array([x_m + v_m * 0.0, x_m + v_m * float(arrays["dt"][tick]), v_m,
                             *arrays["env_features"][arrays["env_group"][r], tick], 1.0])
        state["xs_next"][r] = locate(maps, kinds_s, FIT, DEFAULT_LEVELS,
                                     state["xs"][r], features, False, arrays["operator"][r], mode,
                                     *_slave_mode_arrays(arrays), r)


def _levels(arrays: dict[str, np.ndarray], station: str, r: int,
            build: Callable[[], np.ndarray]) -> np.ndarray:
    """Run r's master's or slave's maps for the bisection, put into the batch's arrays at first use."""
    group = arrays[f"{station}_group"][r]
    if not arrays[f"{station}_ready"][group]:
        maps, stacked = build(), arrays[f"{station}_levels"]
        # The stack starts empty, and the slaves of a batch may have different numbers of drive modes:
        # it grows to hold the largest maps built.
        shape = tuple(int(size) for size in np.maximum(stacked.shape[1:], maps.shape))
        if shape != stacked.shape[1:]:
            grown = np.zeros((stacked.shape[0], *shape))
            grown[(slice(None), *(slice(0, size) for size in stacked.shape[1:]))] = stacked
            stacked = arrays[f"{station}_levels"] = grown
        stacked[(group, *(slice(0, size) for size in maps.shape))] = maps
        arrays[f"{station}_ready"][group] = True
    return arrays[f"{station}_levels"][group]


#: The kinds of the master's and the slave's input channels, as the compiled bisection takes them.
_KINDS = (np.array([kind for _, kind in MASTER_CHANNELS], dtype=np.int64),
          np.array([kind for _, kind in SLAVE_CHANNELS], dtype=np.int64))


def _slave_mode_arrays(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    """What the slave's mode function reads, in :func:`scenarios.batch.compiled.locate`'s order."""
    return (arrays["walls"], arrays["wall_count"], arrays["force_state"], arrays["force_input"],
            arrays["force_limit"], arrays["modes"])


def summary_of(run: BatchRun) -> dict[str, Any]:
    """The run's summary, as ``teleop-scenario run --mode offline`` writes it (without ``interrupted``).

    Parameters
    ----------
    run : BatchRun
        The run.

    Returns
    -------
    dict
        The summary.
    """
    return summarize(trace_of(run), run.scenario, "offline")


def batch_key(scenario: Scenario) -> tuple[float, int, tuple[int, int]]:
    """Runs with equal keys can share a batch: the rate, the number of ticks and the slave loop's shape.

    Parameters
    ----------
    scenario : Scenario
        A supported scenario.

    Returns
    -------
    tuple
        The key.
    """
    return scenario.timing.rate_hz, scenario.ticks, plan.slave_model(scenario).shape


def batches(scenarios: Sequence[Scenario], workers: int = 1) -> tuple[list[list[int]], list[int]]:
    """Split runs into batches of equal keys, each of at most about :data:`BATCH_RUN_TICKS` run-ticks.

    The runs of a key are cut into a whole multiple of ``workers`` batches of nearly equal size, so that
    no worker is left with the last batch alone: 256 runs of 10 s on two workers are 6 batches of 43,
    three rounds of two, where batches of the largest size (52) would be 5, and their third round one.

    Parameters
    ----------
    scenarios : sequence of Scenario
        The runs.
    workers : int
        How many batches run at once.

    Returns
    -------
    (list of list of int, list of int)
        The batches (indices into ``scenarios``) and the runs that must run alone (:func:`unsupported`).
    """
    groups: dict[tuple[Any, ...], list[int]] = {}
    single = []
    for i, scenario in enumerate(scenarios):
        if unsupported(scenario) is None:
            groups.setdefault(batch_key(scenario), []).append(i)
        else:
            single.append(i)
    cut = []
    for members in groups.values():
        largest = max(1, BATCH_RUN_TICKS // (scenarios[members[0]].ticks + 1))
        count = -(-len(members) // largest)
        count = min(len(members), -(-count // workers) * workers)
        cut += [part.tolist() for part in np.array_split(np.array(members), count)]
    return cut, single


def run_many(
    scenarios: Sequence[Scenario],
    result: Callable[[int, BatchRun], Any] = lambda _, run: summary_of(run),
    alone: Callable[[int, Scenario], Any] = lambda _, scenario: summary_alone(scenario),
    threads: int = 1,
    progress: Callable[[float], None] | None = None,
    into: list[Any] | None = None,
    events: str = "scalar",
) -> list[Any]:
    """Run scenarios in batches (:func:`batches`) on ``threads`` threads.

    A batch that fails (any exception) has its runs run alone, so that one run's failure is its own.
    On Ctrl-C the batches in progress stop at their next slice of ticks, and KeyboardInterrupt is raised
    once they have; the results taken by then are in ``into``.

    Parameters
    ----------
    scenarios : sequence of Scenario
        The runs, in any mix.
    result : callable
        ``result(i, run)``: what to keep of batched run i (by default its summary); the batch's arrays
        are dropped once every run of it has been taken. Called on the calling thread, as each batch
        finishes, while the threads run the next batches.
    alone : callable
        ``alone(i, scenario)``: the same for a run the batch does not support, by default its summary
        from :func:`scenarios.offline.run_offline`.
    threads : int
        Batches run on this many threads (the compiled loop releases the interpreter lock).
    progress : callable, optional
        Called with the fraction of the runs done, as batches finish.
    into : list, optional
        Where to put the results (one slot per scenario), as they come.
    events : str
        How ticks with an event inside them are stepped (see :func:`simulate`).

    Returns
    -------
    list
        One result per scenario, in order (``into`` when given).
    """
    # Imported here, before the threads: its import hides scipy.linalg from the whole process for a moment
    # (compiled._import_arraymath), which no other thread may be importing then.
    from scenarios.batch import compiled  # noqa: F401

    with single_threaded_blas():  # the models' exponentials, as in simulate
        return _run_many(scenarios, result, alone, threads, progress, into, events)


def _run_many(scenarios: Sequence[Scenario], result: Callable[[int, BatchRun], Any],
              alone: Callable[[int, Scenario], Any], threads: int, progress: Callable[[float], None] | None,
              into: list[Any] | None, events: str) -> list[Any]:
    from concurrent.futures import ThreadPoolExecutor, as_completed

    results = into if into is not None else [None] * len(scenarios)
    cut, single = batches(scenarios, max(1, threads))
    cancel = threading.Event()
    done = 0

    def finished(count: int) -> None:
        nonlocal done
        done += count
        if progress is not None:
            progress(done / len(scenarios))

    def run_batch(members: list[int]) -> list[BatchRun] | None:
        try:
            return simulate([scenarios[i] for i in members], cancel=cancel, events=events)
        except BatchCancelled:  # after Ctrl-C, which no longer takes results
            raise
        except Exception:  # one run's failure must not take its batch with it: each will run alone
            return None

    pool = ThreadPoolExecutor(max_workers=max(1, threads))
    try:
        futures = {pool.submit(run_batch, members): members for members in cut}
        for i in single:
            results[i] = alone(i, scenarios[i])
            finished(1)
        # The results are taken here while the pool's threads go on to the next batches: taking them is
        # Python (the summary, its file), which would otherwise hold the interpreter lock on a batch's
        # thread while the other threads' compiled loops wait for the lock between their calls.
        for future in as_completed(futures):
            # Popped, and the runs let go once taken: a future keeps its result, and a batch's arrays
            # (some 160 bytes a run-tick) would otherwise all stay until the last batch is done.
            members, runs = futures.pop(future), future.result()
            future = None
            if runs is None:
                for i in members:
                    results[i] = alone(i, scenarios[i])
            else:
                for i, run in zip(members, runs, strict=True):
                    results[i] = result(i, run)
            runs = run = None
            finished(len(members))
    except KeyboardInterrupt:
        cancel.set()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return results


def summary_alone(scenario: Scenario) -> dict[str, Any]:
    """The summary of a run by the single-run engine (a run the batch does not support).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    dict
        Its summary.
    """
    from scenarios.offline import run_offline

    return summarize(run_offline(scenario).trace, scenario, "offline")
