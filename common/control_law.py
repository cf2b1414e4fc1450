"""The interface between the slave and its control law: modes, force laws, registers, and what a law senses.

A control law tells the slave, for every tick, which of its *modes* is in force and the linear force
law of that mode (:class:`common.plant.LinearControl`, which the exact integrator closes around the slave
robot); and what it does at each tick boundary with the *registers* it keeps (a memory, a tick mean),
from which the estimate and the displayed force are read. The slave core, the stability analysis and
the message builder use nothing else of a law.

Every method of a law that takes states or registers is linear in them (for fixed tick and mode), unless
the law says otherwise (``linear`` false: the friction-compensated laws, whose estimate takes the sign
of the slave's velocity). The core calls them with floats; the stability analysis reads their matrices
by calling them on unit vectors (:func:`linear_map`), so each law is written once, as the arithmetic a
reader checks against the paper, and it refuses a law that is not linear.

The laws: :mod:`common.controller` (the paper's switching controller and our cruise variants) and
:mod:`common.observers` (a disturbance observer, a force sensor); :func:`common.controller.control_law`
picks the configured one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from common.plant import LinearControl

#: The switching controller's phases: 1 estimates the environmental force, 2 tracks the master. The
#: always-on laws (``dob``, ``force_sensor``) have the one mode ``TRACKING``: their PD is phase 2's.
ESTIMATION, TRACKING = 1, 2

#: A slave state (x_S, v_S, then the law's own states) or a register vector, as a law reads one.
Values = Sequence[float]

#: What a law senses over a tick besides the slave's state (:meth:`ControlLaw.update`): the master sample
#: the tick tracked (v_M is held over the tick), the environment's force on the slave at the tick's end,
#: and the noise of a force sensor's reading then (:meth:`ControlLaw.sensor_noise_N`). The stability
#: analysis takes the last two as exogenous, as it takes F_E.
SENSED = ("master_position_m", "master_velocity_m_per_s", "environment_force_N", "sensor_noise_N")


class ControlLaw(Protocol):
    """What the slave core asks of a control law (see the module docstring).

    Attributes
    ----------
    name : str
        The method, as in ``controller.method``.
    modes : tuple of int
        The modes the law uses; each has a :meth:`control`.
    registers : tuple of str
        The names of the values it keeps between ticks, all zero at the start, slowest first.
    period_ticks : int
        The length of the law's cycle in ticks: its modes and register updates repeat with it.
    linear : bool
        Whether its methods are linear in the states and registers (see the module docstring).
    nonlinearity : str
        For a law that is not linear, why, and what to analyse instead (empty for a linear one).
    """

    name: str
    linear: bool
    nonlinearity: str
    modes: tuple[int, ...]
    registers: tuple[str, ...]
    period_ticks: int

    def mode(self, tick: int) -> int:
        """The mode in force during the tick that starts at ``t_k = tick h``."""
        ...

    def cycle(self, tick: int) -> int:
        """The index of the law's cycle that the tick belongs to (0 for a law without cycles)."""
        ...

    def control(self, mode: int) -> LinearControl:
        """The linear force law (and the law's own state equations) of one mode."""
        ...

    def update(
        self, tick: int, before: Values, after: Values, registers: Values, sensed: Values
    ) -> tuple[float, ...]:
        """The registers at the end of a tick, from the slave state at its ends and :data:`SENSED` over it."""
        ...

    def sensor_noise_N(self, tick: int) -> float:
        """The noise of the force reading taken at boundary ``tick`` (0 for a law without a sensor)."""
        ...

    def held_estimate_N(self, registers: Values) -> float:
        """The estimate of F_E the slave holds, the one judged against the true force."""
        ...

    def display_force_N(self, tick: int, registers: Values) -> float:
        """The force the master should display from boundary ``tick`` on."""
        ...

    def instantaneous_estimate_N(self, state: Values, sensed: Values) -> float:
        """The live estimate from the true slave state and the last tick's :data:`SENSED` (ground truth)."""
        ...


class WithoutSensor:
    """The noise of a law without a force sensor: none."""

    def sensor_noise_N(self, tick: int) -> float:
        """No sensor: no noise.

        Parameters
        ----------
        tick : int
            The boundary.

        Returns
        -------
        float
            0.
        """
        return 0.0


def linear_map(function: Callable[..., tuple[float, ...] | float], *sizes: int) -> np.ndarray:
    """The matrix of a function that is linear in its vector arguments, read off unit vectors.

    Parameters
    ----------
    function : callable
        ``function(v_1, ..., v_j)`` of vectors of the given sizes, returning a float or a tuple of them.
    *sizes : int
        The length of each argument.

    Returns
    -------
    ndarray, shape (outputs, sum(sizes))
        M such that ``function(v_1, ..., v_j) = M @ concatenate(v_1, ..., v_j)``.
    """
    total = sum(sizes)
    columns = []
    for j in range(total):
        unit = [0.0] * total
        unit[j] = 1.0
        parts, at = [], 0
        for size in sizes:
            parts.append(unit[at : at + size])
            at += size
        columns.append(np.atleast_1d(np.asarray(function(*parts), dtype=float)))
    return np.column_stack(columns) + 0.0  # + 0.0: no negative zeros from products with a zero
