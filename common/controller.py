"""The paper's cyclic switching controller (Sec. 3), our cruise variants of it, and the choice of law.

The interface every law follows is :mod:`common.control_law`; the always-on laws (``dob``,
``force_sensor``) are in :mod:`common.observers`.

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

**The fitted switching controller** (ours, ``switching_fit``, a sampled drive only): the paper's phases,
with the memory taking the force fitted to all of phase 1's encoder samples and applied forces
(:mod:`common.phase_fit`) instead of ``K0 v_S`` at its end.

**Cruise** (ours: ``cruise`` and ``cruise_tick``). The switching controller whose phase-1 observer acts on
the velocity error to a reference velocity r instead of stopping the slave, ``u = -K0 (v_S - r)``, with the
estimate ``F_hat = K0 (v_S - r)``: the slave keeps moving with the master while the force is estimated.
For any phase-1 law whose estimate is the force it applies, ``F_hat = -u``, the estimate error is exactly
``F_hat - F_E = -m x_S''``, the unknown mass times the slave's acceleration. The paper's brake makes that
acceleration vanish by stopping the slave; cruise, by holding the slave at a constant velocity:

``cruise_tick``
    r is the master's velocity sample, which is held over each tick. After each tick's step of the
    sample (``a h`` for a master accelerating at a) the error decays as ``exp(-K0 t / m)``, so over a long
    phase 1 the memory is biased by ``F_bar - F_E = -m a x / (exp(x) - 1)``, x = K0 h / m (the finite
    sum is in :class:`CruiseTickLaw`): the mass times the master's acceleration, times a factor that is 1
    for a reference that moves continuously (h -> 0) and 4.5e-4 for the paper's K0 = 1e5 N s/m, h = 1 ms
    and m = 10 kg, where the operator's 100 m/s^2 then costs 0.45 N.
``cruise``
    r is held over the whole phase 1: a law state c follows the master's velocity during phase 2, plus a
    correction of the position error, ``c' = beta (v_M + lambda (x_M - x_S) - c)`` with lambda =
    ``cruise_correction`` / T and beta = :data:`REFERENCE_RATE_PER_TICK` / h (so that c ends each tick
    on its target to exp(-20)), and stops in phase 1. The estimate error then obeys the paper's eq. (3)
    over the whole phase, from ``K0 (v_S - c) - F_E`` where the paper's starts from ``K0 v_S - F_E``: the
    paper's estimate, with the slave still moving. The slave keeps the velocity phase 1 gave it through
    phase 2 (the PD aside), so over a period it closes the share ``cruise_correction`` of the position
    error: 1, the default, about all of it. The reference must be reached within the phase, K0 T0 / m
    of several units for the heaviest load, as the estimate needs anyway.
"""

from __future__ import annotations

import math

from common.config import Controller, Scenario
from common.control_law import ESTIMATION, TRACKING, ControlLaw, Values, WithoutSensor
from common.observers import DisturbanceObserverLaw, ForceSensorLaw
from common.phase_fit import PhaseFit
from common.plant import LinearControl


class SwitchingLaw(WithoutSensor):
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
    linear = True
    nonlinearity = ""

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
        """Phase 1: the observer (``u = -K0 v_S``, eq. (2)); phase 2: ``u = K1 (x_M - x_S) + K2 (v_M - v_S)``.

        Parameters
        ----------
        mode : int
            ``ESTIMATION`` or ``TRACKING``.

        Returns
        -------
        LinearControl
            The gains on X and on (x_M, v_M, F_t, 1), and the equations of the law's own states.
        """
        return self._estimation() if mode == ESTIMATION else self._tracking()

    def _estimation(self) -> LinearControl:
        """Phase 1's force law: the brake ``u = -K0 v_S``."""
        return LinearControl(force_state=(0.0, -self.K0), force_input=(0.0, 0.0, 0.0, 0.0))

    def _tracking(self) -> LinearControl:
        """Phase 2's force law: the PD."""
        return LinearControl(force_state=(-self.K1, -self.K2), force_input=(self.K1, self.K2, 0.0, 0.0))

    def update(
        self, tick: int, before: Values, after: Values, registers: Values, sensed: Values
    ) -> tuple[float, ...]:
        """At the end of phase 1 the memory takes ``K0 v_S``; a phase-1 tick's mean of ``K0 v_S`` is kept.

        Parameters
        ----------
        tick : int
            The tick that just ended.
        before, after : sequence of float
            (x_S, v_S) at its start and end.
        registers : sequence of float
            :attr:`registers` before it.
        sensed : sequence of float
            :data:`common.control_law.SENSED` over the tick.

        Returns
        -------
        tuple of float
            The registers after it.
        """
        memory = self._observed_N(after, sensed) if self.ends_estimation(tick) else registers[0]
        if self.feedback != "continuous":
            return (memory,)
        tick_mean = self._tick_mean_N(before, after, sensed) if self.mode(tick) == ESTIMATION else 0.0
        return memory, tick_mean

    def _observed_N(self, state: Values, sensed: Values) -> float:
        """The observer's estimate ``K0 v_S``."""
        return self.K0 * state[1]

    def _tick_mean_N(self, before: Values, after: Values, sensed: Values) -> float:
        """A phase-1 tick's mean of ``K0 v_S``."""
        return self.K0 * (after[0] - before[0]) / self.tick_s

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

    def instantaneous_estimate_N(self, state: Values, sensed: Values) -> float:
        """The observer's live estimate ``K0 v_S`` (meaningful in phase 1).

        Parameters
        ----------
        state : sequence of float
            (x_S, v_S).
        sensed : sequence of float
            :data:`common.control_law.SENSED` of the last tick.

        Returns
        -------
        float
            The estimate in newtons.
        """
        return self._observed_N(state, sensed)


