"""The physical loops, written once: both robots, the emulated operator and the environment, per mode.

Every loop is linear within a *mode* (a phase of the controller, a set of walls in contact, a saturated
force), so each mode is one pair of matrices ``x' = A x + B w`` for the exact integrator
(:mod:`common.exact_flow`). The station cores, the exact integrator and the stability analysis all take
their matrices from the functions below; nothing else writes these equations.

**Master** (the paper's Sec. 4). State ``(x_M, v_M, z)``, inputs :data:`MASTER_INPUTS`::

    m_M x_M'' = F_H + F_fb
    F_H = sat(H(s) (x_ref - x_M), +-F_max),   H(s) = K_d (T_d s + 1) / (T_PL s + 1)

With ``e = x_ref - x_M`` and the lag filter's output z (``T_PL z' = e - z``), H(s) splits into a direct
and a filtered part, ``F_H = sat(K_d T_d / T_PL e + K_d (1 - T_d / T_PL) z)``. The filter keeps running while
the force saturates (filter, then saturation, as the paper's block diagram reads).

**Slave** (the paper's eq. (1), with the control force u of :mod:`common.controller`). State
``(x_S, v_S)``, followed by the control law's own states if it has any; inputs :data:`SLAVE_INPUTS`::

    m_S x_S'' = F_E + u
    F_E = F_t(t) + sum over the walls in contact of (-k_i (x_S - p_i) - c_i v_S)

where F_t is the time-dependent part of the environment (:mod:`common.signals`). In a saturated mode the
actuator gives ``u = +-u_max`` whatever the law asks for.

**Friction and weight** of each joint (:class:`JointFriction`) add to the force on its mass::

    F_f = -c v - W + (-F_C sign v)    sliding (v > 0 or v < 0, or leaving rest)
    x' = v' = 0                       stuck: at rest while |F_net| <= F_S, F_f = -F_net

where F_net is the force of everything else on the joint, its weight included, c the viscous, F_C the
Coulomb and F_S the static friction, and W the weight along the axis. Sliding forward, sliding
backward and stuck are three modes (:class:`Friction`), each linear; a joint leaves rest in the
direction of F_net once ``|F_net|`` exceeds F_S, and a sliding joint whose velocity reaches zero sticks
unless F_net then exceeds F_S (:meth:`JointFriction.direction`, :meth:`JointFriction.settled`).
Without dry friction (F_C = F_S = 0) there is one mode, with the viscous friction and the weight as
linear terms.

Both robots' accelerations are ``force / mass``: :func:`slave_loop_parts` returns the slave's matrices as
``A = A_0 + A_1 / m_S`` (and the same for B), which the stability analysis differentiates in ``1 / m_S``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from common.config import Operator, Plant, Wall


class Saturation(IntEnum):
    """Whether a force limit is reached: the force is linear, or held at its upper or lower limit."""

    LINEAR = 0
    HIGH = 1
    LOW = 2

    @property
    def sign(self) -> float:
        """+1 at the upper limit, -1 at the lower one, 0 when linear."""
        return (0.0, 1.0, -1.0)[self]


def saturation_of(force_N: float, limit_N: float | None) -> Saturation:
    """Which side of a symmetric limit a linear force is on.

    Parameters
    ----------
    force_N : float
        The force the linear law asks for.
    limit_N : float or None
        The limit; None for none.

    Returns
    -------
    Saturation
        ``HIGH`` above +limit, ``LOW`` below -limit, else ``LINEAR``.
    """
    if limit_N is None:
        return Saturation.LINEAR
    if force_N > limit_N:
        return Saturation.HIGH
    if force_N < -limit_N:
        return Saturation.LOW
    return Saturation.LINEAR


class Friction(IntEnum):
    """A joint's friction mode: sliding forward, sliding backward, or stuck at rest."""

    FORWARD = 0
    BACKWARD = 1
    STUCK = 2

    @property
    def coulomb_sign(self) -> float:
        """The sign of the Coulomb force in this mode (-1 forward, +1 backward, 0 stuck)."""
        return (-1.0, 1.0, 0.0)[self]


