"""The slave's control laws behind one interface, and the paper's cyclic switching controller (Sec. 3).

A control law tells the slave, for every tick, which of its *modes* is in force and the linear force
law of that mode (:class:`common.plant.LinearControl`, which the exact integrator closes around the slave
robot); and what it does at each tick boundary with the *registers* it keeps (a memory, a tick mean),
from which the estimate and the displayed force are read. The slave core, the stability analysis and
the message builder use nothing else of a law.

Every method of a law that takes states or registers is linear in them (for fixed tick and mode). The
core calls them with floats; the stability analysis reads their matrices by calling them on unit vectors
(:func:`linear_map`), so each law is written once, as the arithmetic a reader checks against the paper.

**The switching controller.** Every period T the controller first estimates the environmental force
(phase 1, T0 long: the force observer ``u = -K0 v_S``, eq. (2), whose estimate ``K0 v_S`` converges to
F_E with time constant ``m / K0``, eq. (3)), stores the estimate at the end of phase 1 in a memory F_bar,
and then tracks the master with a PD law while the memory holds (phase 2, ``u = K1 (x_M - x_S) + K2 (v_M -
v_S)``). What the master is shown:

``held``
    the memory F_bar in both phases (the default). It is stable for every K2 >= 0 we tried, and
    transparent on average.
``continuous``
    eq. (1) literally: the live ``K0 v_S`` during phase 1, the memory during phase 2. Over a sampled link
    the live value cannot be sent as a point sample (its spike lasts about ``m / K0``, microseconds), so
    the tick mean of ``K0 v_S`` over each phase-1 tick, ``K0 (x_S(t + h) - x_S(t)) / h``, is sent instead:
    it carries the same impulse, and reaches the master one tick late. Unstable with the operator in the
    loop for many gains (at m = 0.1 kg: the linearised loop above K2 of about 5.4 N s/m, the paper's
    saturating step already above about 3).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np

from common.config import Controller, Scenario
from common.plant import LinearControl

#: The switching controller's phases: 1 estimates the environmental force, 2 tracks the master.
ESTIMATION, TRACKING = 1, 2

#: A slave state (x_S, v_S, then the law's own states) or a register vector, as a law reads one.
Values = Sequence[float]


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
    """

    name: str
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

    def update(self, tick: int, before: Values, after: Values, registers: Values) -> tuple[float, ...]:
        """The registers at the end of a tick, from the slave state at its start and end."""
        ...

    def held_estimate_N(self, registers: Values) -> float:
        """The estimate of F_E the slave holds, the one judged against the true force."""
        ...

    def display_force_N(self, tick: int, registers: Values) -> float:
        """The force the master should display from boundary ``tick`` on."""
        ...

    def instantaneous_estimate_N(self, state: Values) -> float:
        """The observer's live estimate from the true slave state (ground truth, for the recording)."""
        ...


