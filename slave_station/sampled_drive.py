"""The control law as a drive runs it: from encoder samples, at the drive's rate, with a held force.

A :class:`SampledDrive` is a :class:`slave_station.drive.Drive` whose law is computed, ``rate_hz /
timing.rate_hz`` times a tick, from what a drive has: the encoder's reading y_j of sample j (its
:class:`slave_station.robot.Robot`), never the true state. At each sample t_j:

- the velocity estimate: the backward difference ``d_j = (y_j - y_{j-1}) / h_d``, through a first-order
  filter of cutoff f_c when one is set, ``v_j = v_{j-1} + g (d_j - v_{j-1})`` with ``g = 1 - exp(-2 pi
  f_c h_d)`` (the filter's exact response to a difference held over the sample; g = 1 without it);
- the force of the mode in force, ``u_j = force_state . (y_j, v_j, c_j) + force_input . (x_M(t_j), v_M, 0,
  1)`` with the master sample extrapolated as in the ideal drive (a drive has no F_t; no law reads it),
  limited to the actuator's force;
- the force applied over [t_j, t_j+1): u_j, or with ``computation_delay_samples = 1``, u_{j-1};
- the law's own states c (a cruise reference, an observer's filter) by the exact discretisation of their
  equation with its inputs held over the sample: ``c_{j+1} = Phi c_j + G (y_j, v_j, x_M, v_M, 0, 1, u,
  F_E)``, u the applied force and F_E the force a sensor reads at t_j.

The controller's state between samples is ``(y_{j-1}, v_{j-1}, u_{j-1}, c)``. The law's registers are
updated at the tick boundaries from what the controller sees there, ``(y, v, c)`` of the boundary's sample
(:attr:`SampledDrive.sensed_state`): the memory takes ``K0 v`` from samples, as a drive would. The reading
of a boundary is taken once, at the end of the tick, and is the first sample of the next.

The arithmetic of each step is written once, in :mod:`slave_station.sampled_kernel` (compiled), and
called from here sample by sample, by the stability analysis on unit vectors (without quantisation,
noise or a limit every step is linear: :meth:`SampledController.sample`), and over whole ticks on the
simulated robot (:class:`_CompiledTick`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from common.config import Scenario
from common.control_law import ESTIMATION
from common.exact_flow import DEFAULT_LEVELS, NODES, TickPieces
from common.matrix_exponential import expm
from common.phase_fit import PhaseFit
from common.plant import LinearControl
from slave_station.drive import ForceLaw
from slave_station.robot import Robot, SimulatedRobot

#: What the controller keeps between samples before the law's own states: the last reading, the last
#: velocity estimate and the last commanded force.
CONTROLLER_STATE = ("y_prev", "v_hat", "u_prev")


@dataclass(frozen=True)
class SampledLaw:
    """One mode's force law as the drive computes it, and its own states' exact one-sample map.

    Attributes
    ----------
    force_state : ndarray
        Gains on (y, v, c).
    force_input : ndarray
        Gains on (x_M, v_M, 1).
    transition : ndarray
        Phi, (n_c, n_c).
    inputs : ndarray
        G, (n_c, 8) on (y, v, x_M, v_M, F_t = 0, 1, u, F_E).
    limit_N : float
        The actuator's limit (infinite for none).
    """

    force_state: np.ndarray
    force_input: np.ndarray
    transition: np.ndarray
    inputs: np.ndarray
    limit_N: float

    @classmethod
    def of(cls, law: ForceLaw, sample_s: float) -> SampledLaw:
        """The sampled form of a force law.

        Parameters
        ----------
        law : ForceLaw
            The law's continuous form (:meth:`common.control_law.ControlLaw.control`) and limit.
        sample_s : float
            h_d.

        Returns
        -------
        SampledLaw
            The law's gains and the exact zero-order-hold map of its own states.
        """
        control: LinearControl = law.control
        if control.force_input[2] != 0.0 or any(row[2] != 0.0 for row in control.dynamics_input):
            raise ValueError("a sampled drive cannot give a law the environment's time force F_t")
        n_c = control.size - 2
        transition, inputs = np.zeros((n_c, n_c)), np.zeros((n_c, 8))
        if n_c:
            dynamics = np.array(control.dynamics_state, dtype=float)
            driving = np.column_stack([dynamics[:, :2], np.array(control.dynamics_input, dtype=float),
                                       control.dynamics_force, control.dynamics_environment])
            # exp([[A, I], [0, 0]] h) holds exp(A h) and int_0^h exp(A s) ds side by side.
            generator = np.zeros((2 * n_c, 2 * n_c))
            generator[:n_c, :n_c] = dynamics[:, 2:]
            generator[:n_c, n_c:] = np.eye(n_c)
            exponential = expm(generator * sample_s)
            transition = np.ascontiguousarray(exponential[:n_c, :n_c])
            inputs = np.ascontiguousarray(exponential[:n_c, n_c:] @ driving)
        f = control.force_input
        return cls(np.array(control.force_state, dtype=float), np.array((f[0], f[1], f[3])), transition,
                   inputs, math.inf if law.limit_N is None else law.limit_N)

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """The law as :func:`slave_station.sampled_kernel.control_sample` takes it."""
        return self.force_state, self.force_input, self.transition, self.inputs, self.limit_N


class SampledController:
    """The drive's controller: the velocity estimate, each mode's law and its states, at every sample.

    The arithmetic is :mod:`slave_station.sampled_kernel`'s, compiled.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (``[drive]``).
    laws : mapping of int to ForceLaw
        The force law of each mode.
    """

    def __init__(self, scenario: Scenario, laws: Mapping[int, ForceLaw]) -> None:
        from slave_station import sampled_kernel  # numba: only sampled drives import it

        self.kernel = sampled_kernel
        drive = scenario.drive
        self.sample_s = drive.sample_s
        cutoff = drive.velocity_filter_hz
        #: The velocity filter's gain g (1: the plain backward difference).
        self.filter_gain = 1.0 - math.exp(-2.0 * math.pi * cutoff * self.sample_s) if cutoff else 1.0
        self.delayed = drive.computation_delay_samples == 1
        self.laws = {mode: SampledLaw.of(law, self.sample_s) for mode, law in laws.items()}
        #: The size of the law's own states.
        self.law_states = len(next(iter(self.laws.values())).force_state) - 2
        #: Whether some mode's states read F_E (a force sensor's): the drive then reads it at every sample.
        self.senses_environment = any(bool(np.any(law.inputs[:, -1])) for law in self.laws.values())

    def initial(self, reading_m: float) -> np.ndarray:
        """The controller's state before the first sample: no motion seen, no force, the law's states zero.

        Parameters
        ----------
        reading_m : float
            The first reading.

        Returns
        -------
        ndarray
            :data:`CONTROLLER_STATE` and c.
        """
        controller = np.zeros(len(CONTROLLER_STATE) + self.law_states)
        controller[0] = reading_m
        return controller

    def velocity(self, controller: Sequence[float], reading_m: float) -> float:
        """The velocity estimate at a sample, from the controller's state and the sample's reading.

        Parameters
        ----------
        controller : sequence of float
            :data:`CONTROLLER_STATE` and c.
        reading_m : float
            y_j.

        Returns
        -------
        float
            v_j.
        """
        return self.kernel.estimated_velocity(np.asarray(controller, dtype=float), reading_m, self.sample_s,
                                              self.filter_gain)

    def step(self, mode: int, controller: np.ndarray, reading_m: float, master_position_m: float,
             master_velocity_m_per_s: float, environment_N: float) -> float:
        """One sample of the controller, its state updated in place: the force to apply over it.

        Parameters
        ----------
        mode : int
            The law's mode in force.
        controller : ndarray
            :data:`CONTROLLER_STATE` and c before the sample; after it on return.
        reading_m : float
            y_j.
        master_position_m, master_velocity_m_per_s : float
            The master sample at t_j.
        environment_N : float
            F_E as a sensor reads it at t_j (only a law with a sensor's state uses it).

        Returns
        -------
        float
            The applied force.
        """
        return self.kernel.control_sample(*self.laws[mode].arrays, self.delayed, self.sample_s,
                                          self.filter_gain, controller, reading_m, master_position_m,
                                          master_velocity_m_per_s, environment_N)

    def sample(self, mode: int, controller: Sequence[float], reading_m: float, master_position_m: float,
               master_velocity_m_per_s: float, environment_N: float) -> tuple[float, tuple[float, ...]]:
        """:meth:`step` on a copy: the applied force and the state after the sample (the analysis's form).

        Parameters
        ----------
        mode : int
            The law's mode in force.
        controller : sequence of float
            :data:`CONTROLLER_STATE` and c before the sample.
        reading_m : float
            y_j.
        master_position_m, master_velocity_m_per_s : float
            The master sample at t_j.
        environment_N : float
            F_E as a sensor reads it at t_j.

        Returns
        -------
        (float, tuple of float)
            The applied force, and the controller's state after the sample.
        """
        after = np.array(controller, dtype=float)
        applied = self.step(mode, after, reading_m, master_position_m, master_velocity_m_per_s, environment_N)
        return applied, tuple(after.tolist())


class SampledDrive:
    """The slave's robot under a law computed from encoder samples at the drive's rate (the module).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario, ``drive.kind = "sampled"``.
    laws : mapping of int to ForceLaw
        The force law of each mode.
    robot : Robot, optional
        The robot, stepped sample by sample; by default the simulated one
        (:class:`slave_station.robot.SimulatedRobot`), whose ticks run compiled where they can
        (:class:`_CompiledTick`).
    levels : int
        Binary subdivisions of a sample for locating contact and friction changes (simulated robot).
    phase_fit : PhaseFit, optional
        A fit to feed with the readings and applied forces of every run of ``fit_mode``'s ticks
        (``switching_fit``'s phase 1), started afresh at each.
    fit_mode : int
        The mode whose samples the fit takes.
    """

    def __init__(self, scenario: Scenario, laws: Mapping[int, ForceLaw], robot: Robot | None = None,
                 levels: int = DEFAULT_LEVELS, phase_fit: PhaseFit | None = None,
                 fit_mode: int = ESTIMATION) -> None:
        self.robot: Robot = SimulatedRobot(scenario, levels) if robot is None else robot
        self.phase_fit, self.fit_mode = phase_fit, fit_mode
        self._mode: int | None = None  # the last tick's mode
        self.controller = SampledController(scenario, laws)
        self.samples_per_tick = scenario.samples_per_tick
        self._reading_m = self.robot.read_position_m()
        self._controller = self.controller.initial(self._reading_m)
        #: What the law sees at the current boundary: (y, v, c) of its sample.
        self.sensed_state: tuple[float, ...] = self._view()
        self._compiled = _CompiledTick.of(self.robot, self) if robot is None else None

    def _view(self) -> tuple[float, ...]:
        """(y, v, c) at the current sample, from its reading."""
        reading, controller = self._reading_m, self._controller
        return (reading, self.controller.velocity(controller, reading), *controller[3:].tolist())

    @property
    def state(self) -> tuple[float, ...]:
        """The true (x_S, v_S) and the law's own states c (as the controller holds them)."""
        x, v = self.robot.state
        return (x, v, *self._controller[3:].tolist())

    def advance(self, tick: int, mode: int, master_position_m: float, master_velocity_m_per_s: float) -> None:
        """Run the tick's samples under one mode of the law, tracking the given master sample.

        Parameters
        ----------
        tick : int
            The tick about to run.
        mode : int
            The law's mode.
        master_position_m, master_velocity_m_per_s : float
            The master sample at the tick's start; at sample j the law sees ``x_M + v_M j h_d``.
        """
        fit = self.phase_fit if mode == self.fit_mode else None
        if fit is not None and self._mode != mode:
            fit.start()
        self._mode = mode
        if self._compiled is not None and self._compiled.run(tick, mode, master_position_m,
                                                             master_velocity_m_per_s, fit):
            return
        robot, sample = self.robot, self.controller.step
        step = self.controller.sample_s * master_velocity_m_per_s
        reading, controller = self._reading_m, self._controller
        senses = self.controller.senses_environment
        for j in range(self.samples_per_tick):
            if j:
                reading = robot.read_position_m()
            sensed_N = robot.environment_force_N() if senses else 0.0
            force = sample(mode, controller, reading, master_position_m + j * step, master_velocity_m_per_s,
                           sensed_N)
            if fit is not None:
                fit.sample(reading, force)
            robot.command_force_N(force)
        self._reading_m = robot.read_position_m()
        self.sensed_state = self._view()

    def environment_force_N(self, tick: int) -> float:
        """The robot's true F_E at the current boundary (``tick``, the boundary the drive has reached).

        Parameters
        ----------
        tick : int
            The boundary index.

        Returns
        -------
        float
            F_E in newtons.
        """
        return self.robot.environment_force_N()


class _CompiledTick:
    """A drive's ticks on its simulated robot in one compiled call each (:func:`sampled_kernel.run_tick`)."""

    def __init__(self, robot: SimulatedRobot, drive: SampledDrive) -> None:
        self.robot, self.drive = robot, drive
        joint = robot.joint
        self._force = joint.time_force
        self._tick_s = robot.sample_s * drive.samples_per_tick
        self._pieces = TickPieces(self._force.breakpoints, self._tick_s, joint.flow.units)
        self._joint = np.ascontiguousarray(joint.flow.maps[0][0])
        samples = drive.samples_per_tick
        # The tick's arrays, filled in place at every tick.
        self._readings = np.zeros(samples + 1)
        self._forces = np.zeros(samples)
        self._noise_free = np.zeros(samples)
        self._nodes = np.zeros(4)
        self._state = np.zeros(2)
        # Compiled (or loaded from the cache) here, on a scratch controller: a station's first tick is not
        # the place for it.
        self._call(next(iter(drive.controller.laws)), np.zeros_like(drive._controller), self._noise_free,
                   0.0, 0.0)

    def _call(self, mode: int, controller: np.ndarray, noises: np.ndarray, master_position_m: float,
              master_velocity_m_per_s: float) -> None:
        """The kernel over one tick, from and into the tick's arrays and ``controller``."""
        control = self.drive.controller
        force_state, force_input, transition, inputs, limit = control.laws[mode].arrays
        control.kernel.run_tick(self._joint, self._state, controller, self._nodes, control.kernel.FIT_MATRIX,
                                noises, self._readings, self._forces, self.robot.resolution_m,
                                control.sample_s, control.filter_gain, control.delayed, force_state,
                                force_input, transition, inputs, limit, master_position_m,
                                master_velocity_m_per_s)

    @classmethod
    def of(cls, robot: Robot, drive: SampledDrive) -> _CompiledTick | None:
        """The compiled ticks of a drive where they apply: a simulated joint linear in one mode."""
        if not isinstance(robot, SimulatedRobot) or drive.controller.senses_environment:
            return None
        if robot.joint.walls or robot.joint.friction.dry:
            return None
        return cls(robot, drive)

    def run(self, tick: int, mode: int, master_position_m: float, master_velocity_m_per_s: float,
            fit: PhaseFit | None) -> bool:
        """Run the tick compiled; False (nothing done) when a breakpoint of F_t falls inside it."""
        force, t_a, h = self._force, tick * self._tick_s, self._tick_s
        pieces = self._pieces.pieces(tick)
        # One piece, and the whole tick: a breakpoint that rounding puts a hair inside the tick's end or
        # start still makes a piece of its own times, which the sample-by-sample path follows.
        if len(pieces) > 1 or pieces[0][1:] != (t_a, (tick + 1) * self._tick_s):
            return False
        robot, drive = self.robot, self.drive
        samples = drive.samples_per_tick
        self._nodes[:] = (force.value(t_a), force.value(t_a + NODES[1] * h), force.value(t_a + NODES[2] * h),
                          force.left_value(t_a + h))
        noise = robot.noise
        noises = (self._noise_free if noise.sigma_N == 0.0
                  else np.array(noise.values(robot.sample + 1, samples)))
        state = self._state
        state[:] = robot.joint.state
        readings, forces = self._readings, self._forces
        readings[0] = drive._reading_m
        self._call(mode, drive._controller, noises, master_position_m, master_velocity_m_per_s)
        robot.joint.state = (float(state[0]), float(state[1]))
        robot.sample += samples
        if fit is not None:
            for reading, applied in zip(readings[:-1].tolist(), forces.tolist(), strict=True):
                fit.sample(reading, applied)
        drive._reading_m = float(readings[samples])
        drive.sensed_state = drive._view()
        return True
