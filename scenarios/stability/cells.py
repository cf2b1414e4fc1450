"""The rigorous argument between grid masses: a periodic Lyapunov metric and a bound on the remainder.

Over a mass interval (the slave's mass; the master's mass is the scenario's) the spectral radius is
computed on a log-spaced grid, and every cell between grid masses is covered by an inequality, not by
sampling. With gamma = 1/m_S (the slave's tick maps are exponentials of matrices affine in gamma,
:mod:`scenarios.stability.sensitivity`):

1. At a grid mass gamma_j: the period map M_j, and its exact derivative M'_j (the Frechet derivative of the
   matrix exponential of the slave's augmented system; that generator is checked against the exact map
   the cores use at every grid mass, and the tiny difference is added to the bound).
2. A periodic Lyapunov metric: P_0 = (M_j/r)^T P_0 (M_j/r) + sum_k Pre_k^T Pre_k with r^2 = (1 + rho^2)/2,
   so that the period map contracts by at least r in it whatever its transient growth, then backwards
   P_k = I + T_k^T P_{k+1} T_k. In the norms ||x||_k = ||L_k^T x|| (P_k = L_k L_k^T) the ticks after
   the first contract, so bounds composed tick by tick do not grow with the number of ticks.
3. The remainder R = M(gamma) - M_j - (gamma - gamma_j) M'_j, bounded in the metric two ways, the smaller
   taken: by expanding the product (second-order cross terms exactly; each tick's own Taylor remainder
   through the exact products before and after it; third and higher orders by products of norms), and
   tick by tick along the partial products. Both use an entrywise bound on the second derivative of the
   slave's tick map over the cell: analytic for the phase-1 brake, whose entries are completely monotone
   functions of gamma; ``||Y_1||^2 exp(mu(Y))`` otherwise, mu the logarithmic norm, convex in gamma so
   largest at an end of the cell.
4. ||M_j + delta M'_j|| is convex in delta, so on the cell it is at most its value at an end. When that
   plus the bound on ||R|| is below one, ||M(gamma)|| < 1 in the metric for every gamma of the cell: rho < 1
   there, and V(x) = x^T P_0 x decreases over every period (a quadratic Lyapunov function on the cell).

What is rigorous: the inequalities of steps 3 and 4. What is numerical: every matrix is computed in
floating point (exponentials, eigenvalues, a Lyapunov solve), with no interval arithmetic guarding the
last digits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from common.config import Scenario
from common.controller import control_law
from scenarios.stability.loop import LinearLoop, master_tick_map, with_changes
from scenarios.stability.sensitivity import MassSensitivity, SampledMassSensitivity, mass_sensitivity

#: Relative agreement required between the generator used for derivatives and the cores' exact maps.
MODEL_TOLERANCE = 1e-9
#: The same for a sampled drive, whose tick is a product of tens of sample maps with entries from the
#: brake's K0 / h_d to the hold's h_d^2 / m: its rounding is larger. The difference is added to the bound
#: either way; the check is for a model that is wrong, not rounded.
SAMPLED_MODEL_TOLERANCE = 1e-6


class GridPoint:
    """One grid mass: the period map, its derivative in gamma, a periodic Lyapunov metric, and the cell test.

    Notation: T_k the tick maps, T'_k = U_k S'_k V_k their derivatives, Pre_k = T_{k-1} ... T_0 and
    Suf_k = T_{P-1} ... T_{k+1}. Norms are taken in the periodic metric ||x||_k = ||L_k^T x|| (see
    :meth:`_prepare`), after a diagonal scaling of the state.
    """

    def __init__(self, loop: LinearLoop,
                 models: dict[int, MassSensitivity] | dict[int, SampledMassSensitivity]) -> None:
        self.loop = loop
        self.gamma = 1.0 / loop.slave_mass_kg
        self.models = models
        derivatives = {}
        mismatch = 0.0
        model_blocks = {}
        for mode, model in models.items():
            block, derivative = model.block_and_derivative(self.gamma)
            core = loop.slave_blocks[mode]
            scale = max(float(np.max(np.abs(core))), 1e-300)
            mismatch = max(mismatch, float(np.max(np.abs(block - core))) / scale)
            derivatives[mode] = derivative
            model_blocks[mode] = block
        sampled = any(isinstance(model, SampledMassSensitivity) for model in models.values())
        if mismatch > (SAMPLED_MODEL_TOLERANCE if sampled else MODEL_TOLERANCE):
            raise RuntimeError(
                f"the slave model used for derivatives differs from the core's map by {mismatch:.3g} "
                f"(relative) at m = {loop.slave_mass_kg:g} kg: the generator and the exact map disagree"
            )
        self.model_mismatch = mismatch
        # The period map the model gives at this mass: the cell argument is about the model's exact maps,
        # and the cores compute those to rounding; the difference at the grid mass is added to the bound.
        model_diff = [t.output @ (model_blocks[t.mode] - loop.slave_blocks[t.mode]) @ t.gather
                      for t in loop.ticks]
        self.rho = loop.spectral_radius
        self.weights = {mode: model.balance_weights(self.gamma) for mode, model in models.items()}
        t_maps = [loop.tick_map(k) for k in range(len(loop.ticks))]
        t_primes = [t.output @ derivatives[t.mode] @ t.gather for t in loop.ticks]
        # The period map is a poor guide to a scaling (the memory's row is ~0 once the brake has stopped
        # the slave), so balance the sum of the tick maps, whose rows all carry their state's scale.
        total = sum(np.abs(t) for t in t_maps) + sum(np.abs(t) for t in t_primes)
        _, (scale, _) = scipy.linalg.matrix_balance(total, permute=False, separate=True)
        d = np.asarray(scale, dtype=float)
        # Balancing a shift register grades its scales geometrically, which would make a delayed copy
        # look far smaller than what it copies: a delay line takes the scale of its source instead.
        display = loop.display_source
        for name, i in loop.index.items():
            source = {"x": "x_M", "v": "v_M", "d": display}.get(name[0]) if "[k-" in name else None
            if source is not None:
                d[i] = d[loop.index[source]]
        inv = 1.0 / d
        self.scale = d
        self.t_scaled = [inv[:, None] * t * d[None, :] for t in t_maps]
        self.model_diff_scaled = [inv[:, None] * t * d[None, :] for t in model_diff]
        self.t_prime_scaled = [inv[:, None] * t * d[None, :] for t in t_primes]
        self.outputs_scaled = [inv[:, None] * t.output for t in loop.ticks]
        self.gathers_scaled = [t.gather * d[None, :] for t in loop.ticks]
        self.modes = [t.mode for t in loop.ticks]
        self.ready = self.rho < 1.0 and self._prepare()

    def _prepare(self) -> bool:
        """The periodic metric, and everything the cell test needs that does not depend on the cell."""
        count = len(self.t_scaled)
        n = self.t_scaled[0].shape[0]
        eye = np.eye(n)
        m = eye
        weight = np.zeros((n, n))
        for t in self.t_scaled:
            weight += m.T @ m
            m = t @ m
        # P_0 = (M/r)^T P_0 (M/r) + sum_k Pre_k^T Pre_k with r^2 = (1 + rho^2)/2, then backwards
        # P_k = I + T_k^T P_{k+1} T_k from P_P = P_0. Ticks 1 ... P-1 contract in these norms by
        # construction; the period map contracts by ||M||_{P_0} < r whatever its transient growth, so the
        # cell test has a margin of at least 1 - r to spend (with r = 1 the margin would shrink with the
        # non-normality of M, as it does with long delay lines).
        rate = math.sqrt(0.5 * (1.0 + self.rho * self.rho))
        p_next = scipy.linalg.solve_discrete_lyapunov(m.T / rate, weight)
        ps = [0.5 * (p_next + p_next.T)]
        for t in reversed(self.t_scaled[1:]):
            pk = eye + t.T @ ps[0] @ t
            ps.insert(0, 0.5 * (pk + pk.T))
        ps = [ps[-1], *ps[:-1]]
        try:
            factors = [np.linalg.cholesky(pk) for pk in ps]
        except np.linalg.LinAlgError:
            return False

        inverses = [scipy.linalg.solve_triangular(f, eye, lower=True) for f in factors]

        def hat(a: np.ndarray, k_from: int, k_to: int) -> np.ndarray:
            # L_to^T a L_from^-T
            return factors[k_to % count].T @ a @ inverses[k_from % count].T

        t_hat = [hat(t, k, k + 1) for k, t in enumerate(self.t_scaled)]
        tp_hat = [hat(t, k, k + 1) for k, t in enumerate(self.t_prime_scaled)]
        u_hat = [factors[(k + 1) % count].T @ u for k, u in enumerate(self.outputs_scaled)]
        v_hat = [v @ inverses[k].T for k, v in enumerate(self.gathers_scaled)]
        prefixes = [np.eye(n)]
        prefix_primes = [np.zeros((n, n))]
        for t, tp in zip(t_hat, tp_hat, strict=True):
            prefix_primes.append(tp @ prefixes[-1] + t @ prefix_primes[-1])
            prefixes.append(t @ prefixes[-1])
        suffixes = [np.eye(n)]
        for t in reversed(t_hat[1:]):
            suffixes.insert(0, suffixes[0] @ t)
        self.m_hat = prefixes[-1]
        self.m_prime_hat = prefix_primes[-1]
        self.factor0 = factors[0]
        # The same period map and derivative in the scaled (not metric) coordinates.
        self.m_scaled_period = m
        m_prime = np.zeros((n, n))
        product = eye
        for t, tp in zip(self.t_scaled, self.t_prime_scaled, strict=True):
            m_prime = t @ m_prime + tp @ product
            product = t @ product
        self.m_prime_scaled_period = m_prime
        # Exact second-order cross terms: sum over l > k of Suf_l T'_l (T_{l-1} .. T_{k+1}) T'_k Pre_k.
        self.cross = sum(suffixes[k] @ tp_hat[k] @ prefix_primes[k] for k in range(count))
        self.cross_norm = float(np.linalg.norm(self.cross, 2))
        self.left = [np.abs(suffixes[k] @ u_hat[k]) for k in range(count)]
        self.right = [np.abs(v_hat[k] @ prefixes[k]) for k in range(count)]
        self.u_abs = [np.abs(u) for u in u_hat]
        self.v_abs = [np.abs(v) for v in v_hat]
        # For the tick-by-tick recursion: ||T'_k Pre'_k||, and |V_k Pre_k|, |V_k Pre'_k|; the slave's
        # output map |U_k| has as many columns as the slave loop has states, so the norm of |U_k| B X is an
        # eigenvalue of that size.
        self.u_gram = [u.T @ u for u in self.u_abs]
        self.right_prime = [np.abs(v_hat[k] @ prefix_primes[k]) for k in range(count)]
        self.cross_tick = np.array([float(np.linalg.norm(tp_hat[k] @ prefix_primes[k], 2))
                                    for k in range(count)])
        self.t_norms = np.linalg.norm(np.array(t_hat), 2, axis=(1, 2))
        self.tp_norms = np.linalg.norm(np.array(tp_hat), 2, axis=(1, 2))
        self.contraction = float(np.linalg.norm(self.m_hat, 2))
        # ||M_model - M_core|| in metric 0: telescoping over the ticks, each difference exact.
        gap = np.zeros((n, n))
        for k, diff in enumerate(self.model_diff_scaled):
            gap = gap + suffixes[k] @ hat(diff, k, k + 1) @ prefixes[k]
        self.model_gap = float(np.linalg.norm(gap, 2))
        return True

    def metric_change(self, left: np.ndarray, right: np.ndarray) -> float:
        """||left L_0^-T|| ||L_0^T right||: converts a bound in metric 0 to the norm ||left . right||."""
        l0 = self.factor0
        a = scipy.linalg.solve_triangular(l0, left.T, lower=True).T  # left L0^-T
        return float(np.linalg.norm(a, 2)) * float(np.linalg.norm(l0.T @ right, 2))

    def remainder_bound(self, gamma_low: float, gamma_high: float) -> float:
        """Bound on ||M(gamma) - M_j - (gamma - gamma_j) M'_j|| in the metric, for gamma in the cell.

        Expanding M(gamma) = prod_k (T_k + delta T'_k + R_k), with R_k the per-tick Taylor remainder:

        - the terms with one R_k and no other perturbation: sum_k Suf_k R_k Pre_k, bounded with the exact
          suffix and prefix products and the entrywise bound |R_k| <= U_k (delta^2 / 2) B V_k;
        - the terms with two derivative factors: delta^2 times an exact matrix;
        - all other terms, of third order or higher: by the products of their factors' norms;

        or along the partial products (:meth:`_recursive_bound`); both are bounds, the smaller is returned.
        """
        delta = max(self.gamma - gamma_low, gamma_high - self.gamma)
        half = 0.5 * delta * delta
        bounds = {mode: model.second_derivative_bound(gamma_low, gamma_high, self.weights[mode])
                  for mode, model in self.models.items()}
        single = sum(self.left[k] @ bounds[mode] @ self.right[k] for k, mode in enumerate(self.modes))
        first = half * float(np.linalg.norm(single, 2)) + delta * delta * self.cross_norm
        # Higher-order terms: coefficients of prod_k (a_k + t_k x), minus the orders 0 and 1 and the
        # pure derivative pairs, which are accounted for exactly above (by M_j, M'_j and the cross term).
        a = self.t_norms
        # Only needed for third-order terms: sqrt(||X||_1 ||X||_inf) >= ||X||_2 is enough and cheaper.
        r = np.array([half * _norm_bound(self.u_abs[k] @ bounds[mode] @ self.v_abs[k])
                      for k, mode in enumerate(self.modes)])
        b = delta * self.tp_norms
        t = b + r
        total = _elementary_sums(a, t)
        # A period of one tick (a law without phases) has no products of two perturbations.
        pairs = _elementary_sums(a, b)[2] if len(a) > 1 else 0.0
        rest = max(float(np.sum(total[2:])) - pairs, 0.0)
        return min(first + rest, self._recursive_bound(delta, bounds, r))

    def _recursive_bound(self, delta: float, bounds: dict[int, np.ndarray], r: np.ndarray) -> float:
        """The same remainder bounded tick by tick, which suits long products (delay lines) better.

        With Pi_k(gamma) = Pi_k + delta Pi'_k + E_k the partial products, E_{k+1} = delta^2 T'_k Pi'_k
        + R_k (Pi_k + delta Pi'_k + E_k) + (T_k + delta T'_k) E_k; each term is bounded with the exact
        partial products where it has them, and the bound only ever multiplies by ||T_k + delta T'_k||.
        """
        half = 0.5 * delta * delta
        err = 0.0
        for k, mode in enumerate(self.modes):
            b = bounds[mode]
            through = half * _low_rank_norm(self.u_gram[k], b @ self.right[k])
            through_prime = half * _low_rank_norm(self.u_gram[k], b @ self.right_prime[k])
            err = (delta * delta * self.cross_tick[k] + through + delta * through_prime + r[k] * err
                   + (self.t_norms[k] + delta * self.tp_norms[k]) * err)
        return err

    def cell_margin(self, gamma_low: float, gamma_high: float) -> float:
        """Upper bound on ||M(gamma)|| - 1 over the cell (metric 0); negative certifies rho < 1 there.

        ||M_j + delta M'_j|| is convex in delta, so over the cell it is at most its value at an end.

        Parameters
        ----------
        gamma_low, gamma_high : float
            The cell, containing this point's gamma.

        Returns
        -------
        float
            The bound minus one; ``inf`` when the point has no metric (rho >= 1).
        """
        if not self.ready:
            return math.inf
        ends = np.array([self.m_hat + delta * self.m_prime_hat
                         for delta in (gamma_low - self.gamma, gamma_high - self.gamma)])
        first = float(np.max(np.linalg.norm(ends, 2, axis=(1, 2))))
        return first + self.remainder_bound(gamma_low, gamma_high) + 2.0 * self.model_gap - 1.0


def _low_rank_norm(gram: np.ndarray, right: np.ndarray) -> float:
    """||A C||_2 for A with A^T A = gram (n x n, n the slave loop's size): sqrt(lambda_max(gram C C^T)).

    The eigenvalues of a product of two positive semi-definite matrices are real and >= 0; for the
    robot's own two states they have a closed form.
    """
    product = gram @ (right @ right.T)
    if product.shape == (2, 2):
        tr, det = product[0, 0] + product[1, 1], product[0, 0] * product[1, 1] - product[0, 1] * product[1, 0]
        return math.sqrt(max(0.5 * (tr + math.sqrt(max(tr * tr - 4.0 * det, 0.0))), 0.0))
    return math.sqrt(max(float(np.max(np.linalg.eigvals(product).real)), 0.0))


def _norm_bound(x: np.ndarray) -> float:
    """sqrt(||x||_1 ||x||_inf), an upper bound on the spectral norm."""
    a = np.abs(x)
    return math.sqrt(float(a.sum(axis=0).max()) * float(a.sum(axis=1).max()))


def _elementary_sums(a: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Coefficients c_j of prod_k (a_k + t_k x): c_j sums, over j-subsets, the t's in it times the a's out."""
    coeffs = np.zeros(len(a) + 1)
    coeffs[0] = 1.0
    for ak, tk in zip(a, t, strict=True):
        coeffs[1:] = coeffs[1:] * ak + coeffs[:-1] * tk
        coeffs[0] *= ak
    return coeffs


@dataclass
class Cover:
    """Bookkeeping of the adaptive cover: points by gamma, the certified cells."""

    points: dict[float, GridPoint] = field(default_factory=dict)
    #: (gamma_low, gamma_high, gamma of the grid mass that proves it, its margin)
    cells: list[tuple[float, float, float, float]] = field(default_factory=list)
    uncovered: list[tuple[float, float]] = field(default_factory=list)
    timed_out: bool = False


class Evaluator:
    """Builds grid points for one variant, sharing the master's map and the slave models."""

    def __init__(self, scenario: Scenario, feedback: str, delays: tuple[int, int]) -> None:
        self.scenario = with_changes(scenario, feedback=feedback)
        self.feedback = feedback
        self.delays = delays
        self.master_map = master_tick_map(self.scenario)
        law = control_law(self.scenario)
        self.models = {mode: mass_sensitivity(self.scenario, law, mode) for mode in law.modes}

    def loop(self, mass_kg: float) -> LinearLoop:
        """The linear loop at one slave mass."""
        return LinearLoop(
            self.scenario, slave_mass_kg=mass_kg, master_to_slave_ticks=self.delays[0],
            slave_to_master_ticks=self.delays[1], master_map=self.master_map,
        )

    def point(self, gamma: float) -> GridPoint:
        """The grid point at gamma = 1 / m_S."""
        return GridPoint(self.loop(1.0 / gamma), self.models)

    def rho(self, mass_kg: float) -> float:
        """The period map's spectral radius at one slave mass."""
        return self.loop(mass_kg).spectral_radius
