"""The cyclic switching controller of the paper (Sec. 3), as step logic.

Every period T the controller first estimates the environmental force (phase 1, T0 long: the force
observer u = -K0 v_S, whose estimate K0 v_S converges to F_E with time constant m / K0, eq. 3), stores
the estimate at the end of phase 1 in a memory, and then tracks the master with a PD law while the
memory holds (phase 2, eq. 2).

What the master is shown (DESIGN 2 item 1):

``held``
    the memory F_bar_k in both phases. The default: stable for every K2 >= 0 we tried, and transparent
    on average.
``continuous``
    eq. (1) literally: the live K0 v_S during phase 1, the memory during phase 2. Over a sampled link
    the live value cannot be sent as a point sample (its spike lasts ~m/K0, microseconds), so the tick
    mean of K0 v_S over each phase-1 tick, K0 (x_S(t+h) - x_S(t)) / h, is sent instead: it carries the
    same impulse. It reaches the master one tick late. Unstable with the operator in the loop for many
    gains (at m = 0.1 kg: the linearised loop for K2 above about 5.4 N s/m, the paper's saturating step
    already above about 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Controller

ESTIMATION, TRACKING = 1, 2
#: Not a phase of the paper: the slave's safe state (watchdog, emergency stop), a bounded PD hold.
SAFE_HOLD = 0


@dataclass(frozen=True)
class SwitchingSchedule:
    """Which phase each tick belongs to.

    Parameters
    ----------
    period_ticks : int
        Ticks per period T.
    estimation_ticks : int
        Ticks in phase 1 (T0); ``0 < estimation_ticks < period_ticks``.
    """

    period_ticks: int
    estimation_ticks: int

    def phase(self, tick: int) -> int:
        """The phase of the tick starting at t_k = tick * h.

        Parameters
        ----------
        tick : int
            Tick index.

        Returns
        -------
        int
            ``ESTIMATION`` (1) or ``TRACKING`` (2).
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


def control_law(phase: int, controller: Controller) -> tuple[np.ndarray, np.ndarray]:
    """The slave's control force in one phase, u = Kx (x_S, v_S) + Kw w.

    The inputs w are (x_M, v_M, F_t, 1), those of :data:`SLAVE_INPUTS`.

    Parameters
    ----------
    phase : int
        ``ESTIMATION`` or ``TRACKING``.
    controller : Controller
        The gains.

    Returns
    -------
    (ndarray, ndarray)
        The state gains (2,) and the input gains (4,).
    """
    if phase == ESTIMATION:
        return np.array([0.0, -controller.K0]), np.zeros(4)
    return (np.array([-controller.K1, -controller.K2]), np.array([controller.K1, controller.K2, 0.0, 0.0]))


def hold_law(stiffness_N_per_m: float, damping_Ns_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The safe state's position hold, u = K (x_hold - x_S) - D v_S, in the form of :func:`control_law`.

    The hold position is passed as the master sample (x_hold, 0).

    Parameters
    ----------
    stiffness_N_per_m, damping_Ns_per_m : float
        The hold's gains.

    Returns
    -------
    (ndarray, ndarray)
        The state gains (2,) and the input gains (4,).
    """
    return (np.array([-stiffness_N_per_m, -damping_Ns_per_m]),
            np.array([stiffness_N_per_m, damping_Ns_per_m, 0.0, 0.0]))


#: Input channels of the slave's flow: the master sample (extrapolated over the tick), the time part
#: of F_E, and a constant 1.
SLAVE_INPUTS = ("master_position_m", "master_velocity_m_per_s", "environment_time_force_N", "one")


def displayed_force_N(feedback: str, held_estimate_N: float, phase_one_tick_mean_N: float | None) -> float:
    """The force the master should display next, for the configured feedback variant.

    Parameters
    ----------
    feedback : str
        ``"held"`` or ``"continuous"``.
    held_estimate_N : float
        The memory F_bar.
    phase_one_tick_mean_N : float or None
        Tick mean of K0 v_S over the tick that just ended, when that tick was in phase 1; else None.

    Returns
    -------
    float
        The force to display, in newtons.
    """
    if feedback == "continuous" and phase_one_tick_mean_N is not None:
        return phase_one_tick_mean_N
    return held_estimate_N
