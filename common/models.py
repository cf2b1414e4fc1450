"""Linear models of the physical parts: rigid masses, the emulated operator, the walls.

Each model is given as state-space matrices for the exact integrator (:mod:`common.exact_flow`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Operator, Wall


def rigid_mass(mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """A free 1-DOF rigid mass, m x'' = F.

    Parameters
    ----------
    mass_kg : float
        The mass.

    Returns
    -------
    (ndarray, ndarray)
        ``A`` (2, 2) and ``B`` (2, 1) for the state (x, v) and the input F.
    """
    return np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0 / mass_kg]])


@dataclass(frozen=True)
class OperatorModel:
    """The emulated human of the paper, F_H = sat(H(s) e), e = x_ref - x_M, H(s) = Kd (Td s + 1)/(T_PL s + 1).

    Split as H(s) = Kd Td / T_PL + Kd (1 - Td / T_PL) / (T_PL s + 1), the operator has one state, the lag
    filter output z with T_PL z' = e - z, and F_H = sat(direct_N_per_m e + filtered_N_per_m z).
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
            The operator settings.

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


#: Input channels of the master's flow: the reference, the displayed feedback force, and a constant 1.
MASTER_INPUTS = ("reference_m", "feedback_force_N", "one")

#: Master flow modes: operator force linear, saturated at +limit, saturated at -limit.
MASTER_LINEAR, MASTER_SATURATED_HIGH, MASTER_SATURATED_LOW = 0, 1, 2


def master_systems(mass_kg: float, operator: OperatorModel) -> list[tuple[np.ndarray, np.ndarray]]:
    """State-space systems of master robot plus operator, one per saturation mode.

    The state is (x_M, v_M, z) and the inputs are :data:`MASTER_INPUTS`; the lag filter keeps running
    while the force saturates, as the paper's block diagram (filter, then saturation) implies.

    Parameters
    ----------
    mass_kg : float
        The master's mass.
    operator : OperatorModel
        The operator.

    Returns
    -------
    list of (ndarray, ndarray)
        ``(A, B)`` for the modes ``MASTER_LINEAR``, ``MASTER_SATURATED_HIGH``, ``MASTER_SATURATED_LOW``.
    """
    inv_m, inv_lag = 1.0 / mass_kg, 1.0 / operator.lag_s
    systems = []
    for sign in (0.0, 1.0, -1.0):
        a = np.zeros((3, 3))
        b = np.zeros((3, 3))
        a[0, 1] = 1.0
        a[2, 0], a[2, 2] = -inv_lag, -inv_lag
        b[2, 0] = inv_lag
        b[1, 1] = inv_m
        if sign == 0.0:
            a[1, 0] = -operator.direct_N_per_m * inv_m
            a[1, 2] = operator.filtered_N_per_m * inv_m
            b[1, 0] = operator.direct_N_per_m * inv_m
        else:
            b[1, 2] = sign * operator.force_limit_N * inv_m
        systems.append((a, b))
    return systems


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
