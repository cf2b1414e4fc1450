"""The slave station's core: the control law and the slave robot with its environment, one tick at a time.

Pure and deterministic: no clocks, no I/O. A runtime calls :meth:`SlaveCore.step` once per tick with the
newest master sample it has, and reads the outputs (the held estimate, the force to display, the true
F_E for the recording) at each tick boundary. The control law (:mod:`common.controller`) says which of
its modes runs in each tick and what it keeps at the tick's end, from the slave's state and what it
senses over the tick (the master sample, F_E at the tick's end and a force sensor's noise); the drive
(:mod:`slave_station.drive`) moves the robot through the tick under that mode's force law: in continuous
time on the true state, or as a drive computes it from encoder samples at its own rate
(:mod:`slave_station.sampled_drive`, ``[drive] kind = "sampled"``), the law then updating its registers
from what the drive sees.

The safe state (``step(..., safe=True)``, used by the station's watchdog and the emergency stop) replaces
the law by a PD hold at the given position, saturated at ``safety.hold_force_limit_N``; the law's
registers (the memory, the tick mean) and its own states are left as they were while it lasts: the hold
says nothing about F_E.
"""

from __future__ import annotations

from common.config import Scenario
from common.control_law import ControlLaw
from common.controller import control_law
from common.exact_flow import DEFAULT_LEVELS
from common.plant import LinearControl
from slave_station.drive import Drive, ForceLaw, IdealDrive
from slave_station.sampled_drive import SampledDrive

#: The mode of the safe state's hold (no law uses it).
SAFE_HOLD = 0


def hold_control(stiffness_N_per_m: float, damping_Ns_per_m: float, law_states: int) -> LinearControl:
    """The safe state's position hold, ``u = K (x_hold - x_S) - D v_S``, with the law's states frozen.

    The hold position is passed as the master sample (x_hold, 0).

    Parameters
    ----------
    stiffness_N_per_m, damping_Ns_per_m : float
        The hold's gains K and D.
    law_states : int
        How many states the control law has (they do not move while the hold lasts).

    Returns
    -------
    LinearControl
        The hold.
    """
    frozen = tuple((0.0,) * (2 + law_states) for _ in range(law_states))
    return LinearControl(
        force_state=(-stiffness_N_per_m, -damping_Ns_per_m, *(0.0,) * law_states),
        force_input=(stiffness_N_per_m, damping_Ns_per_m, 0.0, 0.0),
        dynamics_state=frozen, dynamics_input=tuple((0.0,) * 4 for _ in range(law_states)),
        dynamics_force=(0.0,) * law_states, dynamics_environment=(0.0,) * law_states,
    )


class SlaveCore:
    """Control law, slave plant ``m_S x_S'' = F_E + u`` and environment F_E.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    levels : int
        Binary subdivisions of a tick for locating contact and saturation changes.
    """

    def __init__(self, scenario: Scenario, levels: int = DEFAULT_LEVELS) -> None:
        self.law: ControlLaw = control_law(scenario)
        controller, safety = scenario.controller, scenario.safety
        actuator = scenario.plant.slave_force_limit_N
        hold_limit = safety.hold_force_limit_N
        laws = {mode: ForceLaw(self.law.control(mode), actuator) for mode in self.law.modes}
        law_states = next(iter(laws.values())).control.size - 2
        hold = hold_control(controller.K1, safety.hold_damping(controller.K1, controller.mass_range_kg[1]),
                            law_states)
        laws[SAFE_HOLD] = ForceLaw(hold, min(hold_limit, actuator or hold_limit))
        # A law that fits phase 1's samples (switching_fit) has its fit fed by the sampled drive.
        self.drive: Drive = (
            SampledDrive(scenario, laws, levels=levels, phase_fit=getattr(self.law, "phase_fit", None))
            if scenario.drive.kind == "sampled" else IdealDrive(scenario, laws, levels))
        self.registers: tuple[float, ...] = (0.0,) * len(self.law.registers)
        self.tick = 0
        self._environment_N = self.drive.environment_force_N(0)
        #: What the law sensed over the last tick (:data:`common.controller.SENSED`); nothing yet.
        self._sensed: tuple[float, ...] = (0.0, 0.0, self._environment_N, 0.0)

    def step(self, master_position_m: float, master_velocity_m_per_s: float, safe: bool = False) -> None:
        """Advance one tick, tracking the given master sample.

        Parameters
        ----------
        master_position_m, master_velocity_m_per_s : float
            The newest master state the station has (held between arrivals); in the safe state, the
            position to hold and zero.
        safe : bool
            Run the safe state's bounded hold instead of the control law for this tick.
        """
        tick = self.tick
        before = self.drive.sensed_state
        self.drive.advance(tick, SAFE_HOLD if safe else self.law.mode(tick), master_position_m,
                           master_velocity_m_per_s)
        # F_E at the new boundary: what a force sensor reads, and the ground truth published there.
        self._environment_N = self.drive.environment_force_N(tick + 1)
        if not safe:
            self._sensed = (master_position_m, master_velocity_m_per_s, self._environment_N,
                            self.law.sensor_noise_N(tick + 1))
            self.registers = self.law.update(tick, before, self.drive.sensed_state, self.registers,
                                             self._sensed)
        self.tick = tick + 1

    @property
    def state(self) -> tuple[float, float]:
        """(x_S, v_S) at the current tick boundary."""
        return self.drive.state[0], self.drive.state[1]

    @property
    def phase(self) -> int:
        """The law's mode for the tick about to run."""
        return self.law.mode(self.tick)

    @property
    def cycle(self) -> int:
        """The law's cycle index for the tick about to run."""
        return self.law.cycle(self.tick)

    @property
    def held_estimate_N(self) -> float:
        """The estimate of F_E the slave holds."""
        return self.law.held_estimate_N(self.registers)

    @property
    def instantaneous_estimate_N(self) -> float:
        """The observer's live estimate from the true state (ground truth)."""
        return self.law.instantaneous_estimate_N(self.drive.state, self._sensed)

    @property
    def display_force_N(self) -> float:
        """The force the master should display over the coming tick."""
        return self.law.display_force_N(self.tick, self.registers)

    @property
    def environment_force_N(self) -> float:
        """The true F_E at the current tick boundary (ground truth, for recording and metrics)."""
        return self._environment_N
