"""How the slave's tick map varies with its mass: the exact derivative and a bound on the second one.

With gamma = 1 / m_S the slave's closed loop is ``A = A_0 + gamma A_1``
(:func:`common.plant.slave_loop_parts`), so the generator of its exact tick map is affine in gamma,
``X(gamma) = X_0 + gamma X_1`` (:func:`common.exact_flow.augmented_generator`), and the map is
``e^{X(gamma)}``. The first derivative is one Frechet derivative of the matrix exponential; the second is
bounded entrywise over a cell of masses (:class:`MassSensitivity`).

On a sampled drive the tick map is the product of its N sample maps, each affine in gamma (the held
force's effect on the joint is ``gamma`` times a fixed vector, the controller does not know the mass):
``S(gamma) = prod_j (A_j + gamma B_j)``, a polynomial of degree N. Its derivative follows from the product
rule, and on a cell [gamma_lo, gamma_hi] its second derivative is bounded by the Bernstein coefficients of
the product, which hold the polynomial's values in their convex hull (:class:`SampledMassSensitivity`).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from common.config import Scenario
from common.control_law import ControlLaw
from common.exact_flow import CHAIN_FACTORIALS, augmented_generator
from common.plant import SLAVE_INPUTS, LinearControl, Saturation, slave_loop_parts
from scenarios.stability.slave_model import sample_maps, slave_columns, tick_block, tick_square


class MassSensitivity:
    """The slave's augmented system for one mode of the law, ``X(gamma) = X_0 + gamma X_1``.

    Parameters
    ----------
    law : ControlLaw
        The control law.
    mode : int
        One of its modes.
    tick_s : float
        The tick h.
    """

    def __init__(self, law: ControlLaw, mode: int, tick_s: float) -> None:
        control = law.control(mode)
        a0, b0, a1, b1 = slave_loop_parts((), 0, control, Saturation.LINEAR, None)
        self.h = tick_s
        self.n = control.size
        self.x0 = augmented_generator(a0, b0, tick_s)
        self.x1 = augmented_generator(a1, b1, tick_s, chain=False)
        p = len(SLAVE_INPUTS)
        # Columns of [Phi | G_0 .. G_3] used by the loop, with the factorials of the chain's start values.
        scale = np.concatenate([np.ones(self.n), np.repeat(CHAIN_FACTORIALS, p)])
        self.columns = np.array(slave_columns(self.n))
        self.column_scale = scale[self.columns]
        # A brake u = -c (v_S - r) towards a reference r that is constant over the tick (r = 0: the switching
        # controller's phase 1; r = v_M or a held state of the law's: cruise), with analytic bounds.
        self.brake_reference = _brake_reference(control)
        self.brake = self.brake_reference is not None
        self.brake_rate = -float(control.force_state[1]) * tick_s  # c

    def block_and_derivative(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """The used block S(gamma) and dS/dgamma, from one Frechet derivative of expm.

        Parameters
        ----------
        gamma : float
            1 / m_S.

        Returns
        -------
        (ndarray, ndarray)
            Both of shape (n, n + 3), on :func:`scenarios.stability.slave_model.slave_columns`.
        """
        x = self.x0 + gamma * self.x1
        e, d = scipy.linalg.expm_frechet(x, self.x1, compute_expm=True)
        take = np.ix_(range(self.n), self.columns)
        return e[take] * self.column_scale, d[take] * self.column_scale

    def _log_norm(self, gamma: float, weights: np.ndarray) -> float:
        y = (self.x0 + gamma * self.x1) * (weights[None, :] / weights[:, None])
        return float(np.linalg.eigvalsh(0.5 * (y + y.T))[-1])

    def balance_weights(self, gamma: float) -> np.ndarray:
        """Diagonal weights W (as a vector) that balance X(gamma), for :meth:`second_derivative_bound`.

        Parameters
        ----------
        gamma : float
            1 / m_S.

        Returns
        -------
        ndarray
            Positive weights, one per row of X.
        """
        x = self.x0 + gamma * self.x1
        _, (w, _) = scipy.linalg.matrix_balance(np.abs(x) + np.abs(self.x1), permute=False, separate=True)
        return np.asarray(w, dtype=float)

    def second_derivative_bound(self, gamma_low: float, gamma_high: float, w: np.ndarray) -> np.ndarray:
        """Entrywise bound B, ``|d^2 S / d gamma^2| <= B`` on [gamma_low, gamma_high].

        The general bound: ``d^2/dgamma^2 e^X = 2 int_simplex e^{s1 X} X1 e^{s2 X} X1 e^{s3 X}``, so in the
        coordinates ``Y = W^-1 X W`` (W diagonal) its norm is at most ``||W^-1 X1 W||^2 exp(max(mu(Y), 0))``,
        and the logarithmic norm mu is convex in gamma, so its maximum over the cell is at an end. An entry
        of a matrix is at most its norm; any positive weights W are valid (see :meth:`balance_weights`).

        Parameters
        ----------
        gamma_low, gamma_high : float
            The cell.
        w : ndarray
            The weights.

        Returns
        -------
        ndarray, shape (n, n + 3)
            The bound.
        """
        y1 = self.x1 * (w[None, :] / w[:, None])
        mu = max(self._log_norm(gamma_low, w), self._log_norm(gamma_high, w), 0.0)
        norm_sq = float(np.linalg.norm(y1, 2)) ** 2 * math.exp(mu)
        rows = w[: self.n]
        cols = w[self.columns]
        bound = norm_sq * np.outer(rows, 1.0 / cols) * self.column_scale[None, :]
        if self.brake:
            bound = np.minimum(bound, self._brake_bound(gamma_low))
        return bound

    def _brake_bound(self, gamma_low: float) -> np.ndarray:
        """Analytic bound for the brake: psi = e^{-c gamma}, phi = h g(c gamma).

        The tick map is x_S <- x_S + h r + phi (v_S - r), v_S <- r + psi (v_S - r), the law's states held.
        psi'' = c^2 e^{-c gamma} and phi'' = h c^2 g''(c gamma) with g''(x) = int_0^1 t^2 e^{-x t} dt;
        both are positive and decreasing in gamma, so their largest value on the cell is at its low end.
        The reference's column holds 1 - psi and h - phi, whose second derivatives are their negatives; the
        other used entries do not depend on gamma (x_S' has coefficient 1, and nothing else enters).
        """
        c = self.brake_rate
        x = c * gamma_low
        bound = np.zeros((self.n, len(self.columns)))
        columns = [1] if self.brake_reference == _NO_REFERENCE else [1, self.brake_reference]
        for column in columns:
            bound[0, column] = self.h * c * c * _g2(x)
            bound[1, column] = c * c * math.exp(-x)
        return bound


#: :func:`_brake_reference` of a brake towards zero.
_NO_REFERENCE = -1


def _brake_reference(control: LinearControl) -> int | None:
    """Whether a mode is a brake ``u = -c (v_S - r)``, r held over the tick: None, or r's used column.

    r is zero (:data:`_NO_REFERENCE`), the master's velocity sample (column n + 1 of
    :func:`scenarios.stability.slave_model.slave_columns`) or one of the law's own states, which must all be
    held (no dynamics).
    """
    state, inputs = control.force_state, control.force_input
    n = control.size
    held = not any(any(row) for row in (*control.dynamics_state, *control.dynamics_input)) and not any(
        (*control.dynamics_force, *control.dynamics_environment))
    if n < 2 or state[0] != 0.0 or not state[1] < 0.0 or any(inputs[i] != 0.0 for i in (0, 2, 3)) or not held:
        return None
    gain = -state[1]
    references = {n + 1: inputs[1], **{j: state[j] for j in range(2, n)}}
    nonzero = [column for column, value in references.items() if value != 0.0]
    if not nonzero:
        return _NO_REFERENCE
    if len(nonzero) == 1 and references[nonzero[0]] == gain:
        return nonzero[0]
    return None


def _g2(x: float) -> float:
    """int_0^1 t^2 e^{-x t} dt for x >= 0, without cancellation."""
    if x < 0.5:
        # Alternating series with terms decreasing in magnitude: sum_k (-x)^k / (k! (k + 3)).
        total, term, k = 0.0, 1.0, 0
        while True:
            add = term / (k + 3)
            total += add
            if abs(add) < 1e-18 * abs(total):
                return total
            k += 1
            term *= -x / k
    return (2.0 - math.exp(-x) * (x * x + 2.0 * x + 2.0)) / x**3


class SampledMassSensitivity:
    """The sampled drive's tick map for one mode of the law as a product of maps affine in gamma.

    Parameters
    ----------
    scenario : Scenario
        The scenario (a sampled drive).
    law : ControlLaw
        The control law.
    mode : int
        One of its modes.
    """

    def __init__(self, scenario: Scenario, law: ControlLaw, mode: int) -> None:
        at_zero = [tick_square(m) for m in sample_maps(scenario, law, math.inf)[mode]]
        at_one = [tick_square(m) for m in sample_maps(scenario, law, 1.0)[mode]]
        self._constant = at_zero
        self._slope = [one - zero for one, zero in zip(at_one, at_zero, strict=True)]
        self.n = at_zero[0].shape[0] - 3

    def block_and_derivative(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """The block S(gamma) and dS/dgamma, by the product rule.

        Parameters
        ----------
        gamma : float
            1 / m_S.

        Returns
        -------
        (ndarray, ndarray)
            Both of shape (n, n + 3), as :class:`scenarios.stability.slave_model.SlaveModel` has the block.
        """
        product = np.eye(self.n + 3)
        derivative = np.zeros_like(product)
        for constant, slope in zip(self._constant, self._slope, strict=True):
            factor = constant + gamma * slope
            derivative = factor @ derivative + slope @ product
            product = factor @ product
        return tick_block(product, self.n), tick_block(derivative, self.n)

    def balance_weights(self, gamma: float) -> np.ndarray:
        """Unit weights: :meth:`second_derivative_bound` needs none.

        Parameters
        ----------
        gamma : float
            1 / m_S.

        Returns
        -------
        ndarray
            Ones, one per row of X.
        """
        return np.ones(self.n)

    def second_derivative_bound(self, gamma_low: float, gamma_high: float, w: np.ndarray) -> np.ndarray:
        """Entrywise bound B, ``|d^2 S / d gamma^2| <= B`` on [gamma_low, gamma_high], from Bernstein form.

        With t = (gamma - gamma_low) / (gamma_high - gamma_low) each factor is ``(1 - t) L_j + t H_j``, so the
        product's Bernstein coefficients c_0 ... c_N follow factor by factor, and the second derivative is
        ``N (N - 1) / width^2`` times a convex combination of the second differences of the c_i: at most
        their largest entry. A bound on the recursion's rounding is added.

        Parameters
        ----------
        gamma_low, gamma_high : float
            The cell.
        w : ndarray
            Unused (see :meth:`balance_weights`).

        Returns
        -------
        ndarray, shape (n, n + 3)
            The bound.
        """
        count = len(self._constant)
        if count < 2 or gamma_high <= gamma_low:
            return np.zeros((self.n, self.n + 3))
        size = self.n + 3
        coefficients = np.eye(size)[None]  # c_0 ... c_d of the product so far, stacked
        magnitude = np.eye(size)  # >= |c_i| for every i, entrywise: the product of max(|L|, |H|)
        for constant, slope in zip(self._constant, self._slope, strict=True):
            low, high = constant + gamma_low * slope, constant + gamma_high * slope
            degree = coefficients.shape[0]  # the new degree
            # c'_i = ((d - i) L c_i + i H c_{i-1}) / d for i = 0 ... d, with c_{-1} = c_d = 0.
            grown = np.zeros((degree + 1, size, size))
            weights = np.arange(degree + 1, dtype=float) / degree
            grown[:-1] += (1.0 - weights[:-1])[:, None, None] * (low @ coefficients)
            grown[1:] += weights[1:, None, None] * (high @ coefficients)
            coefficients = grown
            magnitude = np.maximum(np.abs(low), np.abs(high)) @ magnitude
        stacked = np.stack([tick_block(c, self.n) for c in coefficients])
        second = np.max(np.abs(stacked[2:] - 2.0 * stacked[1:-1] + stacked[:-2]), axis=0)
        # Each factor's products round by at most (size + 2) eps of |factor| |c|, and the errors carry
        # through the later factors' magnitudes: every c_i is off by at most N (size + 2) eps times the
        # magnitude's entry, and a second difference by four times that.
        rounding = 4.0 * count * (size + 2) * np.finfo(float).eps * magnitude[: self.n]
        return count * (count - 1) * (second + rounding) / (gamma_high - gamma_low) ** 2


def mass_sensitivity(scenario: Scenario, law: ControlLaw,
                     mode: int) -> MassSensitivity | SampledMassSensitivity:
    """The slave's tick map's dependence on its mass, for the scenario's drive.

    Parameters
    ----------
    scenario : Scenario
        The scenario.
    law : ControlLaw
        The control law.
    mode : int
        One of its modes.

    Returns
    -------
    MassSensitivity or SampledMassSensitivity
        The ideal drive's exponential, or the sampled drive's product.
    """
    if scenario.drive.kind == "sampled":
        return SampledMassSensitivity(scenario, law, mode)
    return MassSensitivity(law, mode, scenario.tick_s)