@dataclass(frozen=True)
class JointFriction:
    """A joint's friction and weight (see the module docstring).

    Attributes
    ----------
    coulomb_N, static_N : float
        F_C and F_S >= F_C.
    viscous_Ns_per_m : float
        c.
    gravity_N : float
        W, the constant force towards negative positions.
    """

    coulomb_N: float = 0.0
    static_N: float = 0.0
    viscous_Ns_per_m: float = 0.0
    gravity_N: float = 0.0

    @classmethod
    def from_config(cls, plant: Plant, joint: str) -> JointFriction:
        """One joint's friction from the scenario's ``[plant]`` table.

        Parameters
        ----------
        plant : Plant
            The plant settings.
        joint : str
            ``"master"`` or ``"slave"``.

        Returns
        -------
        JointFriction
            The model; stiction left out is the Coulomb friction.
        """
        coulomb = getattr(plant, f"{joint}_coulomb_friction_N")
        static = getattr(plant, f"{joint}_static_friction_N")
        return cls(coulomb, coulomb if static is None else static,
                   getattr(plant, f"{joint}_viscous_friction_Ns_per_m"), getattr(plant, f"{joint}_gravity_N"))

    @property
    def dry(self) -> bool:
        """Whether the joint has dry friction, and so the three modes of :class:`Friction`."""
        return self.static_N > 0.0

    @property
    def modes(self) -> tuple[Friction, ...]:
        """The friction modes the joint can be in: all three with dry friction, else sliding only."""
        return tuple(Friction) if self.dry else (Friction.FORWARD,)

    def direction(self, velocity_m_per_s: float, net_force_N: float) -> Friction:
        """The friction mode of a joint at a velocity, under the net force of everything else on it.

        Parameters
        ----------
        velocity_m_per_s : float
            v; a joint at rest has exactly 0 (see :meth:`settled`).
        net_force_N : float
            F_net, the sum of the other forces on the joint (viscous friction and weight aside) at that
            velocity.

        Returns
        -------
        Friction
            ``FORWARD`` for v > 0, ``BACKWARD`` for v < 0; at rest, ``STUCK`` unless the force beyond the
            weight exceeds the static friction, then the direction it pushes.
        """
        if not self.dry or velocity_m_per_s > 0.0:
            return Friction.FORWARD
        if velocity_m_per_s < 0.0:
            return Friction.BACKWARD
        pushing = net_force_N - self.gravity_N
        if pushing > self.static_N:
            return Friction.FORWARD
        if pushing < -self.static_N:
            return Friction.BACKWARD
        return Friction.STUCK

    def settled(self, before: Friction, velocity_m_per_s: float, net_force_N: float) -> float:
        """The velocity after a located switch: zero where a sliding joint stops and sticks.

        A joint sliding forward whose velocity has just crossed zero sticks when the force on it at rest
        cannot break it away; without setting its velocity to exactly zero the integrator would see it
        slide backward, the friction turn, and chatter about zero.

        Parameters
        ----------
        before : Friction
            The mode the switch left.
        velocity_m_per_s : float
            v at the located switch (a hair past zero when a slide has ended).
        net_force_N : float
            F_net at the switch, the joint at rest.

        Returns
        -------
        float
            0.0 when the slide ended and the joint sticks; else the velocity unchanged.
        """
        crossed = ((before == Friction.FORWARD and velocity_m_per_s <= 0.0)
                   or (before == Friction.BACKWARD and velocity_m_per_s >= 0.0))
        if crossed and self.direction(0.0, net_force_N) == Friction.STUCK:
            return 0.0
        return velocity_m_per_s

    def sliding_force_N(self, velocity_m_per_s: float) -> float:
        """The force of the friction and weight on a joint moving at a velocity (at rest: the weight).

        Parameters
        ----------
        velocity_m_per_s : float
            v.

        Returns
        -------
        float
            ``-F_C sign v - c v - W``; a joint at rest holds any force up to F_S, which no model of the
            velocity can tell, so at v = 0 only the weight is counted.
        """
        sign = (velocity_m_per_s > 0.0) - (velocity_m_per_s < 0.0)
        return -self.coulomb_N * sign - self.viscous_Ns_per_m * velocity_m_per_s - self.gravity_N


#: A frictionless, weightless joint.
FRICTIONLESS = JointFriction()


