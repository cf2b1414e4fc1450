"""Friction-compensated estimates: the sensorless methods with a nominal model of the slave joint's friction.

A sensorless estimate measures every force on the slave that the controller did not apply: the
environment's F_E, and also the joint's friction and weight F_f (:class:`common.plant.JointFriction`).
With a nominal model of them, ``F_f,n(v) = -F_C,n sign v - c_n v - W_n``, the compensated estimate is
``F_hat - F_f,n(v_S)``: exact when the model is, and off by the model's error otherwise, ``F_f(v) -
F_f,n(v)`` (so a Coulomb term wrong by 50 % costs half the Coulomb friction, with the sign of the motion).

A model of the velocity cannot tell what a joint at rest holds (anything up to the stiction), and the
paper's phase 1 brakes the slave to about ``(F_E + F_f) / K0``, where it sticks as soon as the force on it
is within the stiction. ``switching_fc`` therefore probes: its phase-1 observer holds the slave at a small
velocity r instead of stopping it, ``u = -K0 (v_S - r)``, so that the joint slides the same way through
every phase 1 while ``K0 r`` exceeds the force on it, and its estimate is ``K0 (v_S - r) - F_f,n(v_S)``.
With a constant F_E, phase 1's steady state gives ``K0 (v_S - r) = F_E + F_f(v_S)``. The slave advances
by r T0 each period, which phase 2's PD takes back. ``dob_fc`` compensates the disturbance observer's
output the same way; while the tracking slave is stuck its estimate keeps the stiction's share.

These laws are nonlinear in the state (the sign of v_S; their ``linear`` is false): ``certify`` does
not analyse them, and the batch engine runs them one at a time.
"""

from __future__ import annotations

from common.config import Controller
from common.control_law import Values
from common.controller import SwitchingLaw
from common.observers import DisturbanceObserverLaw
from common.plant import JointFriction, LinearControl

#: Why a compensated law is not linear, and what to certify instead.
COMPENSATED = ("its estimate compensates the friction with the sign of the slave's velocity, which no linear "
               "analysis covers; certify the method it compensates ('{}') for the loop's stability")


def nominal_friction(controller: Controller) -> JointFriction:
    """The slave joint's friction and weight as the controller models them (``friction_model_*``).

    Parameters
    ----------
    controller : Controller
        The controller settings.

    Returns
    -------
    JointFriction
        The nominal model (no stiction: a model of the velocity cannot use it).
    """
    return JointFriction(coulomb_N=controller.friction_model_coulomb_N,
                         viscous_Ns_per_m=controller.friction_model_viscous_Ns_per_m,
                         gravity_N=controller.friction_model_gravity_N)


class ProbingSwitchingLaw(SwitchingLaw):
    """``switching_fc``: the switching controller probing at r in phase 1, with the friction compensated.

    Parameters
    ----------
    controller : Controller
        The gains, the feedback variant, the nominal friction and the probe velocity r.
    period_ticks, estimation_ticks : int
        T and T0 in ticks.
    tick_s : float
        The tick length h.
    """

    name = "switching_fc"
    linear = False
    nonlinearity = COMPENSATED.format("switching")

    def __init__(self, controller: Controller, period_ticks: int, estimation_ticks: int,
                 tick_s: float) -> None:
        super().__init__(controller, period_ticks, estimation_ticks, tick_s)
        self.probe_m_per_s = controller.friction_probe_velocity_m_per_s
        self.friction = nominal_friction(controller)

    def _estimation(self) -> LinearControl:
        """Phase 1's force law: ``u = -K0 (v_S - r)``."""
        return LinearControl(force_state=(0.0, -self.K0),
                             force_input=(0.0, 0.0, 0.0, self.K0 * self.probe_m_per_s))

    def _observed_N(self, state: Values, sensed: Values) -> float:
        """The compensated estimate ``K0 (v_S - r) - F_f,n(v_S)``."""
        return self.K0 * (state[1] - self.probe_m_per_s) - self.friction.sliding_force_N(state[1])

    def _tick_mean_N(self, before: Values, after: Values, sensed: Values) -> float:
        """A phase-1 tick's mean of the compensated estimate, with the friction at the mean velocity."""
        return self._observed_N((after[0], (after[0] - before[0]) / self.tick_s), sensed)


class CompensatedDisturbanceObserverLaw(DisturbanceObserverLaw):
    """``dob_fc``: the disturbance observer's output less the nominal friction and weight.

    Parameters
    ----------
    controller : Controller
        The gains, the observer's settings and the nominal friction.
    """

    name = "dob_fc"
    linear = False
    nonlinearity = COMPENSATED.format("dob")

    def __init__(self, controller: Controller) -> None:
        super().__init__(controller)
        self.friction = nominal_friction(controller)

    def instantaneous_estimate_N(self, state: Values, sensed: Values) -> float:
        """The observer's output less the nominal friction at v_S.

        Parameters
        ----------
        state : sequence of float
            X = (x_S, v_S, c).
        sensed : sequence of float
            :data:`common.control_law.SENSED` of the last tick (unused).

        Returns
        -------
        float
            The compensated F_hat in newtons.
        """
        return super().instantaneous_estimate_N(state, sensed) - self.friction.sliding_force_N(state[1])
