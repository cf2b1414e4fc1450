"""What the batch engine needs of each run, read from the same code the single-run engine runs.

Nothing here writes an equation again: the maps are the cores' own (:class:`master_station.core.
MasterCore` and :class:`slave_station.core.SlaveCore`, built with ``levels=0`` so that only the
whole-tick map of each mode is computed; it is the same map a full core steps with), the law is read
through its interface (its register updates and outputs are recorded as programs,
:mod:`scenarios.batch.program`), and the inputs' features are the cores' own calls to the signals, made
once per distinct signal for all the ticks of a run.

Models are cached by the settings they depend on, so that the runs of a sweep that share a master, a
slave or a signal build it once.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import msgspec
import numpy as np

from common.config import Limits, Link, Operator, Scenario
from common.control_law import SENSED
from common.exact_flow import DEFAULT_LEVELS, NODES, TickPieces
from common.plant import OperatorModel, Saturation
from common.signals import Signal, environment_time_signal, reference_signal
from master_station.core import MasterCore
from scenarios.batch.program import pack, record
from slave_station.core import SlaveCore

T = TypeVar("T")

#: Most walls one run may have (:data:`common.config.MAX_WALLS`), for the arrays' shapes.
WALL_SLOTS = 4


@dataclass(frozen=True)
class MasterModel:
    """The master's whole-tick maps per saturation mode and the operator's force law."""

    maps: np.ndarray  # (3, 3, 9)
    operator: np.ndarray  # direct, filtered, limit


@dataclass(frozen=True)
class SlaveModel:
    """The slave's whole-tick maps per drive mode, its mode functions' data, and its law as matrices."""

    maps: np.ndarray  # (modes, n, n + 8)
    modes: np.ndarray  # (law modes, contacts, saturations): the drive's mode index
    state_dependent: np.ndarray  # per law mode: walls or a limit, so that the mode may change in a tick
    force_state: np.ndarray  # per law mode: the force law's gains on X ...
    force_input: np.ndarray  # ... and on the inputs
    force_limit: np.ndarray  # per law mode: the actuator's limit (NaN: none)
    walls: np.ndarray  # (WALL_SLOTS, 4): position, stiffness, damping, side
    wall_count: int
    law_mode: np.ndarray  # per tick of the law's period
    #: The law's methods recorded (:mod:`scenarios.batch.program`), packed: the register update of each
    #: tick of the period (from X before, X after and the registers), then the displayed force of each
    #: tick, then the held estimate and the live estimate.
    programs: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    registers: int

    @property
    def shape(self) -> tuple[int, int]:
        """The size of the slave loop's state and the number of registers."""
        return self.maps.shape[1], self.registers


@dataclass(frozen=True)
class SignalTable:
    """A signal over the ticks of a run, as a core reads it."""

    value: np.ndarray  # at each boundary t_k
    features: np.ndarray  # (ticks, 4): the cubic's node values over tick k, as one piece
    special: np.ndarray  # tick k is not one piece from t_k to t_{k+1} (a breakpoint inside it)


def _key(struct: object) -> bytes:
    return msgspec.json.encode(struct)


#: Built models and tables by key; a sweep's runs share them, so they are few.
_CACHE: dict[tuple[str, bytes], object] = {}
#: Least-recently built entries are dropped past this many.
CACHE_ENTRIES = 2048


def _cached(kind: str, key: bytes, build: Callable[[], T]) -> T:
    """The entry of ``(kind, key)``, built on first use (two threads may both build it: the same)."""
    found = _CACHE.get((kind, key))
    if found is None:
        found = build()
        if len(_CACHE) >= CACHE_ENTRIES:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[kind, key] = found
    return found  # type: ignore[return-value]


def master_model(scenario: Scenario) -> MasterModel:
    """The master's model of a scenario (cached by mass, operator and rate).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    MasterModel
        The model.
    """
    key = _key((scenario.plant.master_mass_kg, scenario.operator, scenario.timing))
    return _cached("master", key, lambda: _master_model(scenario))


def _master_model(scenario: Scenario) -> MasterModel:
    core = MasterCore(scenario, levels=0)
    model = OperatorModel.from_config(scenario.operator)
    maps = np.array([core.flow.compact[mode] for mode in Saturation])
    return MasterModel(maps, np.array([model.direct_N_per_m, model.filtered_N_per_m, model.force_limit_N]))


def master_levels(scenario: Scenario) -> np.ndarray:
    """The master's maps over the tick and its binary fractions, per mode (cached as the model is).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    ndarray, shape (modes, levels + 1, 3, 15)
        ``ModalFlow.maps`` of a full master core.
    """
    key = _key((scenario.plant.master_mass_kg, scenario.operator, scenario.timing))
    return _cached("master levels", key, lambda: np.array(MasterCore(scenario).flow.maps))


def slave_levels(scenario: Scenario) -> np.ndarray:
    """The slave drive's maps over the tick and its binary fractions, per mode (cached).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    ndarray, shape (modes, levels + 1, n, n + 16)
        ``ModalFlow.maps`` of a full slave core's drive.
    """
    return _cached("slave levels", slave_key(scenario), lambda: np.array(SlaveCore(scenario).drive.flow.maps))


def slave_key(scenario: Scenario) -> bytes:
    """What the slave's model depends on: everything but the master, the operator, the link and the run.

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    bytes
        The key.
    """
    plant = msgspec.structs.replace(scenario.plant, master_mass_kg=1.0)
    return _key(msgspec.structs.replace(scenario, name="", seed=0, duration_s=scenario.tick_s, link=Link(),
                                        limits=Limits(), operator=Operator(), plant=plant))


