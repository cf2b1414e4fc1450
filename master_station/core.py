"""The master station's core: the emulated operator and the master robot, one tick at a time.

Pure and deterministic: no clocks, no I/O. A runtime calls :meth:`MasterCore.step` once per tick with the
feedback force to display over that tick (held between arrivals), and publishes the state at each tick
boundary. The operator's saturation is located inside the tick (:mod:`common.exact_flow`), so the
integration is exact for the piecewise-linear model.
"""

from __future__ import annotations

from collections.abc import Sequence

from common.config import Scenario
from common.exact_flow import CONSTANT, CUBIC, DEFAULT_LEVELS, NODES, ModalFlow, TickPieces, feature_builder
from common.plant import (
    MASTER_INPUTS,
    Friction,
    JointFriction,
    OperatorModel,
    Saturation,
    master_loop,
    saturation_of,
)
from common.signals import reference_signal

#: The exact integrator's input channels, :data:`common.plant.MASTER_INPUTS` with their kinds: x_ref is
#: fitted by a cubic, the displayed force is held over the tick, and the constant channel is constant.
MASTER_CHANNELS = tuple(zip(MASTER_INPUTS, (CUBIC, CONSTANT, CONSTANT), strict=True))


class MasterCore:
    """Operator F_H = sat(H(s)(x_ref - x_M)) and master plant m_M x_M'' = F_H + F_fb.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    levels : int
        Binary subdivisions of a tick for locating saturation changes.
    """

    def __init__(self, scenario: Scenario, levels: int = DEFAULT_LEVELS) -> None:
        self._tick_s = scenario.tick_s
        self._operator = OperatorModel.from_config(scenario.operator)
        self._reference = reference_signal(scenario.operator.reference)
        self._friction = JointFriction.from_config(scenario.plant, "master")
        sliding = self._friction.modes
        # Mode saturation * len(sliding) + friction: without dry friction, the saturation alone.
        self._flow = ModalFlow(
            [master_loop(scenario.plant.master_mass_kg, self._operator, saturation, self._friction, mode)
             for saturation in Saturation for mode in sliding],
            [kind for _, kind in MASTER_CHANNELS],
            self._tick_s,
            levels,
        )
        self._sliding = len(sliding)
        self._features = feature_builder(MASTER_CHANNELS)
        self._pieces = TickPieces(self._reference.breakpoints, self._tick_s, self._flow.units)
        self._state: tuple[float, ...] = (0.0, 0.0, 0.0)
        self.tick = 0

    def _mode_of(self, state: Sequence[float], inputs: Sequence[float]) -> int:
        operator = self._operator
        linear = operator.linear_force_N(inputs[0] - state[0], state[2])
        saturation = saturation_of(linear, operator.force_limit_N)
        if self._sliding == 1:
            return saturation
        operator_force = (linear if saturation == Saturation.LINEAR
                          else saturation.sign * operator.force_limit_N)
        return saturation * self._sliding + self._friction.direction(state[1], operator_force + inputs[1])

    def _settle(self, left: int, state: Sequence[float], inputs: Sequence[float]) -> Sequence[float]:
        """A master that stops sliding sticks, its velocity exactly zero (:meth:`JointFriction.settled`)."""
        operator = self._operator
        net = operator.force_N(inputs[0] - state[0], state[2]) + inputs[1]
        velocity = self._friction.settled(Friction(left % self._sliding), state[1], net)
        return (state[0], 0.0, state[2]) if velocity == 0.0 else state

    def step(self, feedback_force_N: float) -> None:
        """Advance one tick with the given feedback force applied to the master.

        Parameters
        ----------
        feedback_force_N : float
            The force displayed to the operator over this tick.
        """
        reference, features = self._reference, self._features
        segments = []
        for units, t_a, t_b in self._pieces.pieces(self.tick):
            span = t_b - t_a
            segments.append((units, features(
                reference_m=(reference.value(t_a), reference.value(t_a + NODES[1] * span),
                             reference.value(t_a + NODES[2] * span), reference.left_value(t_b)),
                feedback_force_N=feedback_force_N,
                one=1.0,
            )))
        self._state = self._flow.advance(self._state, segments, self._mode_of,
                                         self._settle if self._sliding > 1 else None)
        self.tick += 1

    @property
    def flow(self) -> ModalFlow:
        """The exact integrator; its inputs are :data:`common.plant.MASTER_INPUTS`."""
        return self._flow

    @property
    def state(self) -> tuple[float, float, float]:
        """(x_M, v_M, z) at the current tick boundary; z is the operator's lag-filter state."""
        x, v, z = self._state
        return x, v, z

    @state.setter
    def state(self, value: Sequence[float]) -> None:
        """Put the core in a given state at its current tick (a batch engine hands it one run's tick)."""
        self._state = tuple(value)

    @property
    def reference_m(self) -> float:
        """x_ref at the current tick boundary."""
        return self._reference.value(self.tick * self._tick_s)

    @property
    def operator_force_N(self) -> float:
        """F_H at the current tick boundary."""
        x, _, z = self.state
        return self._operator.force_N(self.reference_m - x, z)
