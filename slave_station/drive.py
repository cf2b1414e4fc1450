"""The slave robot as its controller drives it: one tick of the robot and its environment under a force law.

A drive (:class:`Drive`) takes, for each tick, the force law in force (a mode of the control law, or the
safe state's hold) and the master sample, and advances the robot to the next tick boundary.
:class:`IdealDrive` closes the law around the robot in continuous time, exactly, as the paper's analysis
does: it is the simulated robot of a drive whose control loop is infinitely fast. Its state is the slave
loop's X = (x_S, v_S, c), c the law's own states; it also simulates the environment (:mod:`common.plant`),
so it knows the true F_E.

Within a tick the master sample (x_M, v_M) is extrapolated as ``x_M + v_M (t - t_k)``, v_M held: the PD
law then sees a position that moves with the master instead of a staircase.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Protocol

from common.config import Scenario
from common.exact_flow import (
    AFFINE,
    CONSTANT,
    CUBIC,
    DEFAULT_LEVELS,
    NODES,
    ModalFlow,
    ModeFunction,
    TickPieces,
    feature_builder,
)
from common.plant import (
    SLAVE_INPUTS,
    Friction,
    JointFriction,
    LinearControl,
    Saturation,
    WallModel,
    saturation_of,
    slave_loop,
)
from common.signals import Signal, environment_time_signal, environment_walls

#: The exact integrator's input channels, :data:`common.plant.SLAVE_INPUTS` with their kinds: x_M moves
#: linearly over the tick, v_M is held, F_t is fitted by a cubic, and the constant channel is constant.
SLAVE_CHANNELS = tuple(zip(SLAVE_INPUTS, (AFFINE, CONSTANT, CUBIC, CONSTANT), strict=True))


class Drive(Protocol):
    """What the slave core asks of its robot: run a tick under a force law; the state; the true F_E.

    Attributes
    ----------
    state : tuple of float
        The true slave loop state X = (x_S, v_S, c) at the current boundary (ground truth).
    sensed_state : tuple of float
        X as the law sees it there, from which it updates its registers: the true X for the ideal drive,
        the encoder's reading and the velocity estimate for a sampled one
        (:class:`slave_station.sampled_drive.SampledDrive`).
    """

    state: tuple[float, ...]
    sensed_state: tuple[float, ...]

    def advance(self, tick: int, mode: int, master_position_m: float, master_velocity_m_per_s: float) -> None:
        """Advance one tick under the force law of ``mode``, tracking the master sample."""
        ...

    def environment_force_N(self, tick: int) -> float:
        """The true F_E at boundary ``tick`` (ground truth)."""
        ...


@dataclass(frozen=True)
class ForceLaw:
    """A linear force law and the actuator limit that bounds it (None: unbounded)."""

    control: LinearControl
    limit_N: float | None


class IdealDrive:
    """The slave robot and its environment, with the force law closed in continuous time.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (mass, environment, tick).
    laws : mapping of int to ForceLaw
        The force law of each mode the drive will be asked to run.
    levels : int
        Binary subdivisions of a tick for locating contact and saturation changes.
    tick_s : float, optional
        The length of the steps :meth:`advance` takes; default the scenario's tick (the simulated robot of
        a sampled drive steps by its samples, :class:`slave_station.robot.SimulatedRobot`).
    """

    def __init__(
        self, scenario: Scenario, laws: Mapping[int, ForceLaw], levels: int = DEFAULT_LEVELS,
        tick_s: float | None = None,
    ) -> None:
        self._tick_s = scenario.tick_s if tick_s is None else tick_s
        #: The force law of each mode, as given.
        self.laws = dict(laws)
        self._force = environment_time_signal(scenario.environment)
        self.walls = tuple(WallModel.from_config(w) for w in environment_walls(scenario.environment))
        #: The slave joint's friction and weight.
        self.friction = JointFriction.from_config(scenario.plant, "slave")
        mass = scenario.plant.slave_mass_kg
        systems = []
        self._modes: dict[tuple[int, int, Saturation, Friction], int] = {}
        #: The force law and the friction mode of each of the integrator's modes.
        self._flow_modes: list[tuple[ForceLaw, Friction]] = []
        for mode, law in laws.items():
            saturations = (Saturation.LINEAR,) if law.limit_N is None else tuple(Saturation)
            for contacts in range(1 << len(self.walls)):
                for saturation in saturations:
                    for sliding in self.friction.modes:
                        self._modes[mode, contacts, saturation, sliding] = len(systems)
                        self._flow_modes.append((law, sliding))
                        systems.append(slave_loop(mass, self.walls, contacts, law.control, saturation,
                                                  law.limit_N, self.friction, sliding))
        self.flow = ModalFlow(systems, [kind for _, kind in SLAVE_CHANNELS], self._tick_s, levels)
        self._features = feature_builder(SLAVE_CHANNELS)
        self._pieces = TickPieces(self._force.breakpoints, self._tick_s, self.flow.units)
        self._mode_functions = {mode: self._mode_function(mode, law) for mode, law in laws.items()}
        self._settle = self._settle_state if self.friction.dry else None
        self._state_dependent = {mode: bool(self.walls) or law.limit_N is not None or self.friction.dry
                                 for mode, law in laws.items()}
        self.state: tuple[float, ...] = (0.0,) * next(iter(laws.values())).control.size

    @property
    def sensed_state(self) -> tuple[float, ...]:
        """The law sees the true state."""
        return self.state

    @property
    def time_force(self) -> Signal:
        """F_t, the environment's time-dependent force."""
        return self._force

    def _contacts(self, position_m: float, velocity_m_per_s: float) -> int:
        """The bit mask of the walls in contact."""
        contacts = 0
        for i, wall in enumerate(self.walls):
            if wall.in_contact(position_m, velocity_m_per_s):
                contacts |= 1 << i
        return contacts

    def _environment_N(self, time_force_N: float, position_m: float, velocity_m_per_s: float) -> float:
        """F_E: its time part and the walls' forces."""
        return time_force_N + sum(w.force_N(position_m, velocity_m_per_s) for w in self.walls)

    @staticmethod
    def _actuator(law: ForceLaw, state: Sequence[float], inputs: Sequence[float]) -> tuple[Saturation, float]:
        """The actuator's saturation under a force law, and the force it applies."""
        force = law.control.force_N(state, inputs)
        if law.limit_N is None:
            return Saturation.LINEAR, force
        saturation = saturation_of(force, law.limit_N)
        return saturation, force if saturation == Saturation.LINEAR else saturation.sign * law.limit_N

    def _net_N(self, law: ForceLaw, state: Sequence[float], inputs: Sequence[float]) -> float:
        """The force on the joint of everything but its friction and weight: F_E and the actuator's."""
        return self._environment_N(inputs[2], state[0], state[1]) + self._actuator(law, state, inputs)[1]

    def _mode_function(self, mode: int, law: ForceLaw) -> ModeFunction:
        modes, friction, limited = self._modes, self.friction, law.limit_N is not None

        def mode_of(state: Sequence[float], inputs: Sequence[float]) -> int:
            contacts = self._contacts(state[0], state[1])
            # Only a limited actuator's saturation and dry friction's mode need the forces.
            saturation = self._actuator(law, state, inputs)[0] if limited else Saturation.LINEAR
            sliding = (friction.direction(state[1], self._net_N(law, state, inputs)) if friction.dry
                       else Friction.FORWARD)
            return modes[mode, contacts, saturation, sliding]

        return mode_of

    def _settle_state(self, left: int, state: Sequence[float], inputs: Sequence[float]) -> Sequence[float]:
        """A slide that ends sticks, its velocity exactly zero (:meth:`JointFriction.settled`)."""
        law, sliding = self._flow_modes[left]
        at_rest = (state[0], 0.0, *state[2:])
        velocity = self.friction.settled(sliding, state[1], self._net_N(law, at_rest, inputs))
        return at_rest if velocity == 0.0 else state

    def flow_mode(self, mode: int, contacts: int = 0, saturation: Saturation = Saturation.LINEAR,
                  sliding: Friction = Friction.FORWARD) -> int:
        """The exact integrator's mode index for a force law, walls in contact, a saturation and friction.

        Parameters
        ----------
        mode : int
            The force law's mode.
        contacts : int
            Bit mask of the walls in contact.
        saturation : Saturation
            The actuator's saturation (only for laws with a limit).
        sliding : Friction
            The joint's friction mode (only with dry friction).

        Returns
        -------
        int
            Index into ``flow.maps``.
        """
        return self._modes[mode, contacts, saturation, sliding]

    def advance(self, tick: int, mode: int, master_position_m: float, master_velocity_m_per_s: float,
                applied_force_N: float = 0.0) -> None:
        """Advance one tick under one force law, tracking the given master sample.

        Parameters
        ----------
        tick : int
            The tick about to run (ticks come in increasing order).
        mode : int
            The force law in force.
        master_position_m, master_velocity_m_per_s : float
            The master sample at the tick's start.
        applied_force_N : float
            A force held on the joint over the tick beside the law's: it enters as the environment's time
            force does (a cubic through constant values is that constant), so the drive's maps carry it.
        """
        t_start = tick * self._tick_s
        force, features = self._force, self._features
        segments = []
        for units, t_a, t_b in self._pieces.pieces(tick):
            span = t_b - t_a
            segments.append((units, features(
                master_position_m=(master_position_m + master_velocity_m_per_s * (t_a - t_start),
                                   master_position_m + master_velocity_m_per_s * (t_b - t_start)),
                master_velocity_m_per_s=master_velocity_m_per_s,
                environment_time_force_N=(
                    force.value(t_a) + applied_force_N,
                    force.value(t_a + NODES[1] * span) + applied_force_N,
                    force.value(t_a + NODES[2] * span) + applied_force_N,
                    force.left_value(t_b) + applied_force_N),
                one=1.0,
            )))
        mode_of = self._mode_functions[mode]
        if self._state_dependent[mode] or len(segments) > 1:
            self.state = self.flow.advance(self.state, segments, mode_of, self._settle)
        else:
            features = segments[0][1]
            self.state = self.flow.step(mode_of(self.state, features), self.state, features)

    def environment_force_N(self, tick: int) -> float:
        """The true F_E at boundary ``tick`` (ground truth, for the recording and the metrics).

        Parameters
        ----------
        tick : int
            The boundary index.

        Returns
        -------
        float
            F_E in newtons.
        """
        return self._environment_N(self._force.value(tick * self._tick_s), self.state[0], self.state[1])
