"""The drive boundary: what a sampled controller needs of its robot, and the simulated robot.

A sampled drive (:mod:`slave_station.sampled_drive`) talks to its robot through :class:`Robot` alone. At
every sample it reads the encoder and then commands a force, which the robot holds until the next
command (a zero-order hold). :class:`SimulatedRobot` is the robot of the offline and real-time runs: the
slave joint and its environment, integrated exactly between samples (:class:`slave_station.drive.IdealDrive`
with no law of its own: the held force is constant over a sample, so the hold is exact), read through an
incremental encoder's quantisation and a seeded noise. A real drive replaces it (``docs/drive.md``).
"""

from __future__ import annotations

from typing import Protocol

from common.config import Scenario
from common.exact_flow import DEFAULT_LEVELS
from common.observers import SensorNoise
from common.plant import LinearControl
from slave_station.drive import ForceLaw, IdealDrive

#: The noise stream of the encoder's readings (independent of a force sensor's).
ENCODER_NOISE_STREAM = 0x454E434F
#: The simulated joint's only mode: no law of its own, the commanded force enters as a held input.
_FREE = 0
_NO_CONTROL = LinearControl(force_state=(0.0, 0.0), force_input=(0.0, 0.0, 0.0, 0.0))


class Robot(Protocol):
    """A robot as a sampled drive sees it: an encoder to read and a force to command, once a sample.

    The drive calls, at every sample in turn, :meth:`read_position_m` and then :meth:`command_force_N`;
    the robot holds the force until the next command, and the next reading is of the next sample.

    Attributes
    ----------
    sample_s : float
        The sample period, 1 / ``drive.rate_hz``.
    state : tuple of float
        The joint's true (x_S, v_S) now, for the recording and the metrics (ground truth: a real robot
        gives NaN, as it gives for the environment's force).
    """

    sample_s: float
    state: tuple[float, float]

    def read_position_m(self) -> float:
        """The encoder's reading of the joint's position at the current sample, in metres."""
        ...

    def command_force_N(self, force_N: float) -> None:
        """Hold a force on the joint until the next command; the next reading is of the next sample."""
        ...

    def environment_force_N(self) -> float:
        """The environment's true force on the joint now (ground truth; NaN where no one knows it)."""
        ...


class SimulatedRobot:
    """The slave joint and its environment, exact between samples, read through an encoder.

    The encoder is incremental: its reading is ``q floor(x / q)`` for a resolution q > 0 (x itself for
    q = 0), plus Gaussian noise of ``drive.position_noise_m``, seeded by the scenario's seed and the
    sample's index (:class:`common.observers.SensorNoise`).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario: the slave joint, its environment, and ``[drive]``.
    levels : int
        Binary subdivisions of a sample for locating contact and friction changes.
    """

    def __init__(self, scenario: Scenario, levels: int = DEFAULT_LEVELS) -> None:
        from slave_station.sampled_kernel import encoder_reading  # numba: only sampled drives import it

        self._encoder = encoder_reading
        drive = scenario.drive
        self.sample_s = drive.sample_s
        self.resolution_m = drive.encoder_resolution_m
        #: The noise of the readings, by the sample's index.
        self.noise = SensorNoise(drive.position_noise_m, scenario.seed, ENCODER_NOISE_STREAM)
        #: The joint, stepped one sample at a time.
        self.joint = IdealDrive(scenario, {_FREE: ForceLaw(_NO_CONTROL, None)}, levels, tick_s=self.sample_s)
        #: The index of the current sample.
        self.sample = 0

    @property
    def state(self) -> tuple[float, float]:
        """The joint's true (x_S, v_S) now."""
        return self.joint.state[0], self.joint.state[1]

    def read_position_m(self) -> float:
        """The encoder's reading at the current sample.

        Returns
        -------
        float
            The quantised, noisy position in metres.
        """
        return self._encoder(self.joint.state[0], self.resolution_m) + self.noise(self.sample)

    def command_force_N(self, force_N: float) -> None:
        """Hold a force over the current sample: the joint moves on to the next sample.

        Parameters
        ----------
        force_N : float
            The actuator's force.
        """
        self.joint.advance(self.sample, _FREE, 0.0, 0.0, force_N)
        self.sample += 1

    def environment_force_N(self) -> float:
        """The true F_E at the current sample.

        Returns
        -------
        float
            F_E in newtons.
        """
        return self.joint.environment_force_N(self.sample)