def slave_model(scenario: Scenario) -> SlaveModel:
    """The slave's model of a scenario (cached by :func:`slave_key`).

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    SlaveModel
        The model.
    """
    return _cached("slave", slave_key(scenario), lambda: _slave_model(scenario))


#: What a law senses besides the slave's state, which the batch does not model: a law whose arithmetic
#: reads it (program.record raises NotRecordableError on any use) runs in the single-run engine.
_UNSENSED = (None,) * len(SENSED)


def _slave_model(scenario: Scenario) -> SlaveModel:
    core = SlaveCore(scenario, levels=0)
    drive, law = core.drive, core.law
    n = next(iter(drive.laws.values())).control.size
    law_modes = max(drive.laws) + 1
    contacts = 1 << len(drive.walls)
    modes = np.zeros((law_modes, 1 << WALL_SLOTS, len(Saturation)), dtype=np.int64)
    dependent = np.zeros(law_modes, dtype=np.bool_)
    force_state = np.zeros((law_modes, n))
    force_input = np.zeros((law_modes, 4))
    force_limit = np.full(law_modes, np.nan)
    for mode, force_law in drive.laws.items():
        limited = force_law.limit_N is not None
        for contact in range(contacts):
            for saturation in Saturation if limited else (Saturation.LINEAR,):
                modes[mode, contact, saturation] = drive.flow_mode(mode, contact, saturation)
        dependent[mode] = bool(drive.walls) or limited
        force_state[mode] = force_law.control.force_state
        force_input[mode] = force_law.control.force_input
        if limited:
            force_limit[mode] = force_law.limit_N
    walls = np.zeros((WALL_SLOTS, 4))
    for i, wall in enumerate(drive.walls):
        walls[i] = wall.position_m, wall.stiffness_N_per_m, wall.damping_Ns_per_m, wall.side
    count, period = len(law.registers), law.period_ticks
    ticks = range(period)
    return SlaveModel(
        maps=np.array(drive.flow.compact), modes=modes, state_dependent=dependent, force_state=force_state,
        force_input=force_input, force_limit=force_limit, walls=walls, wall_count=len(drive.walls),
        law_mode=np.array([law.mode(k) for k in ticks], dtype=np.int64),
        programs=pack([*(record(lambda b, a, r, k=k: law.update(k, b, a, r, _UNSENSED), n, n, count)
                         for k in ticks),
                       *(record(lambda r, k=k: law.display_force_N(k, r), count) for k in ticks),
                       record(law.held_estimate_N, count),
                       record(lambda s: law.instantaneous_estimate_N(s, _UNSENSED), n)]),
        registers=count,
    )


def reference_table(scenario: Scenario, cancel: threading.Event | None = None) -> SignalTable:
    """The operator's reference over the run's ticks (cached).

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    cancel : threading.Event, optional
        Once set, the table is abandoned at its next block of ticks (:class:`BatchCancelled`).

    Returns
    -------
    SignalTable
        x_ref at each boundary and its features over each tick.
    """
    key = _key((scenario.operator.reference, scenario.timing, scenario.ticks))
    return _cached("reference", key, lambda: _table(reference_signal(scenario.operator.reference),
                                                    scenario.tick_s, scenario.ticks, cancel))


def environment_table(scenario: Scenario, cancel: threading.Event | None = None) -> SignalTable:
    """The time part of F_E over the run's ticks (cached).

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    cancel : threading.Event, optional
        Once set, the table is abandoned at its next block of ticks (:class:`BatchCancelled`).

    Returns
    -------
    SignalTable
        F_t at each boundary and its features over each tick.
    """
    key = _key((scenario.environment, scenario.timing, scenario.ticks))
    return _cached("environment", key, lambda: _table(environment_time_signal(scenario.environment),
                                                      scenario.tick_s, scenario.ticks, cancel))


#: Ticks of a signal's table sampled at a time, between looks at the batch's cancel event.
TABLE_BLOCK_TICKS = 1 << 16


class BatchCancelled(Exception):  # noqa: N818 (a cancellation, not an error)
    """A batch was stopped by its cancel event."""


def _table(signal: Signal, tick_s: float, ticks: int, cancel: threading.Event | None) -> SignalTable:
    """Sample a signal as ``MasterCore.step`` and ``IdealDrive.advance`` do, for ticks 0 ... ticks."""
    count = ticks + 1
    features = np.empty((count, 4))
    for start in range(0, count, TABLE_BLOCK_TICKS):
        if cancel is not None and cancel.is_set():
            raise BatchCancelled
        # k h and (k + 1) h as the cores compute them (an int times a float is the float's product).
        k_float = np.arange(start, min(start + TABLE_BLOCK_TICKS, count), dtype=np.float64)
        t_a, t_b = k_float * tick_s, (k_float + 1.0) * tick_s
        span = t_b - t_a
        block = features[start:start + k_float.size]
        block[:, 0] = signal.values(t_a)
        block[:, 1] = signal.values(t_a + NODES[1] * span)
        block[:, 2] = signal.values(t_a + NODES[2] * span)
        block[:, 3] = signal.left_values(t_b)
    value = features[:, 0].copy()
    special = np.zeros(count, dtype=np.bool_)
    units = 1 << DEFAULT_LEVELS
    for breakpoint in signal.breakpoints:
        centre = int(breakpoint // tick_s)
        for k in range(max(centre - 1, 0), min(centre + 2, count)):
            pieces = TickPieces(signal.breakpoints, tick_s, units).pieces(k)
            special[k] |= pieces != [(units, k * tick_s, (k + 1) * tick_s)]
    return SignalTable(value, features, special)

