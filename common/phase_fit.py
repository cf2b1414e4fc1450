"""The environmental force (and the mass) fitted to phase 1's samples, for a sampled drive.

Phase 1 runs the slave under a force the controller knows, sample by sample: the brake's held forces
u_0 ... u_{n-1} over samples of length h_d. With F_E constant over the phase, ``m (v_{i+1} - v_i) = h_d
(F_E + u_i)`` exactly, and the positions at the samples are

    x_j = x_0 + v_0 t_j + a t_j^2 / 2 + b W_j,   W_j = sum_{i<j} h_d^2 (j - i - 1/2) u_i,

with ``a = F_E / m`` and ``b = 1 / m``: linear in (x_0, v_0, a, b). A least-squares fit of the readings
y_0 ... y_n to it gives ``F_E = a / b`` (and the mass 1 / b) from the whole trajectory, where the paper's
estimate ``K0 v`` takes one velocity sample at the phase's end: the fit needs neither the brake to have
converged (a heavy load's transient is what identifies its mass) nor one velocity difference to resolve the
force (the encoder's counts are averaged over the phase).

Where the trajectory cannot tell the mass (a light load, braked to a constant velocity early: then
``x_j`` is a straight line and only a - b F_E = 0 is seen) any b on that line gives the same F_E, and
b is held to the design range ``[1 / m_max, 1 / m_min]``: the residual is a convex quadratic in b, so
the fit over the range is the unconstrained one clipped to it, with (x_0, v_0, a) refitted.
"""

from __future__ import annotations

import math

import numpy as np


class PhaseFit:
    """Collects one phase's readings and forces, and fits F_E and the mass to them (see the module).

    Parameters
    ----------
    sample_s : float
        h_d.
    mass_range_kg : (float, float)
        The design range of the load's mass.
    """

    def __init__(self, sample_s: float, mass_range_kg: tuple[float, float]) -> None:
        self.sample_s = sample_s
        self.inverse_mass_range = (1.0 / mass_range_kg[1], 1.0 / mass_range_kg[0])
        self._readings: list[float] = []
        self._responses: list[float] = []  # W_j
        self._forces_sum = 0.0  # sum of the forces so far
        self._step = 0.0  # W_{j+1} - W_j for the last sample
        #: The last fit: F_E in newtons and the mass in kg (NaN before any).
        self.force_N = math.nan
        self.mass_kg = math.nan

    def start(self) -> None:
        """Begin a phase: forget the last one's samples."""
        self._readings.clear()
        self._responses.clear()
        self._forces_sum = 0.0
        self._step = 0.0

    def sample(self, reading_m: float, force_N: float) -> None:
        """Record one sample: its reading, and the force held over it.

        Parameters
        ----------
        reading_m : float
            y_j.
        force_N : float
            u_j, applied from t_j to t_j+1.
        """
        h2 = self.sample_s * self.sample_s
        self._readings.append(reading_m)
        self._responses.append(self._responses[-1] + self._step if self._responses else 0.0)
        # W_{j+1} = W_j + h^2 (sum_{i<j} u_i + u_j / 2)
        self._step = h2 * (self._forces_sum + 0.5 * force_N)
        self._forces_sum += force_N

    def fit(self, reading_m: float) -> float:
        """Fit F_E to the phase's samples and a last reading at its end (not recorded).

        Parameters
        ----------
        reading_m : float
            y_n, the reading at the phase's end.

        Returns
        -------
        float
            F_E in newtons (NaN with fewer than five readings).
        """
        if len(self._readings) < 4:
            self.force_N = self.mass_kg = math.nan
            return self.force_N
        readings = np.array([*self._readings, reading_m])
        responses = np.array([*self._responses, self._responses[-1] + self._step])
        count = len(readings)
        duration_s = (count - 1) * self.sample_s
        tau = np.arange(count) / (count - 1)  # t / duration: the columns kept of one size
        y = readings - readings[0]
        base = np.column_stack([np.ones(count), tau, 0.5 * tau * tau])
        columns = np.column_stack([base, responses])
        scale = np.linalg.norm(columns, axis=0)
        scale[scale == 0.0] = 1.0
        solution = np.linalg.lstsq(columns / scale, y, rcond=None)[0] / scale
        inverse_mass = float(solution[3])
        low, high = self.inverse_mass_range
        if not low <= inverse_mass <= high:
            inverse_mass = min(max(inverse_mass, low), high) if math.isfinite(inverse_mass) else math.sqrt(
                low * high)
            solution = np.linalg.lstsq(base, y - inverse_mass * responses, rcond=None)[0]
        curvature = float(solution[2]) / (duration_s * duration_s)  # a = F_E / m
        self.mass_kg = 1.0 / inverse_mass
        self.force_N = curvature / inverse_mass
        return self.force_N