def _add_friction(a: np.ndarray, b: np.ndarray, friction: JointFriction, mode: Friction,
                  inv_mass: float = 1.0) -> None:
    """Put a joint's friction and weight, times ``inv_mass``, into the velocity row of ``(A, B)``.

    Row 0 is the position and row 1 the velocity, and the constant input is B's last column. Stuck, the
    joint's position and velocity stay as they are: both rows are zero.
    """
    if mode == Friction.STUCK:
        a[:2] = 0.0
        b[:2] = 0.0
    elif friction != FRICTIONLESS:
        a[1, 1] -= friction.viscous_Ns_per_m * inv_mass
        b[1, -1] += (mode.coulomb_sign * friction.coulomb_N - friction.gravity_N) * inv_mass


# ---------------------------------------------------------------------------------------------------------
# The master and the operator
# ---------------------------------------------------------------------------------------------------------

#: The master loop's state: position, velocity, and the operator's lag-filter output.
MASTER_STATE = ("x_M", "v_M", "z")
#: The master loop's inputs: the operator's reference, the displayed feedback force, and a constant 1.
MASTER_INPUTS = ("reference_m", "feedback_force_N", "one")


@dataclass(frozen=True)
class OperatorModel:
    """The emulated human of the paper, ``F_H = sat(H(s) e)``, split into a direct and a filtered part.

    ``F_H = sat(direct_N_per_m e + filtered_N_per_m z)`` with ``T_PL z' = e - z``.
    """

    direct_N_per_m: float
    filtered_N_per_m: float
    lag_s: float
    force_limit_N: float

    @classmethod
    def from_config(cls, operator: Operator) -> OperatorModel:
        """Build the model from the scenario's ``[operator]`` table.

        Parameters
        ----------
        operator : Operator
            The operator settings: K_d, T_d, T_PL and the force limit.

        Returns
        -------
        OperatorModel
            The model.
        """
        kd, td, tpl = operator.gain_N_per_m, operator.lead_s, operator.lag_s
        return cls(kd * td / tpl, kd * (1.0 - td / tpl), tpl, operator.force_limit_N)

    def linear_force_N(self, error_m: float, filtered_m: float) -> float:
        """The operator's force before saturation.

        Parameters
        ----------
        error_m : float
            e = x_ref - x_M.
        filtered_m : float
            The lag filter state z.

        Returns
        -------
        float
            direct e + filtered z, in newtons.
        """
        return self.direct_N_per_m * error_m + self.filtered_N_per_m * filtered_m

    def force_N(self, error_m: float, filtered_m: float) -> float:
        """The operator's force F_H, saturated at the force limit.

        Parameters
        ----------
        error_m : float
            e = x_ref - x_M.
        filtered_m : float
            The lag filter state z.

        Returns
        -------
        float
            F_H in newtons.
        """
        limit = self.force_limit_N
        return min(max(self.linear_force_N(error_m, filtered_m), -limit), limit)


def master_loop(
    mass_kg: float, operator: OperatorModel, saturation: Saturation,
    friction: JointFriction = FRICTIONLESS, mode: Friction = Friction.FORWARD,
) -> tuple[np.ndarray, np.ndarray]:
    """The master robot with the operator, ``m_M x_M'' = F_H + F_fb + F_f``, in one mode.

    Parameters
    ----------
    mass_kg : float
        m_M.
    operator : OperatorModel
        The operator.
    saturation : Saturation
        Whether F_H is linear or held at one of its limits.
    friction : JointFriction
        The master joint's friction and weight.
    mode : Friction
        Its friction mode.

    Returns
    -------
    (ndarray, ndarray)
        ``A`` (3, 3) on :data:`MASTER_STATE` and ``B`` (3, 3) on :data:`MASTER_INPUTS`.
    """
    inv_m, inv_lag = 1.0 / mass_kg, 1.0 / operator.lag_s
    a = np.zeros((3, 3))
    b = np.zeros((3, 3))
    a[0, 1] = 1.0  # x_M' = v_M
    a[2, 0], a[2, 2] = -inv_lag, -inv_lag  # T_PL z' = x_ref - x_M - z
    b[2, 0] = inv_lag
    b[1, 1] = inv_m  # the displayed force F_fb
    if saturation == Saturation.LINEAR:
        a[1, 0] = -operator.direct_N_per_m * inv_m
        a[1, 2] = operator.filtered_N_per_m * inv_m
        b[1, 0] = operator.direct_N_per_m * inv_m
    else:
        b[1, 2] = saturation.sign * operator.force_limit_N * inv_m
    _add_friction(a, b, friction, mode, inv_m)
    return a, b