#: How many time constants of the cruise reference's tracking filter fit in a tick (beta h).
REFERENCE_RATE_PER_TICK = 20.0


class CruiseLaw(SwitchingLaw):
    """The switching controller whose phase 1 holds the slave at the master's velocity (see the module).

    X = (x_S, v_S, c). Phase 1 is ``u = -K0 (v_S - c)``, c held, and its estimate ``K0 (v_S - c)``; phase 2
    is the paper's PD while c follows ``v_M + lambda (x_M - x_S)``, ``c' = beta (v_M + lambda (x_M - x_S)
    - c)``. Over phase 1
    ``e = K0 (v_S - c) - F_E`` obeys eq. (3), ``e' = -(K0 / m) e - F_E'``, so with a constant F_E the
    memory is

        F_bar - F_E = exp(-K0 T0 / m) (K0 (v_S(kT) - c(kT)) - F_E).

    Parameters
    ----------
    controller : Controller
        The gains, the feedback variant.
    period_ticks, estimation_ticks : int
        T and T0 in ticks; ``0 < estimation_ticks < period_ticks``.
    tick_s : float
        The tick length h.
    """

    name = "cruise"

    def __init__(self, controller: Controller, period_ticks: int, estimation_ticks: int,
                 tick_s: float) -> None:
        super().__init__(controller, period_ticks, estimation_ticks, tick_s)
        self.position_gain_per_s = controller.cruise_correction / controller.period_s

    def _estimation(self) -> LinearControl:
        """Phase 1's force law: ``u = -K0 (v_S - c)``, c held."""
        return LinearControl(
            force_state=(0.0, -self.K0, self.K0), force_input=(0.0, 0.0, 0.0, 0.0),
            dynamics_state=((0.0, 0.0, 0.0),), dynamics_input=((0.0, 0.0, 0.0, 0.0),),
            dynamics_force=(0.0,), dynamics_environment=(0.0,))

    def _tracking(self) -> LinearControl:
        """Phase 2's force law: the PD, with ``c' = beta (v_M + lambda (x_M - x_S) - c)``."""
        beta = REFERENCE_RATE_PER_TICK / self.tick_s
        lam = self.position_gain_per_s
        return LinearControl(
            force_state=(-self.K1, -self.K2, 0.0), force_input=(self.K1, self.K2, 0.0, 0.0),
            dynamics_state=((-beta * lam, 0.0, -beta),), dynamics_input=((beta * lam, beta, 0.0, 0.0),),
            dynamics_force=(0.0,), dynamics_environment=(0.0,))

    def _observed_N(self, state: Values, sensed: Values) -> float:
        """The observer's estimate ``K0 (v_S - c)``."""
        return self.K0 * (state[1] - state[2])

    def _tick_mean_N(self, before: Values, after: Values, sensed: Values) -> float:
        """A phase-1 tick's mean of ``K0 (v_S - c)`` (c does not move in phase 1)."""
        return self.K0 * ((after[0] - before[0]) / self.tick_s - after[2])


