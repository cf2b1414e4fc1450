"""The always-on laws: the PD of phase 2 kept on all the time, with a disturbance observer or a force sensor.

Both track with ``u = K1 (x_M - x_S) + K2' (v_M - v_S)``, K2' the always-on damping
(:attr:`common.config.Controller.tracking_damping_Ns_per_m`), in one mode (``TRACKING``) and without
cycles, and keep one register: the estimate at the end of each tick, which the master is shown.

**Disturbance observer** (``dob``): the reaction-force observer of force-sensorless bilateral control,
``F_hat = Q(s) (m_n s v_S - u)``, ``Q(s) = g / (s + g)``. It is realised without differentiating v_S, with
one state ``c = F_hat - g m_n v_S``: ``c' = -g c - g^2 m_n v_S - g u`` (u the force the actuator applies).
With the true mass m, ``m s v_S - u = F_E``, so ``F_hat - F_E = (Q - 1) F_E + (m_n - m) Q(s) x_S''``.

**Force sensor** (``force_sensor``): the force on the slave read at every tick boundary, exactly or
through a first-order bandwidth ``w_c / (s + w_c)`` (a state of the law, ``c' = w_c (F_E - c)``), plus
seeded Gaussian noise of ``sensor_noise_N`` per reading.
"""

from __future__ import annotations

import numpy as np
from numpy.random import PCG64, SeedSequence

from common.config import Controller
from common.control_law import TRACKING, Values, WithoutSensor
from common.plant import LinearControl


class AlwaysOnLaw(WithoutSensor):
    """What both always-on laws share: the PD, one mode, no cycles, and the register shown to the master.

    Parameters
    ----------
    controller : Controller
        K1 and the always-on damping.
    law_states : int
        The law's own states (after x_S, v_S).
    """

    modes = (TRACKING,)
    period_ticks = 1
    linear = True
    nonlinearity = ""

    def __init__(self, controller: Controller, law_states: int) -> None:
        k1, k2 = controller.K1, controller.tracking_damping_Ns_per_m
        self.force_state = (-k1, -k2, *(0.0,) * law_states)
        self.force_input = (k1, k2, 0.0, 0.0)

    def mode(self, tick: int) -> int:
        """Always ``TRACKING``.

        Parameters
        ----------
        tick : int
            Tick index.

        Returns
        -------
        int
            ``TRACKING``.
        """
        return TRACKING

    def cycle(self, tick: int) -> int:
        """No cycles: 0.

        Parameters
        ----------
        tick : int
            Tick index.

        Returns
        -------
        int
            0.
        """
        return 0

    def _control(self, dynamics_state: tuple[float, ...], dynamics_force: float,
                 dynamics_environment: float) -> LinearControl:
        """The PD, with one state of the law's own whose equation is given."""
        return LinearControl(
            force_state=self.force_state, force_input=self.force_input, dynamics_state=(dynamics_state,),
            dynamics_input=((0.0, 0.0, 0.0, 0.0),), dynamics_force=(dynamics_force,),
            dynamics_environment=(dynamics_environment,),
        )

    def update(
        self, tick: int, before: Values, after: Values, registers: Values, sensed: Values
    ) -> tuple[float, ...]:
        """The register takes the live estimate at the tick's end, plus a sensor's noise (0 without one).

        Parameters
        ----------
        tick : int
            The tick that just ended.
        before, after : sequence of float
            X at its start and end.
        registers : sequence of float
            The registers before it.
        sensed : sequence of float
            :data:`common.control_law.SENSED` over the tick.

        Returns
        -------
        tuple of float
            The new register.
        """
        return (self.instantaneous_estimate_N(after, sensed) + sensed[3],)

    def held_estimate_N(self, registers: Values) -> float:
        """The last estimate.

        Parameters
        ----------
        registers : sequence of float
            The registers.

        Returns
        -------
        float
            The estimate in newtons.
        """
        return registers[0]

    def display_force_N(self, tick: int, registers: Values) -> float:
        """The last estimate, as held.

        Parameters
        ----------
        tick : int
            The boundary.
        registers : sequence of float
            The registers.

        Returns
        -------
        float
            The estimate in newtons.
        """
        return registers[0]


class DisturbanceObserverLaw(AlwaysOnLaw):
    """The always-on PD with the disturbance observer ``F_hat = g / (s + g) (m_n s v_S - u)`` (see above).

    X = (x_S, v_S, c), c = F_hat - g m_n v_S.

    Parameters
    ----------
    controller : Controller
        K1, the always-on damping, the nominal mass m_n and the cutoff g.
    """

    name = "dob"
    registers = ("F_hat",)

    def __init__(self, controller: Controller) -> None:
        super().__init__(controller, 1)
        self.cutoff_rad_s = controller.dob_cutoff_rad_s
        self.nominal_mass_kg = controller.dob_nominal_mass_kg
        self._velocity_gain = self.cutoff_rad_s * self.nominal_mass_kg  # g m_n

    def control(self, mode: int) -> LinearControl:
        """The PD, and the observer's state ``c' = -g c - g^2 m_n v_S - g u``.

        Parameters
        ----------
        mode : int
            ``TRACKING``.

        Returns
        -------
        LinearControl
            On X = (x_S, v_S, c).
        """
        g = self.cutoff_rad_s
        return self._control((0.0, -g * self._velocity_gain, -g), -g, 0.0)

    def instantaneous_estimate_N(self, state: Values, sensed: Values) -> float:
        """The observer's output ``c + g m_n v_S``.

        Parameters
        ----------
        state : sequence of float
            X = (x_S, v_S, c).
        sensed : sequence of float
            :data:`common.control_law.SENSED` of the last tick (unused).

        Returns
        -------
        float
            F_hat in newtons.
        """
        return state[2] + self._velocity_gain * state[1]