# ---------------------------------------------------------------------------------------------------------
# The slave and its environment
# ---------------------------------------------------------------------------------------------------------

#: The slave robot's own state (a control law may append states of its own).
SLAVE_STATE = ("x_S", "v_S")
#: The slave loop's inputs: the master sample (extrapolated over the tick), the time part of F_E, and 1.
SLAVE_INPUTS = ("master_position_m", "master_velocity_m_per_s", "environment_time_force_N", "one")


@dataclass(frozen=True)
class WallModel:
    """A one-sided spring-damper (see :class:`common.config.Wall`).

    In contact the force is ``-k (x - p) - c v`` whatever the side; ``side`` is +1 when the wall fills
    x >= p and -1 when it fills x <= p.
    """

    position_m: float
    stiffness_N_per_m: float
    damping_Ns_per_m: float
    side: float

    @classmethod
    def from_config(cls, wall: Wall) -> WallModel:
        """Build the model from a ``wall`` environment term.

        Parameters
        ----------
        wall : Wall
            The wall settings.

        Returns
        -------
        WallModel
            The model.
        """
        return cls(wall.position_m, wall.stiffness_N_per_m, wall.damping_Ns_per_m,
                   1.0 if wall.side == "above" else -1.0)

    def in_contact(self, position_m: float, velocity_m_per_s: float) -> bool:
        """Whether the wall touches and pushes the robot.

        Parameters
        ----------
        position_m, velocity_m_per_s : float
            The robot's state.

        Returns
        -------
        bool
            True while the robot penetrates the wall and the wall's force points out of it.
        """
        penetration = self.side * (position_m - self.position_m)
        return penetration > 0.0 and (
            self.stiffness_N_per_m * penetration + self.damping_Ns_per_m * self.side * velocity_m_per_s > 0.0
        )

    def force_N(self, position_m: float, velocity_m_per_s: float) -> float:
        """The wall's force on the robot.

        Parameters
        ----------
        position_m, velocity_m_per_s : float
            The robot's state.

        Returns
        -------
        float
            The force in newtons; zero out of contact.
        """
        if not self.in_contact(position_m, velocity_m_per_s):
            return 0.0
        return (-self.stiffness_N_per_m * (position_m - self.position_m)
                - self.damping_Ns_per_m * velocity_m_per_s)


@dataclass(frozen=True)
class LinearControl:
    """One mode of a slave control law, linear in the loop's state X = (x_S, v_S, c) and inputs w.

    ``u = force_state . X + force_input . w`` and, for the law's own states c,
    ``c' = dynamics_state X + dynamics_input w + dynamics_force u + dynamics_environment F_E``
    (the law may use the force the actuator applies, and the environment's force, as a sensor would).

    Attributes
    ----------
    force_state : tuple of float
        Gains on X, length 2 + n_c.
    force_input : tuple of float
        Gains on :data:`SLAVE_INPUTS`, length 4.
    dynamics_state, dynamics_input : tuple of tuple of float
        (n_c, 2 + n_c) and (n_c, 4); empty for a law without states.
    dynamics_force, dynamics_environment : tuple of float
        Length n_c.
    """

    force_state: tuple[float, ...]
    force_input: tuple[float, ...]
    dynamics_state: tuple[tuple[float, ...], ...] = ()
    dynamics_input: tuple[tuple[float, ...], ...] = ()
    dynamics_force: tuple[float, ...] = ()
    dynamics_environment: tuple[float, ...] = ()

    @property
    def size(self) -> int:
        """The size of X: 2 plus the law's own states."""
        return len(self.force_state)

    def force_N(self, state: Sequence[float], inputs: Sequence[float]) -> float:
        """The force the law asks for, before any saturation.

        Parameters
        ----------
        state : sequence of float
            X.
        inputs : sequence of float
            w, in the order of :data:`SLAVE_INPUTS`.

        Returns
        -------
        float
            u in newtons.
        """
        gains = self.force_state
        total = gains[0] * state[0] + gains[1] * state[1]
        for gain, value in zip(gains[2:], state[2:], strict=True):
            total += gain * value
        return total + sum(gain * value for gain, value in zip(self.force_input, inputs, strict=True))