class SwitchingLaw:
    """The paper's cyclic switching controller with the configured feedback variant.

    Parameters
    ----------
    controller : Controller
        The gains, the feedback variant.
    period_ticks, estimation_ticks : int
        T and T0 in ticks; ``0 < estimation_ticks < period_ticks``.
    tick_s : float
        The tick length h (for the continuous variant's tick mean).
    """

    name = "switching"
    modes = (ESTIMATION, TRACKING)

    def __init__(self, controller: Controller, period_ticks: int, estimation_ticks: int,
                 tick_s: float) -> None:
        self.K0, self.K1, self.K2 = controller.K0, controller.K1, controller.K2
        self.feedback = controller.feedback
        self.period_ticks, self.estimation_ticks = period_ticks, estimation_ticks
        self.tick_s = tick_s
        # The memory F_bar; the continuous variant also keeps the last phase-1 tick's mean of K0 v_S.
        self.registers = ("F_bar", "tick_mean") if self.feedback == "continuous" else ("F_bar",)

    def mode(self, tick: int) -> int:
        """Phase 1 (``ESTIMATION``) for the first T0 of each period, else phase 2 (``TRACKING``).

        Parameters
        ----------
        tick : int
            Tick index (any integer: the phases repeat with the period).

        Returns
        -------
        int
            The phase.
        """
        return ESTIMATION if tick % self.period_ticks < self.estimation_ticks else TRACKING

    def cycle(self, tick: int) -> int:
        """The index k of the period that the tick belongs to.

        Parameters
        ----------
        tick : int
            Tick index.

        Returns
        -------
        int
            ``tick // period_ticks``.
        """
        return tick // self.period_ticks

    def ends_estimation(self, tick: int) -> bool:
        """Whether phase 1 ends when this tick does, so that the memory takes the estimate then.

        Parameters
        ----------
        tick : int
            Tick index.

        Returns
        -------
        bool
            True for the last phase-1 tick of a period.
        """
        return tick % self.period_ticks == self.estimation_ticks - 1

    def control(self, mode: int) -> LinearControl:
        """Phase 1: the observer ``u = -K0 v_S`` (eq. (2)); phase 2: ``u = K1 (x_M - x_S) + K2 (v_M - v_S)``.

        Parameters
        ----------
        mode : int
            ``ESTIMATION`` or ``TRACKING``.

        Returns
        -------
        LinearControl
            The gains on (x_S, v_S) and on (x_M, v_M, F_t, 1).
        """
        if mode == ESTIMATION:
            return LinearControl(force_state=(0.0, -self.K0), force_input=(0.0, 0.0, 0.0, 0.0))
        return LinearControl(force_state=(-self.K1, -self.K2), force_input=(self.K1, self.K2, 0.0, 0.0))

    def update(self, tick: int, before: Values, after: Values, registers: Values) -> tuple[float, ...]:
        """At the end of phase 1 the memory takes ``K0 v_S``; a phase-1 tick's mean of ``K0 v_S`` is kept.

        Parameters
        ----------
        tick : int
            The tick that just ended.
        before, after : sequence of float
            (x_S, v_S) at its start and end.
        registers : sequence of float
            :attr:`registers` before it.

        Returns
        -------
        tuple of float
            The registers after it.
        """
        memory = self.K0 * after[1] if self.ends_estimation(tick) else registers[0]
        if self.feedback != "continuous":
            return (memory,)
        tick_mean = self.K0 * (after[0] - before[0]) / self.tick_s if self.mode(tick) == ESTIMATION else 0.0
        return memory, tick_mean

    def held_estimate_N(self, registers: Values) -> float:
        """The memory F_bar.

        Parameters
        ----------
        registers : sequence of float
            The registers.

        Returns
        -------
        float
            F_bar in newtons.
        """
        return registers[0]

    def display_force_N(self, tick: int, registers: Values) -> float:
        """The memory; for ``continuous``, after a phase-1 tick, that tick's mean of ``K0 v_S``.

        Parameters
        ----------
        tick : int
            The boundary from which the force is displayed.
        registers : sequence of float
            The registers.

        Returns
        -------
        float
            The force in newtons.
        """
        if self.feedback == "continuous" and self.mode(tick - 1) == ESTIMATION:
            return registers[1]
        return registers[0]

    def instantaneous_estimate_N(self, state: Values) -> float:
        """The observer's live estimate ``K0 v_S`` (meaningful in phase 1).

        Parameters
        ----------
        state : sequence of float
            (x_S, v_S).

        Returns
        -------
        float
            The estimate in newtons.
        """
        return self.K0 * state[1]


def control_law(scenario: Scenario) -> SwitchingLaw:
    """The control law a scenario configures.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.

    Returns
    -------
    SwitchingLaw
        The law.
    """
    return SwitchingLaw(scenario.controller, scenario.period_ticks, scenario.estimation_ticks,
                        scenario.tick_s)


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