#: The noise's stream in the seed, beside the link directions' (:mod:`scenarios.link.impairment`).
SENSOR_NOISE_STREAM = 0x53454E53
#: Readings per block of noise drawn at once.
NOISE_BLOCK = 1024


class SensorNoise:
    """Seeded Gaussian noise, one draw per reading, the same for a reading whatever came before.

    Reading k (a tick boundary, or a drive's sample) owns the k-th 64-bit number of PCG64 seeded with
    ``SeedSequence([seed mod 2**64, stream])``, turned into a standard normal by the inverse CDF; blocks
    of :data:`NOISE_BLOCK` are drawn at once, skipping earlier ones with ``PCG64.advance``.

    Parameters
    ----------
    sigma_N : float
        The standard deviation (in the reading's unit); 0 for no noise.
    seed : int
        The scenario seed.
    stream : int
        Which reading's noise: the force sensor's (:data:`SENSOR_NOISE_STREAM`) or another's, so that two
        noises of one scenario are independent.
    """

    def __init__(self, sigma_N: float, seed: int, stream: int = SENSOR_NOISE_STREAM) -> None:
        self.sigma_N = sigma_N
        self._seed = SeedSequence([seed % 2**64, stream])
        self._block = -1
        self._values: list[float] = []

    def __call__(self, tick: int) -> float:
        """The noise of the reading at boundary ``tick``.

        Parameters
        ----------
        tick : int
            The reading's index, >= 0.

        Returns
        -------
        float
            The noise.
        """
        if self.sigma_N == 0.0:
            return 0.0
        block, index = divmod(tick, NOISE_BLOCK)
        if block != self._block:
            from scipy.special import ndtri  # only a noisy sensor needs it

            bits = PCG64(self._seed)
            bits.advance(block * NOISE_BLOCK)
            # The top 53 bits, centred in their interval, give a uniform strictly inside (0, 1).
            uniform = ((bits.random_raw(NOISE_BLOCK) >> np.uint64(11)).astype(float) + 0.5) * 2.0**-53
            self._values = (self.sigma_N * ndtri(uniform)).tolist()
            self._block = block
        return self._values[index]

    def values(self, first: int, count: int) -> list[float]:
        """The noises of ``count`` consecutive readings from ``first`` on, as :meth:`__call__` gives them.

        Parameters
        ----------
        first : int
            The first reading's index, >= 0.
        count : int
            How many.

        Returns
        -------
        list of float
            The noises.
        """
        if self.sigma_N == 0.0:
            return [0.0] * count
        out: list[float] = []
        index = first
        while len(out) < count:
            self(index)  # the reading's block, drawn if it is not the one held
            at = index % NOISE_BLOCK
            take = min(count - len(out), NOISE_BLOCK - at)
            out += self._values[at : at + take]
            index += take
        return out


class ForceSensorLaw(AlwaysOnLaw):
    """The always-on PD with a force sensor on the slave: exact, or of first-order bandwidth, plus noise.

    Parameters
    ----------
    controller : Controller
        K1, the always-on damping, the sensor's cutoff and noise.
    seed : int
        The scenario seed, for the noise.
    """

    name = "force_sensor"
    registers = ("F_sensed",)

    def __init__(self, controller: Controller, seed: int) -> None:
        self.cutoff_rad_s = controller.sensor_cutoff_rad_s
        super().__init__(controller, 0 if self.cutoff_rad_s is None else 1)
        self.noise = SensorNoise(controller.sensor_noise_N, seed)

    def control(self, mode: int) -> LinearControl:
        """The PD; with a bandwidth, the sensor's state ``c' = w_c (F_E - c)``.

        Parameters
        ----------
        mode : int
            ``TRACKING``.

        Returns
        -------
        LinearControl
            On X = (x_S, v_S) or (x_S, v_S, c).
        """
        if self.cutoff_rad_s is None:
            return LinearControl(force_state=self.force_state, force_input=self.force_input)
        w = self.cutoff_rad_s
        return self._control((0.0, 0.0, -w), 0.0, w)

    def sensor_noise_N(self, tick: int) -> float:
        """The reading's noise at boundary ``tick``.

        Parameters
        ----------
        tick : int
            The boundary.

        Returns
        -------
        float
            The noise in newtons.
        """
        return self.noise(tick)

    def instantaneous_estimate_N(self, state: Values, sensed: Values) -> float:
        """The sensor's noise-free output: F_E, or its filtered value c.

        Parameters
        ----------
        state : sequence of float
            X.
        sensed : sequence of float
            :data:`common.control_law.SENSED` of the last tick: F_E at its end.

        Returns
        -------
        float
            The output in newtons.
        """
        return sensed[2] if self.cutoff_rad_s is None else state[2]