def slave_loop_parts(
    walls: Sequence[WallModel], contacts: int, control: LinearControl, saturation: Saturation,
    limit_N: float | None, friction: JointFriction = FRICTIONLESS, mode: Friction = Friction.FORWARD,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The slave's closed loop in one mode, as ``A = A_0 + A_1 / m_S`` and ``B = B_0 + B_1 / m_S``.

    Parameters
    ----------
    walls : sequence of WallModel
        The environment's walls.
    contacts : int
        Bit i set when wall i is in contact.
    control : LinearControl
        The control law's mode.
    saturation : Saturation
        ``LINEAR``: u is the law's; otherwise the actuator is held at ``+-limit_N``.
    limit_N : float or None
        The actuator limit (needed when saturated).
    friction : JointFriction
        The slave joint's friction and weight.
    mode : Friction
        Its friction mode.

    Returns
    -------
    (ndarray, ndarray, ndarray, ndarray)
        ``A_0``, ``B_0``, ``A_1``, ``B_1``: (n, n), (n, 4), (n, n), (n, 4) with n = 2 + n_c.
    """
    n, p = control.size, len(SLAVE_INPUTS)
    # F_E and u as rows on (X, w): the environment first, then the control force.
    environment_x, environment_w = np.zeros(n), np.zeros(p)
    environment_w[2] = 1.0  # F_t(t)
    for i, wall in enumerate(walls):
        if contacts >> i & 1:
            environment_x[0] -= wall.stiffness_N_per_m
            environment_x[1] -= wall.damping_Ns_per_m
            environment_w[3] += wall.stiffness_N_per_m * wall.position_m
    if saturation == Saturation.LINEAR:
        force_x = np.array(control.force_state, dtype=float)
        force_w = np.array(control.force_input, dtype=float)
    else:
        force_x, force_w = np.zeros(n), np.zeros(p)
        force_w[3] = saturation.sign * float(limit_N or 0.0)
    a0, b0 = np.zeros((n, n)), np.zeros((n, p))
    a1, b1 = np.zeros((n, n)), np.zeros((n, p))
    a0[0, 1] = 1.0  # x_S' = v_S
    a1[1] = environment_x + force_x  # m_S v_S' = F_E + u
    b1[1] = environment_w + force_w
    for row in range(n - 2):
        a0[2 + row] = (np.array(control.dynamics_state[row]) + control.dynamics_force[row] * force_x
                       + control.dynamics_environment[row] * environment_x)
        b0[2 + row] = (np.array(control.dynamics_input[row]) + control.dynamics_force[row] * force_w
                       + control.dynamics_environment[row] * environment_w)
    _add_friction(a0, b0, FRICTIONLESS, mode)  # stuck: x_S' = 0 as well
    _add_friction(a1, b1, friction, mode)
    return a0, b0, a1, b1


def slave_loop(
    mass_kg: float, walls: Sequence[WallModel], contacts: int, control: LinearControl,
    saturation: Saturation, limit_N: float | None, friction: JointFriction = FRICTIONLESS,
    mode: Friction = Friction.FORWARD,
) -> tuple[np.ndarray, np.ndarray]:
    """The slave's closed loop ``m_S x_S'' = F_E + u + F_f`` (and the law's states) in one mode.

    Parameters
    ----------
    mass_kg : float
        m_S.
    walls, contacts, control, saturation, limit_N, friction, mode
        As for :func:`slave_loop_parts`.

    Returns
    -------
    (ndarray, ndarray)
        ``A`` (n, n) on X = (x_S, v_S, c) and ``B`` (n, 4) on :data:`SLAVE_INPUTS`.
    """
    a0, b0, a1, b1 = slave_loop_parts(walls, contacts, control, saturation, limit_N, friction, mode)
    return a0 + a1 / mass_kg, b0 + b1 / mass_kg
