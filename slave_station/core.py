"""The slave station's core: switching controller, slave robot and environment, one tick at a time.

Pure and deterministic: no clocks, no I/O. A runtime calls :meth:`SlaveCore.step` once per tick with the
newest master sample it has, and reads the outputs (the held estimate, the force to display, the true
F_E for the recording) at each tick boundary. The slave's continuous-time loop, including the stiff
phase-1 observer, is integrated exactly (:mod:`common.exact_flow`).

Within a tick the master sample (x_M, v_M) is extrapolated as x_M + v_M (t - t_k), v_M held: the PD law
then sees a position that moves with the master instead of a staircase.

The safe state (``step(..., safe=True)``, used by the real-time station's watchdog and emergency stop)
replaces the switching controller by a PD hold at the given position, saturated at
``safety.hold_force_limit_N``; the memory and the tick mean are left alone while it lasts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.config import Scenario
from common.controller import (
    ESTIMATION,
    SAFE_HOLD,
    TRACKING,
    SwitchingSchedule,
    control_law,
    displayed_force_N,
    hold_law,
)
from common.exact_flow import (
    AFFINE,
    CONSTANT,
    CUBIC,
    DEFAULT_LEVELS,
    NODES,
    ModalFlow,
    ModeFunction,
    TickPieces,
)
from common.models import WallModel
from common.signals import environment_time_signal, environment_walls

_NO_SATURATION, _HIGH, _LOW = 0, 1, 2


class SlaveCore:
    """Controller C, slave plant m_S x_S'' = F_E + u, and environment F_E.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    levels : int
        Binary subdivisions of a tick for locating contact and saturation changes.
    """

    def __init__(self, scenario: Scenario, levels: int = DEFAULT_LEVELS) -> None:
        controller = scenario.controller
        self._schedule = SwitchingSchedule(scenario.period_ticks, scenario.estimation_ticks)
        self._feedback = controller.feedback
        self._k0 = controller.K0
        self._tick_s = scenario.tick_s
        self._force = environment_time_signal(scenario.environment)
        self._walls = [WallModel.from_config(w) for w in environment_walls(scenario.environment)]
        actuator = scenario.plant.slave_force_limit_N
        hold_limit = scenario.safety.hold_force_limit_N
        hold_damping = scenario.safety.hold_damping(controller.K1, controller.mass_range_kg[1])
        # law per phase: (state gains, input gains, force limit or None)
        laws = {
            ESTIMATION: (*control_law(ESTIMATION, controller), actuator),
            TRACKING: (*control_law(TRACKING, controller), actuator),
            SAFE_HOLD: (*hold_law(controller.K1, hold_damping), min(hold_limit, actuator or hold_limit)),
        }
        mass = scenario.plant.slave_mass_kg
        systems = []
        self._modes: dict[tuple[int, int, int], int] = {}
        for phase, (kx, kw, limit) in laws.items():
            saturations = (_NO_SATURATION,) if limit is None else (_NO_SATURATION, _HIGH, _LOW)
            for contacts in range(1 << len(self._walls)):
                for saturation in saturations:
                    self._modes[phase, contacts, saturation] = len(systems)
                    systems.append(self._system(mass, kx, kw, limit, contacts, saturation))
        self._flow = ModalFlow(systems, (AFFINE, CONSTANT, CUBIC, CONSTANT), self._tick_s, levels)
        self._pieces = TickPieces(self._force.breakpoints, self._tick_s, self._flow.units)
        self._mode_functions = {phase: self._mode_function(phase, *law) for phase, law in laws.items()}
        self._state_dependent = {
            phase: bool(self._walls) or law[2] is not None for phase, law in laws.items()
        }
        self._state: tuple[float, ...] = (0.0, 0.0)
        self._phase_one_tick_mean_N: float | None = None
        self.tick = 0
        self.held_estimate_N = 0.0

    def _system(
        self, mass_kg: float, kx: np.ndarray, kw: np.ndarray, limit: float | None, contacts: int,
        saturation: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        a = np.array([[0.0, 1.0], [0.0, 0.0]])
        b = np.zeros((2, 4))
        b[1, 2] = 1.0
        for i, wall in enumerate(self._walls):
            if contacts >> i & 1:
                a[1, 0] -= wall.stiffness_N_per_m
                a[1, 1] -= wall.damping_Ns_per_m
                b[1, 3] += wall.stiffness_N_per_m * wall.position_m
        if saturation == _NO_SATURATION:
            a[1] += kx
            b[1] += kw
        else:
            b[1, 3] += (1.0 if saturation == _HIGH else -1.0) * float(limit or 0.0)
        a[1] /= mass_kg
        b[1] /= mass_kg
        return a, b

    def _mode_function(self, phase: int, kx: np.ndarray, kw: np.ndarray, limit: float | None) -> ModeFunction:
        walls, modes = self._walls, self._modes
        kx0, kx1 = float(kx[0]), float(kx[1])
        kw_list = [float(k) for k in kw]

        def mode_of(state: Sequence[float], inputs: Sequence[float]) -> int:
            x, v = state
            contacts = 0
            for i, wall in enumerate(walls):
                if wall.in_contact(x, v):
                    contacts |= 1 << i
            saturation = _NO_SATURATION
            if limit is not None:
                u = kx0 * x + kx1 * v + sum(k * w for k, w in zip(kw_list, inputs, strict=True))
                saturation = _HIGH if u > limit else _LOW if u < -limit else _NO_SATURATION
            return modes[phase, contacts, saturation]

        return mode_of

    def step(self, master_position_m: float, master_velocity_m_per_s: float, safe: bool = False) -> None:
        """Advance one tick, tracking the given master sample.

        Parameters
        ----------
        master_position_m, master_velocity_m_per_s : float
            The newest master state the station has (held between arrivals); in the safe state, the
            position to hold and zero.
        safe : bool
            Run the safe state's bounded hold instead of the switching controller for this tick.
        """
        tick = self.tick
        phase = SAFE_HOLD if safe else self._schedule.phase(tick)
        t_start = tick * self._tick_s
        force = self._force
        segments = []
        for units, t_a, t_b in self._pieces.pieces(tick):
            span = t_b - t_a
            segments.append((units, (
                master_position_m + master_velocity_m_per_s * (t_a - t_start),
                master_position_m + master_velocity_m_per_s * (t_b - t_start),
                master_velocity_m_per_s,
                force.value(t_a),
                force.value(t_a + NODES[1] * span),
                force.value(t_a + NODES[2] * span),
                force.left_value(t_b),
                1.0,
            )))
        position_before = self._state[0]
        mode_of = self._mode_functions[phase]
        if self._state_dependent[phase] or len(segments) > 1:
            self._state = self._flow.advance(self._state, segments, mode_of)
        else:
            features = segments[0][1]
            self._state = self._flow.step(mode_of(self._state, features), self._state, features)
        # The safe hold says nothing about F_E: it leaves the tick mean and the memory as they were.
        if phase == ESTIMATION:
            self._phase_one_tick_mean_N = self._k0 * (self._state[0] - position_before) / self._tick_s
        elif phase == TRACKING:
            self._phase_one_tick_mean_N = None
        if self._schedule.ends_estimation(tick) and not safe:
            self.held_estimate_N = self.instantaneous_estimate_N
        self.tick = tick + 1

    @property
    def flow(self) -> ModalFlow:
        """The exact integrator; its inputs are :data:`common.controller.SLAVE_INPUTS`."""
        return self._flow

    def mode(self, phase: int, contacts: int = 0, saturation: int = _NO_SATURATION) -> int:
        """The flow's mode index for a phase, a set of walls in contact (bit i: wall i) and a saturation.

        Parameters
        ----------
        phase : int
            ``ESTIMATION``, ``TRACKING`` or ``SAFE_HOLD``.
        contacts : int
            Bit mask of the walls in contact.
        saturation : int
            0 linear, 1 at +limit, 2 at -limit (only for laws with a force limit).

        Returns
        -------
        int
            Index into ``flow.maps``.
        """
        return self._modes[phase, contacts, saturation]

    @property
    def state(self) -> tuple[float, float]:
        """(x_S, v_S) at the current tick boundary."""
        return self._state[0], self._state[1]

    @property
    def phase(self) -> int:
        """The phase of the tick about to run."""
        return self._schedule.phase(self.tick)

    @property
    def cycle(self) -> int:
        """The period index of the tick about to run."""
        return self._schedule.cycle(self.tick)

    @property
    def instantaneous_estimate_N(self) -> float:
        """The observer's live estimate K0 v_S (meaningful in phase 1)."""
        return self._k0 * self._state[1]

    @property
    def display_force_N(self) -> float:
        """The force the master should display over the coming tick, for the feedback variant."""
        return displayed_force_N(self._feedback, self.held_estimate_N, self._phase_one_tick_mean_N)

    @property
    def environment_force_N(self) -> float:
        """The true F_E at the current tick boundary (ground truth, for recording and metrics)."""
        x, v = self.state
        t = self.tick * self._tick_s
        return self._force.value(t) + sum(w.force_N(x, v) for w in self._walls)