class CruiseTickLaw(SwitchingLaw):
    """Cruise with the master's velocity sample of each tick as phase 1's reference (see the module).

    Phase 1 is ``u = -K0 (v_S - v_M)`` and its estimate ``K0 (v_S - v_M)``. Within a phase-1 tick v_M is
    constant and ``e = K0 (v_S - v_M) - F_E`` obeys eq. (3); at each boundary it steps by ``-K0`` times the
    step of v_M. With a constant F_E, phase-1 ticks i = 0 ... n0 - 1 from t_0 = kT and a master whose
    velocity steps by ``a h`` each tick, the memory is

        F_bar - F_E = exp(-n0 x) (K0 (v_S(t_0) - v_M(t_0)) - F_E) - K0 a h sum_{j=1}^{n0-1} exp(-j x)

    with x = K0 h / m; the second term tends to ``-m a x / (exp(x) - 1)`` for a long phase.

    Parameters
    ----------
    controller : Controller
        The gains, the feedback variant.
    period_ticks, estimation_ticks : int
        T and T0 in ticks; ``0 < estimation_ticks < period_ticks``.
    tick_s : float
        The tick length h.
    """

    name = "cruise_tick"

    def _estimation(self) -> LinearControl:
        """Phase 1's force law: ``u = -K0 (v_S - v_M)``."""
        return LinearControl(force_state=(0.0, -self.K0), force_input=(0.0, self.K0, 0.0, 0.0))

    def _observed_N(self, state: Values, sensed: Values) -> float:
        """The observer's estimate ``K0 (v_S - v_M)``."""
        return self.K0 * (state[1] - sensed[1])

    def _tick_mean_N(self, before: Values, after: Values, sensed: Values) -> float:
        """A phase-1 tick's mean of ``K0 (v_S - v_M)``."""
        return self.K0 * ((after[0] - before[0]) / self.tick_s - sensed[1])


class FittedSwitchingLaw(SwitchingLaw):
    """``switching_fit``: the switching controller whose memory takes F_E fitted to phase 1's samples.

    Phase 1 and phase 2 run as the paper's; a sampled drive gives the law's :attr:`phase_fit` every reading
    of phase 1 and the force it applied, and at the end of phase 1 the memory takes the force the fit
    finds (:mod:`common.phase_fit`), where the paper's takes ``K0 v_S`` of the last sample. The fit is a
    ratio of fitted terms, so the law is not linear.

    Parameters
    ----------
    controller : Controller
        The gains, the feedback variant, the design mass range.
    period_ticks, estimation_ticks : int
        T and T0 in ticks.
    tick_s : float
        The tick length h.
    sample_s : float
        The drive's sample period.
    """

    name = "switching_fit"
    linear = False
    nonlinearity = ("its estimate is a least-squares fit of phase 1's samples, a ratio of fitted terms; its "
                    "drive runs the paper's phases, so certify 'switching' on the same drive for the loop's "
                    "stability")

    def __init__(self, controller: Controller, period_ticks: int, estimation_ticks: int,
                 tick_s: float, sample_s: float) -> None:
        super().__init__(controller, period_ticks, estimation_ticks, tick_s)
        #: The fit that the drive feeds with phase 1's samples (mode ``ESTIMATION``).
        self.phase_fit = PhaseFit(sample_s, controller.mass_range_kg)

    def update(
        self, tick: int, before: Values, after: Values, registers: Values, sensed: Values
    ) -> tuple[float, ...]:
        """At the end of phase 1 the memory takes the fitted F_E; otherwise as the paper's law.

        Parameters
        ----------
        tick : int
            The tick that just ended.
        before, after : sequence of float
            The slave's state as the drive sees it at the tick's ends.
        registers : sequence of float
            :attr:`registers` before it.
        sensed : sequence of float
            :data:`common.control_law.SENSED` over the tick.

        Returns
        -------
        tuple of float
            The registers after it.
        """
        updated = super().update(tick, before, after, registers, sensed)
        if not self.ends_estimation(tick):
            return updated
        fitted = self.phase_fit.fit(after[0])
        # Too few samples to fit (a phase 1 of under five): the paper's estimate.
        return (fitted if math.isfinite(fitted) else updated[0], *updated[1:])


def control_law(scenario: Scenario) -> ControlLaw:
    """The control law a scenario configures (``controller.method``).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.

    Returns
    -------
    ControlLaw
        The law.
    """
    # Imported here: the compensated laws build on the laws of this module.
    from common.friction_compensation import CompensatedDisturbanceObserverLaw, ProbingSwitchingLaw

    controller = scenario.controller
    if controller.method == "dob":
        return DisturbanceObserverLaw(controller)
    if controller.method == "dob_fc":
        return CompensatedDisturbanceObserverLaw(controller)
    if controller.method == "force_sensor":
        return ForceSensorLaw(controller, scenario.seed)
    if controller.method == "switching_fit":
        return FittedSwitchingLaw(controller, scenario.period_ticks, scenario.estimation_ticks,
                                  scenario.tick_s, scenario.drive.sample_s)
    law = {"cruise": CruiseLaw, "cruise_tick": CruiseTickLaw, "switching_fc": ProbingSwitchingLaw}.get(
        controller.method, SwitchingLaw)
    return law(controller, scenario.period_ticks, scenario.estimation_ticks, scenario.tick_s)
