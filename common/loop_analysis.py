"""Linear stability analysis of the loop exactly as the station cores simulate it (issue 5, item 3-5).

The paper's certificate (:mod:`common.paper_certificate`) analyses an idealised tracking-error model. This
module analyses the sampled-data loop that the offline runtime (:mod:`scenarios.offline`) actually runs:
operator and master (:class:`master_station.core.MasterCore`), slave, switching controller, memory and,
for ``feedback = "continuous"``, the one-tick-late tick mean (:class:`slave_station.core.SlaveCore`),
with constant link delays of whole ticks. Every tick map is assembled from the cores' own precomputed
flow maps (``flow.maps[mode][0]``), so the analysis covers the code that runs. It is linearised: the
operator's force is taken unsaturated (``MASTER_LINEAR``), the slave's actuator unsaturated and out of
contact with any wall, and the exogenous inputs (x_ref, F_E) are zero.

The tick protocol (scenarios/offline.py), at each boundary t_k, with link delays of d_ms ticks
(master to slave) and d_sm ticks (slave to master):

- the slave displays D_k: the tick mean ``K0 (x_S(t_k) - x_S(t_{k-1})) / h`` when ``feedback`` is
  ``"continuous"`` and tick k - 1 was in phase 1, else the memory F_bar_k;
- the master applies D_{k - d_sm} over tick k (zero before the first arrival);
- the slave tracks the master sample of boundary k - d_ms, as x_M + v_M (t - t_k) with v_M held (the
  master's rest state before the first arrival);
- both advance one tick; after the last phase-1 tick of a period the memory takes ``K0 v_S``.

The state at a tick boundary is (x_M, v_M, z, x_S, v_S, F_bar), then, for "continuous", the tick-mean
register r, then the slave-to-master delay line (D_{k-1} ... D_{k-d_sm}) and the master-to-slave delay
line ((x_M, v_M)_{k-1} ... (x_M, v_M)_{k-d_ms}). The period map is the product of the P = T/h tick maps
from tick 0, the first phase-1 tick; the loop is P-periodic, so its spectral radius decides linear
stability.

Over a mass interval (the slave's mass; the master's mass is the scenario's) the spectral radius is
computed on a log-spaced grid, and every cell between grid masses is covered by an inequality, not by
sampling. With gamma = 1/m_S (the slave's tick maps are exponentials of matrices affine in gamma):

1. At a grid mass gamma_j: the period map M_j from the cores' maps, and its exact derivative M'_j (the
   Frechet derivative of the matrix exponential of the slave's augmented system; that model is checked
   against the core's map at every grid mass, and the tiny difference is added to the bound).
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

A cell whose test fails is split at a new grid mass. The common quadratic Lyapunov function (one P for the
whole interval) is searched by an SDP (cvxpy, Clarabel) on the grid masses and then proven on the cells in
the same way. What is rigorous: the inequalities of steps 3 and 4. What is numerical: every matrix is
computed in floating point (exponentials, eigenvalues, a Lyapunov solve), with no interval arithmetic
guarding the last digits.
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import math
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import msgspec
import numpy as np
import scipy.linalg

from common.config import Scenario
from common.controller import ESTIMATION, TRACKING, SwitchingSchedule, control_law
from common.models import MASTER_LINEAR
from master_station.core import MasterCore
from slave_station.core import SlaveCore

__all__ = [
    "DelayMargin",
    "GainSuggestion",
    "IntervalAnalysis",
    "LinearLoop",
    "LyapunovCertificate",
    "analyse_interval",
    "common_lyapunov",
    "delay_margin",
    "delay_margins",
    "delay_ticks",
    "single_threaded_blas",
    "spectral_radius",
    "suggest_gains",
    "with_changes",
]

#: Slave flow inputs (common.controller.SLAVE_INPUTS) used by the homogeneous loop: the master's
#: position (AFFINE: c_0 = x_M, c_1 = h v_M) and velocity (CONSTANT: c_0 = v_M); F_E and the constant
#: channel are exogenous and zero.
_SLAVE_N, _SLAVE_P = 2, 4
_SLAVE_COLUMNS = (0, 1, _SLAVE_N + 0, _SLAVE_N + 1, _SLAVE_N + _SLAVE_P + 0)
#: Master flow: state (x_M, v_M, z); the feedback force is channel 1, CONSTANT (c_0 only).
_MASTER_N, _MASTER_P = 3, 3
_MASTER_FEEDBACK_COLUMN = _MASTER_N + 1

#: Relative agreement required between the slave model (used for derivatives) and the core's maps.
MODEL_TOLERANCE = 1e-9

#: Default number of log-spaced grid masses, and the most the adaptive refinement may add up to.
DEFAULT_GRID = 64
DEFAULT_MAX_POINTS = 3000
#: Wall-time budget of one interval analysis; long delay lines make every mass expensive.
DEFAULT_TIME_BUDGET_S = 60.0


# ---------------------------------------------------------------------------------------------------------
# BLAS threads
# ---------------------------------------------------------------------------------------------------------


def _openblas_handles() -> list[tuple[ctypes.CDLL, str]]:
    """The loaded OpenBLAS libraries and their thread-count function suffix (Linux only)."""
    handles = []
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and ".so" in line}
    except OSError:
        return handles
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for suffix in ("64_", "_64_", "", "_"):
            if hasattr(lib, f"scipy_openblas_set_num_threads{suffix}") and hasattr(
                lib, f"scipy_openblas_get_num_threads{suffix}"
            ):
                handles.append((lib, suffix))
                break
            if suffix == "" and hasattr(lib, "openblas_set_num_threads"):
                handles.append((lib, "plain"))
                break
    return handles


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Run the block with OpenBLAS limited to one thread, restoring the previous counts afterwards.

    The analysis multiplies thousands of matrices of size 7 to 36. On the 2-core target machines
    OpenBLAS's thread hand-off costs ten times the arithmetic at that size (an 18 x 18 ``expm``: 60 us on
    one thread, 180 us on two), and under ``pytest -n 2`` the workers oversubscribe the cores. This is
    what ``threadpoolctl`` does, without the dependency; where the library cannot be found it does nothing.

    Yields
    ------
    None
        Nothing; the limit holds inside the ``with`` block.
    """
    saved = []
    for lib, suffix in _openblas_handles():
        if suffix == "plain":
            get, put = lib.openblas_get_num_threads, lib.openblas_set_num_threads
        else:
            get = getattr(lib, f"scipy_openblas_get_num_threads{suffix}")
            put = getattr(lib, f"scipy_openblas_set_num_threads{suffix}")
        get.restype = ctypes.c_int
        put.argtypes = [ctypes.c_int]
        saved.append((put, int(get())))
        put(1)
    try:
        yield
    finally:
        for put, count in saved:
            put(count)


# ---------------------------------------------------------------------------------------------------------
# Scenario helpers
# ---------------------------------------------------------------------------------------------------------


def with_changes(
    scenario: Scenario,
    *,
    slave_mass_kg: float | None = None,
    master_mass_kg: float | None = None,
    **controller: float | str,
) -> Scenario:
    """A copy of the scenario with other masses or controller settings (the gain search uses it).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    slave_mass_kg, master_mass_kg : float, optional
        New masses; the slave's need not lie in ``mass_range_kg`` (the analysis sweeps it).
    **controller : float or str
        ``[controller]`` fields to replace, e.g. ``K2=5.0`` or ``feedback="continuous"``.

    Returns
    -------
    Scenario
        The modified copy (not re-validated).
    """
    plant = scenario.plant
    if slave_mass_kg is not None:
        plant = msgspec.structs.replace(plant, slave_mass_kg=float(slave_mass_kg))
    if master_mass_kg is not None:
        plant = msgspec.structs.replace(plant, master_mass_kg=float(master_mass_kg))
    ctrl = msgspec.structs.replace(scenario.controller, **controller) if controller else scenario.controller
    return msgspec.structs.replace(scenario, plant=plant, controller=ctrl)


def delay_ticks(delay_ms: float, rate_hz: float) -> int:
    """The whole ticks a message waits on a link of fixed delay ``delay_ms``.

    A message sent at boundary t_k is due at t_k + delay and used from the first tick boundary at or after
    that (the runtimes deliver at tick boundaries, with times in integer nanoseconds).

    Parameters
    ----------
    delay_ms : float
        The one-way delay.
    rate_hz : float
        The tick rate.

    Returns
    -------
    int
        d, such that the sample of boundary k is used at boundary k + d.
    """
    delay_ns = round(delay_ms * 1e6)
    if delay_ns <= 0:
        return 0
    d = max(1, math.floor(delay_ns * rate_hz / 1e9))
    while round(d * 1e9 / rate_hz) < delay_ns:
        d += 1
    while d > 1 and round((d - 1) * 1e9 / rate_hz) >= delay_ns:
        d -= 1
    return d


def spectral_radius(matrix: np.ndarray) -> float:
    """The largest eigenvalue modulus.

    Parameters
    ----------
    matrix : ndarray, shape (n, n)
        A square matrix.

    Returns
    -------
    float
        ``max |eig(matrix)|``.
    """
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


# ---------------------------------------------------------------------------------------------------------
# The linear loop
# ---------------------------------------------------------------------------------------------------------


def _master_map(scenario: Scenario) -> np.ndarray:
    """The master's exact one-tick map in coefficient form, operator unsaturated."""
    return MasterCore(scenario, levels=0).flow.maps[MASTER_LINEAR][0]


def _slave_blocks(scenario: Scenario) -> dict[int, np.ndarray]:
    """The slave's used (2, 5) tick-map blocks per phase, from the core's flow (linear, no contact)."""
    slave = SlaveCore(scenario, levels=0)
    return {
        phase: slave.flow.maps[slave.mode(phase)][0][:, _SLAVE_COLUMNS] for phase in (ESTIMATION, TRACKING)
    }


@dataclass(frozen=True)
class _Tick:
    """One tick map in the form T = C + U S V, S the slave's (2, 5) block for the tick's phase."""

    phase: int
    constant: np.ndarray  # C, (n, n)
    output: np.ndarray  # U, (n, 2): where the slave's new (x_S, v_S) go
    gather: np.ndarray  # V, (5, n): the slave's (x_S, v_S, x_M, v_M, h v_M) from the state


class LinearLoop:
    """The linearised loop of the two cores over one period, with constant link delays.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario: tick, period, gains, masses, operator and feedback variant are read from
        it; its link delays give the default delays (whole ticks, see :func:`delay_ticks`).
    feedback : str, optional
        ``"held"`` or ``"continuous"``; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    master_to_slave_ticks, slave_to_master_ticks : int, optional
        Constant one-way delays in ticks; default from ``link.*.delay_ms``.
    master_map : ndarray, optional
        The master's tick map, when the caller already has it (it does not depend on the slave's mass).
    slave_blocks : dict, optional
        The slave's blocks per phase, when the caller already has them for this mass (delay scans).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        feedback: str | None = None,
        slave_mass_kg: float | None = None,
        master_to_slave_ticks: int | None = None,
        slave_to_master_ticks: int | None = None,
        master_map: np.ndarray | None = None,
        slave_blocks: dict[int, np.ndarray] | None = None,
    ) -> None:
        rate = scenario.timing.rate_hz
        self.feedback = feedback or scenario.controller.feedback
        if self.feedback not in ("held", "continuous"):
            raise ValueError(f"feedback must be 'held' or 'continuous', got {self.feedback!r}")
        mass = scenario.plant.slave_mass_kg if slave_mass_kg is None else slave_mass_kg
        self.slave_mass_kg = float(mass)
        self.master_to_slave_ticks = int(
            delay_ticks(scenario.link.master_to_slave.delay_ms, rate)
            if master_to_slave_ticks is None else master_to_slave_ticks
        )
        self.slave_to_master_ticks = int(
            delay_ticks(scenario.link.slave_to_master.delay_ms, rate)
            if slave_to_master_ticks is None else slave_to_master_ticks
        )
        if self.master_to_slave_ticks < 0 or self.slave_to_master_ticks < 0:
            raise ValueError("delays must be non-negative numbers of ticks")
        self.scenario = with_changes(scenario, slave_mass_kg=self.slave_mass_kg, feedback=self.feedback)
        self.tick_s = scenario.tick_s
        self.K0 = scenario.controller.K0
        self.schedule = SwitchingSchedule(scenario.period_ticks, scenario.estimation_ticks)
        self.master_map = _master_map(self.scenario) if master_map is None else master_map
        self.slave_blocks = _slave_blocks(self.scenario) if slave_blocks is None else slave_blocks
        self.names = self._layout()
        self.index = {name: i for i, name in enumerate(self.names)}
        self.ticks = [self._tick(k) for k in range(self.schedule.period_ticks)]

    # -- layout ---------------------------------------------------------------------------------------

    def _layout(self) -> tuple[str, ...]:
        names = ["x_M", "v_M", "z", "x_S", "v_S", "F_bar"]
        if self.feedback == "continuous":
            names.append("tick_mean")
        names += [f"display[k-{j + 1}]" for j in range(self.slave_to_master_ticks)]
        for j in range(self.master_to_slave_ticks):
            names += [f"x_M[k-{j + 1}]", f"v_M[k-{j + 1}]"]
        return tuple(names)

    @property
    def size(self) -> int:
        """Dimension of the augmented state."""
        return len(self.names)

    def _unit(self, name: str) -> np.ndarray:
        row = np.zeros(self.size)
        row[self.index[name]] = 1.0
        return row

    def display_row(self, tick: int) -> np.ndarray:
        """The row that gives D_k, the force the slave displays at boundary ``tick``.

        Parameters
        ----------
        tick : int
            The boundary index k.

        Returns
        -------
        ndarray, shape (n,)
            D_k = row @ state_k.
        """
        previous = self.schedule.phase((tick - 1) % self.schedule.period_ticks)
        if self.feedback == "continuous" and previous == ESTIMATION:
            return self._unit("tick_mean")
        return self._unit("F_bar")

    def applied_row(self, tick: int) -> np.ndarray:
        """The row that gives the force the master applies over tick ``tick``: D_{k - d_sm}.

        Parameters
        ----------
        tick : int
            The boundary index k.

        Returns
        -------
        ndarray, shape (n,)
            The applied force = row @ state_k.
        """
        if self.slave_to_master_ticks == 0:
            return self.display_row(tick)
        return self._unit(f"display[k-{self.slave_to_master_ticks}]")

    def _sample_rows(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.master_to_slave_ticks
        if d == 0:
            return self._unit("x_M"), self._unit("v_M")
        return self._unit(f"x_M[k-{d}]"), self._unit(f"v_M[k-{d}]")

    def _tick(self, tick: int) -> _Tick:
        n, h, k0 = self.size, self.tick_s, self.K0
        phase = self.schedule.phase(tick)
        c = np.zeros((n, n))
        u = np.zeros((n, 2))
        v = np.zeros((5, n))
        ix = self.index
        # Master: (x_M, v_M, z)' = Phi_M (x_M, v_M, z) + g_fb * applied force (held over the tick).
        c[0:3, 0:3] = self.master_map[:, :_MASTER_N]
        c[0:3] += np.outer(self.master_map[:, _MASTER_FEEDBACK_COLUMN], self.applied_row(tick))
        # Slave: (x_S, v_S)' = S (x_S, v_S, x_M, v_M, h v_M) with the delayed master sample.
        x_m, v_m = self._sample_rows()
        v[0, ix["x_S"]] = 1.0
        v[1, ix["v_S"]] = 1.0
        v[2] = x_m
        v[3] = v_m
        v[4] = h * v_m
        u[ix["x_S"], 0] = 1.0
        u[ix["v_S"], 1] = 1.0
        # Memory: takes K0 v_S at the end of the last phase-1 tick, else holds.
        if self.schedule.ends_estimation(tick):
            u[ix["F_bar"], 1] = k0
        else:
            c[ix["F_bar"], ix["F_bar"]] = 1.0
        # Tick mean of this tick (used at the next boundary only if this tick is in phase 1).
        if self.feedback == "continuous" and phase == ESTIMATION:
            u[ix["tick_mean"], 0] = k0 / h
            c[ix["tick_mean"], ix["x_S"]] = -k0 / h
        # Delay lines shift by one tick.
        d_sm, d_ms = self.slave_to_master_ticks, self.master_to_slave_ticks
        for j in range(d_sm):
            c[ix[f"display[k-{j + 1}]"]] = self.display_row(tick) if j == 0 else self._unit(f"display[k-{j}]")
        for j in range(d_ms):
            src_x, src_v = ("x_M", "v_M") if j == 0 else (f"x_M[k-{j}]", f"v_M[k-{j}]")
            c[ix[f"x_M[k-{j + 1}]"], ix[src_x]] = 1.0
            c[ix[f"v_M[k-{j + 1}]"], ix[src_v]] = 1.0
        return _Tick(phase, c, u, v)

    # -- maps ------------------------------------------------------------------------------------------

    def tick_map(self, tick: int) -> np.ndarray:
        """The exact linear map from the state at boundary ``tick`` to the state at ``tick + 1``.

        Parameters
        ----------
        tick : int
            The boundary index k (taken modulo the period).

        Returns
        -------
        ndarray, shape (n, n)
            T_k.
        """
        t = self.ticks[tick % self.schedule.period_ticks]
        return t.constant + t.output @ self.slave_blocks[t.phase] @ t.gather

    @cached_property
    def period_map(self) -> np.ndarray:
        """The map over one period from boundary 0 (the first phase-1 tick): T_{P-1} ... T_0."""
        m = np.eye(self.size)
        for k in range(self.schedule.period_ticks):
            m = self.tick_map(k) @ m
        return m

    @cached_property
    def spectral_radius(self) -> float:
        """Spectral radius of the period map: below one means linearly (exponentially) stable."""
        return spectral_radius(self.period_map)

    def initial_state(
        self,
        master: Sequence[float] = (0.0, 0.0, 0.0),
        slave: Sequence[float] = (0.0, 0.0),
        held_estimate_N: float = 0.0,
    ) -> np.ndarray:
        """An augmented state with the given master, slave and memory values and empty registers.

        Parameters
        ----------
        master : sequence of float
            (x_M, v_M, z).
        slave : sequence of float
            (x_S, v_S).
        held_estimate_N : float
            F_bar.

        Returns
        -------
        ndarray, shape (n,)
            The state; the tick mean and both delay lines are zero (the runtimes' "nothing arrived yet").
        """
        x = np.zeros(self.size)
        x[0:3] = master
        x[3:5] = slave
        x[self.index["F_bar"]] = held_estimate_N
        return x

    def propagate(self, state: np.ndarray, ticks: int) -> np.ndarray:
        """States at boundaries 0 ... ``ticks`` from ``state`` at boundary 0.

        Parameters
        ----------
        state : ndarray, shape (n,)
            The state at boundary 0.
        ticks : int
            Number of ticks.

        Returns
        -------
        ndarray, shape (ticks + 1, n)
            The trajectory.
        """
        out = np.empty((ticks + 1, self.size))
        out[0] = state
        maps = [self.tick_map(k) for k in range(self.schedule.period_ticks)]
        for k in range(ticks):
            out[k + 1] = maps[k % len(maps)] @ out[k]
        return out


# ---------------------------------------------------------------------------------------------------------
# The slave's model, for derivatives in gamma = 1 / m_S
# ---------------------------------------------------------------------------------------------------------


def _factorials() -> np.ndarray:
    return np.array([1.0, 1.0, 2.0, 6.0])


class _SlaveModel:
    """The slave's augmented system for one phase, X(gamma) = X0 + gamma X1, X1 = h e_v l^T (rank one).

    Built like the core builds its systems (common.controller.control_law, then the inputs' chain of
    integrators as in common.exact_flow) and checked against the core's map at every grid mass.
    """

    def __init__(self, scenario: Scenario, phase: int) -> None:
        h = scenario.tick_s
        kx, kw = control_law(phase, scenario.controller)
        n, p = _SLAVE_N, _SLAVE_P
        size = n + 4 * p
        x0 = np.zeros((size, size))
        x0[0, 1] = h
        for i in range(3):
            row = n + i * p
            x0[row : row + p, row + p : row + 2 * p] = np.eye(p)
        ell = np.zeros(size)
        ell[0:2] = kx
        ell[n : n + p] = kw
        ell[n + 2] += 1.0  # F_E enters the slave's acceleration with gain 1 (unused here: F_E = 0)
        self.h = h
        self.ell = ell * h
        self.x0 = x0
        self.x1 = np.zeros((size, size))
        self.x1[1] = self.ell
        self.size = size
        # Columns of [Phi | G_0 .. G_3] used by the loop, with the factorials of the chain's start values.
        scale = np.concatenate([np.ones(n), np.repeat(_factorials(), p)])
        self.columns = np.array(_SLAVE_COLUMNS)
        self.column_scale = scale[self.columns]
        # Phase 1 of the paper's controller is a pure brake, u = -K0 v_S with no input: its tick map is
        # [[1, h g(c gamma)], [0, exp(-c gamma)]], c = K0 h, g(x) = (1 - e^-x)/x, with analytic bounds.
        self.brake = (
            float(kx[0]) == 0.0 and float(kx[1]) < 0.0 and not np.any(np.asarray(kw, dtype=float)[:2])
        )
        self.brake_rate = -float(kx[1]) * h  # c

    def block_and_derivative(self, gamma: float) -> tuple[np.ndarray, np.ndarray]:
        """The used (2, 5) block S(gamma) and dS/dgamma, from one Frechet derivative of expm."""
        x = self.x0 + gamma * self.x1
        e, d = scipy.linalg.expm_frechet(x, self.x1, compute_expm=True)
        take = np.ix_(range(_SLAVE_N), self.columns)
        return e[take] * self.column_scale, d[take] * self.column_scale

    def _log_norm(self, gamma: float, weights: np.ndarray) -> float:
        y = (self.x0 + gamma * self.x1) * (weights[None, :] / weights[:, None])
        return float(np.linalg.eigvalsh(0.5 * (y + y.T))[-1])

    def balance_weights(self, gamma: float) -> np.ndarray:
        """Diagonal weights W (as a vector) that balance X(gamma), for the bound below."""
        x = self.x0 + gamma * self.x1
        _, (w, _) = scipy.linalg.matrix_balance(np.abs(x) + np.abs(self.x1), permute=False, separate=True)
        return np.asarray(w, dtype=float)

    def second_derivative_bound(self, gamma_low: float, gamma_high: float, w: np.ndarray) -> np.ndarray:
        """Entrywise bound B, |d^2 S / d gamma^2| <= B on [gamma_low, gamma_high].

        The general bound: d^2/dgamma^2 e^{X} = 2 int_simplex e^{s1 X} X1 e^{s2 X} X1 e^{s3 X}, so in the
        coordinates Y = W^-1 X W (W diagonal) its norm is at most ||W^-1 X1 W||^2 exp(max(mu(Y), 0)), and
        the logarithmic norm mu is convex in gamma, so its maximum over the cell is at an end. An entry of
        a matrix is at most its norm; any positive weights W are valid (see :meth:`balance_weights`).
        """
        y1 = self.x1 * (w[None, :] / w[:, None])
        mu = max(self._log_norm(gamma_low, w), self._log_norm(gamma_high, w), 0.0)
        norm_sq = float(np.linalg.norm(y1, 2)) ** 2 * math.exp(mu)
        rows = w[:_SLAVE_N]
        cols = w[self.columns]
        bound = norm_sq * np.outer(rows, 1.0 / cols) * self.column_scale[None, :]
        if self.brake:
            bound = np.minimum(bound, self._brake_bound(gamma_low))
        return bound

    def _brake_bound(self, gamma_low: float) -> np.ndarray:
        """Analytic bound for the phase-1 brake: psi = e^{-c gamma}, phi = h g(c gamma).

        psi'' = c^2 e^{-c gamma} and phi'' = h c^2 g''(c gamma) with g''(x) = int_0^1 t^2 e^{-x t} dt;
        both are positive and decreasing in gamma, so their largest value on the cell is at its low end.
        The other used entries do not depend on gamma (x_S' has coefficient 1, and no input enters).
        """
        c = self.brake_rate
        x = c * gamma_low
        bound = np.zeros((_SLAVE_N, len(self.columns)))
        bound[0, 1] = self.h * c * c * _g2(x)
        bound[1, 1] = c * c * math.exp(-x)
        return bound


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


# ---------------------------------------------------------------------------------------------------------
# One grid point and the cell argument
# ---------------------------------------------------------------------------------------------------------


class _GridPoint:
    """One grid mass: the period map, its derivative in gamma, a periodic Lyapunov metric, and the cell test.

    Notation: T_k the tick maps, T'_k = U_k S'_k V_k their derivatives, Pre_k = T_{k-1} ... T_0 and
    Suf_k = T_{P-1} ... T_{k+1}. Norms are taken in the periodic metric ||x||_k = ||L_k^T x|| (see
    :meth:`_prepare`), after a diagonal scaling of the state.
    """

    def __init__(self, loop: LinearLoop, models: dict[int, _SlaveModel]) -> None:
        self.loop = loop
        self.gamma = 1.0 / loop.slave_mass_kg
        self.models = models
        derivatives = {}
        mismatch = 0.0
        model_blocks = {}
        for phase, model in models.items():
            block, derivative = model.block_and_derivative(self.gamma)
            core = loop.slave_blocks[phase]
            scale = max(float(np.max(np.abs(core))), 1e-300)
            mismatch = max(mismatch, float(np.max(np.abs(block - core))) / scale)
            derivatives[phase] = derivative
            model_blocks[phase] = block
        if mismatch > MODEL_TOLERANCE:
            raise RuntimeError(
                f"the slave model used for derivatives differs from the core's map by {mismatch:.3g} "
                f"(relative) at m = {loop.slave_mass_kg:g} kg: slave_station/core.py and "
                "common/loop_analysis.py disagree"
            )
        self.model_mismatch = mismatch
        # The period map the model gives at this mass: the cell argument is about the model's exact maps,
        # and the cores compute those to rounding; the difference at the grid mass is added to the bound.
        model_diff = [t.output @ (model_blocks[t.phase] - loop.slave_blocks[t.phase]) @ t.gather
                      for t in loop.ticks]
        self.rho = loop.spectral_radius
        self.weights = {phase: model.balance_weights(self.gamma) for phase, model in models.items()}
        t_maps = [loop.tick_map(k) for k in range(len(loop.ticks))]
        t_primes = [t.output @ derivatives[t.phase] @ t.gather for t in loop.ticks]
        # The period map is a poor guide to a scaling (the memory's row is ~0 once the brake has stopped
        # the slave), so balance the sum of the tick maps, whose rows all carry their state's scale.
        total = sum(np.abs(t) for t in t_maps) + sum(np.abs(t) for t in t_primes)
        _, (scale, _) = scipy.linalg.matrix_balance(total, permute=False, separate=True)
        d = np.asarray(scale, dtype=float)
        # Balancing a shift register grades its scales geometrically, which would make a delayed copy
        # look far smaller than what it copies: a delay line takes the scale of its source instead.
        display = "tick_mean" if "tick_mean" in loop.index else "F_bar"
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
        self.phases = [t.phase for t in loop.ticks]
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
        # output map |U_k| has two columns, so |U_k| B X has rank two and its norm is a 2 x 2 eigenvalue.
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
        bounds = {phase: model.second_derivative_bound(gamma_low, gamma_high, self.weights[phase])
                  for phase, model in self.models.items()}
        single = sum(self.left[k] @ bounds[phase] @ self.right[k] for k, phase in enumerate(self.phases))
        first = half * float(np.linalg.norm(single, 2)) + delta * delta * self.cross_norm
        # Higher-order terms: coefficients of prod_k (a_k + t_k x), minus the orders 0 and 1 and the
        # pure derivative pairs, which are accounted for exactly above (by M_j, M'_j and the cross term).
        a = self.t_norms
        # Only needed for third-order terms: sqrt(||X||_1 ||X||_inf) >= ||X||_2 is enough and cheaper.
        r = np.array([half * _norm_bound(self.u_abs[k] @ bounds[phase] @ self.v_abs[k])
                      for k, phase in enumerate(self.phases)])
        b = delta * self.tp_norms
        t = b + r
        total = _elementary_sums(a, t)
        pairs = _elementary_sums(a, b)[2]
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
        for k, phase in enumerate(self.phases):
            b = bounds[phase]
            through = half * _rank_two_norm(self.u_gram[k], b @ self.right[k])
            through_prime = half * _rank_two_norm(self.u_gram[k], b @ self.right_prime[k])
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


def _rank_two_norm(gram: np.ndarray, right: np.ndarray) -> float:
    """||A C||_2 for A with A^T A = gram (2 x 2) and C = right (2 x n): sqrt(lambda_max(gram C C^T))."""
    product = gram @ (right @ right.T)
    # The eigenvalues of a product of two positive semi-definite 2 x 2 matrices are real and >= 0.
    tr, det = product[0, 0] + product[1, 1], product[0, 0] * product[1, 1] - product[0, 1] * product[1, 0]
    return math.sqrt(max(0.5 * (tr + math.sqrt(max(tr * tr - 4.0 * det, 0.0))), 0.0))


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


# ---------------------------------------------------------------------------------------------------------
# The mass interval
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LyapunovCertificate:
    """A quadratic Lyapunov function V = y^T P y, y = x / scaling (elementwise), for the period map.

    Attributes
    ----------
    kind : str
        ``"common"`` (one P for every mass), ``"piecewise"`` (one P per cell of the mass interval), or
        ``"none"``.
    covers_interval : bool
        True when the certificate is proven on the whole mass interval (grid plus cell argument).
    verified_masses : int
        Grid masses at which M^T P M - P < 0 was checked with numpy eigenvalues and holds.
    failed_masses_kg : tuple of float
        Grid masses at which that check fails (common P only).
    matrix : ndarray or None
        P (common kind only), in the scaled coordinates y.
    scaling : ndarray or None
        The diagonal scaling of the state for ``matrix``.
    vertex_masses_kg : tuple of float
        The masses whose LMIs the SDP was given (common kind).
    worst_contraction : float or None
        max over grid masses of ||M||_P (below one: V decreases by at least its square per period).
    solver : str
        The SDP solver used, or ``"none"``.
    reason : str
        What was found, in words.
    """

    kind: str
    covers_interval: bool
    verified_masses: int
    failed_masses_kg: tuple[float, ...]
    matrix: np.ndarray | None
    scaling: np.ndarray | None
    vertex_masses_kg: tuple[float, ...]
    worst_contraction: float | None
    solver: str
    reason: str


@dataclass(frozen=True)
class IntervalAnalysis:
    """The sharper analysis of one feedback variant over the slave's mass interval.

    Attributes
    ----------
    feedback : str
        The variant.
    mass_range_kg : tuple of float
        The slave's mass interval.
    master_mass_kg : float
        The master's mass (fixed: the scenario's).
    delays_ticks : tuple of int
        (master to slave, slave to master) delays of the analysed loop.
    masses_kg : ndarray
        Every mass evaluated (initial grid plus refinement), increasing.
    spectral_radii : ndarray
        The period map's spectral radius at each of them.
    worst_mass_kg : float
        The mass of the largest spectral radius (refined locally between grid points).
    max_spectral_radius : float
        That spectral radius.
    verdict : str
        ``"certified"``: every grid mass has rho < 1 and every cell between them is covered by the
        rigorous argument; ``"unstable"``: some mass has rho >= 1; ``"inconclusive"``: stable at every
        grid mass but some cells could not be covered within the point budget.
    uncovered_kg : tuple of (float, float)
        Mass intervals not covered (inconclusive verdict).
    timed_out : bool
        Whether the time budget, not the point budget or a failed proof, left cells uncovered.
    spectral_radius_bound : float or None
        When certified: a rigorous upper bound on rho over the whole interval (max over cells of the
        bound on the period map's norm in that cell's Lyapunov metric).
    initial_grid : int
        Log-spaced masses the analysis started from.
    cells : int
        Cells of the final cover.
    model_mismatch : float
        Largest relative difference between the slave model used for derivatives and the core's maps.
    lyapunov : LyapunovCertificate
        The quadratic Lyapunov certificate found.
    elapsed_s : float
        Wall time of the analysis.
    """

    feedback: str
    mass_range_kg: tuple[float, float]
    master_mass_kg: float
    delays_ticks: tuple[int, int]
    masses_kg: np.ndarray
    spectral_radii: np.ndarray
    worst_mass_kg: float
    max_spectral_radius: float
    verdict: str
    uncovered_kg: tuple[tuple[float, float], ...]
    timed_out: bool
    spectral_radius_bound: float | None
    initial_grid: int
    cells: int
    model_mismatch: float
    lyapunov: LyapunovCertificate
    elapsed_s: float

    @property
    def certified(self) -> bool:
        """Whether the loop is proven linearly stable on the whole mass interval."""
        return self.verdict == "certified"


@dataclass
class _Cover:
    """Bookkeeping of the adaptive cover: points by gamma, the certified cells."""

    points: dict[float, _GridPoint] = field(default_factory=dict)
    #: (gamma_low, gamma_high, gamma of the grid mass that proves it, its margin)
    cells: list[tuple[float, float, float, float]] = field(default_factory=list)
    uncovered: list[tuple[float, float]] = field(default_factory=list)
    timed_out: bool = False


class _Evaluator:
    """Builds grid points for one variant, sharing the master's map and the slave models."""

    def __init__(self, scenario: Scenario, feedback: str, delays: tuple[int, int]) -> None:
        self.scenario = with_changes(scenario, feedback=feedback)
        self.feedback = feedback
        self.delays = delays
        self.master_map = _master_map(self.scenario)
        self.models = {phase: _SlaveModel(self.scenario, phase) for phase in (ESTIMATION, TRACKING)}

    def loop(self, mass_kg: float) -> LinearLoop:
        return LinearLoop(
            self.scenario, slave_mass_kg=mass_kg, master_to_slave_ticks=self.delays[0],
            slave_to_master_ticks=self.delays[1], master_map=self.master_map,
        )

    def point(self, gamma: float) -> _GridPoint:
        return _GridPoint(self.loop(1.0 / gamma), self.models)

    def rho(self, mass_kg: float) -> float:
        return self.loop(mass_kg).spectral_radius


def _refine_worst(evaluator: _Evaluator, masses: np.ndarray, radii: np.ndarray) -> tuple[float, float]:
    """Locate the largest spectral radius between the worst grid mass's neighbours (golden section)."""
    import scipy.optimize  # only here and in the gain search: it costs a fifth of a second to import

    i = int(np.argmax(radii))
    if len(masses) < 3:
        return float(masses[i]), float(radii[i])
    lo = math.log(masses[max(i - 1, 0)])
    hi = math.log(masses[min(i + 1, len(masses) - 1)])
    result = scipy.optimize.minimize_scalar(
        lambda u: -evaluator.rho(math.exp(u)), bounds=(lo, hi), method="bounded",
        options={"xatol": 1e-4, "maxiter": 25},
    )
    if -result.fun > radii[i]:
        return float(math.exp(result.x)), float(-result.fun)
    return float(masses[i]), float(radii[i])


def analyse_interval(
    scenario: Scenario,
    feedback: str | None = None,
    *,
    grid: int = DEFAULT_GRID,
    max_points: int = DEFAULT_MAX_POINTS,
    mass_range_kg: tuple[float, float] | None = None,
    delays_ticks: tuple[int, int] = (0, 0),
    lyapunov: bool = True,
    time_budget_s: float = DEFAULT_TIME_BUDGET_S,
) -> IntervalAnalysis:
    """Decide linear stability of the simulated loop for every slave mass of the interval.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario; the interval is ``controller.mass_range_kg`` unless given.
    feedback : str, optional
        The variant; default the scenario's.
    grid : int
        Log-spaced masses to start from (both ends included); cells are then split where needed.
    max_points : int
        The most masses the refinement may evaluate in all.
    mass_range_kg : tuple of float, optional
        Another interval.
    delays_ticks : tuple of int
        Constant (master to slave, slave to master) delays in ticks.
    lyapunov : bool
        Also search a common quadratic Lyapunov function (an SDP).
    time_budget_s : float
        Wall time after which cells still unproven are reported as such (verdict inconclusive).

    Returns
    -------
    IntervalAnalysis
        The verdict and the figures behind it.
    """
    start = time.perf_counter()
    feedback = feedback or scenario.controller.feedback
    lo_kg, hi_kg = mass_range_kg or scenario.controller.mass_range_kg
    if not (0.0 < lo_kg <= hi_kg and math.isfinite(hi_kg)):
        raise ValueError(f"mass range must satisfy 0 < low <= high, got [{lo_kg}, {hi_kg}]")
    if grid < 2:
        raise ValueError(f"grid must hold at least 2 masses, got {grid}")
    with single_threaded_blas():
        evaluator = _Evaluator(scenario, feedback, delays_ticks)
        masses = np.geomspace(lo_kg, hi_kg, grid) if hi_kg > lo_kg else np.array([lo_kg])
        masses[0], masses[-1] = lo_kg, hi_kg
        gammas = sorted({1.0 / m for m in masses})
        cover = _Cover()
        deadline = start + time_budget_s
        for g in gammas:
            if time.perf_counter() > deadline and len(cover.points) >= 2:
                break
            cover.points[g] = evaluator.point(g)
        if len(cover.points) < len(gammas):
            # Out of time before the grid was even evaluated: whatever lies beyond is unproven.
            done = sorted(cover.points)
            cover.uncovered.append((done[-1], gammas[-1]))
            cover.timed_out = True
            gammas = done
        unstable = any(not p.rho < 1.0 for p in cover.points.values())
        if not unstable and len(gammas) > 1:
            unstable = _refine(cover, evaluator, gammas, max_points, deadline)
        ordered = sorted(cover.points.items(), key=lambda item: -item[0])  # increasing mass
        mass_list = np.array([1.0 / g for g, _ in ordered])
        radii = np.array([p.rho for _, p in ordered])
        worst_kg, worst_rho = _refine_worst(evaluator, mass_list, radii)
        if unstable or worst_rho >= 1.0:
            verdict = "unstable"
        elif len(gammas) == 1:
            verdict = "certified" if cover.points[gammas[0]].rho < 1.0 else "unstable"
        else:
            verdict = "inconclusive" if cover.uncovered else "certified"
        bound = None
        if verdict == "certified" and cover.cells:
            bound = 1.0 + max(c[3] for c in cover.cells)
        elif verdict == "certified":
            bound = worst_rho
        budget = max(0, min(2 * len(cover.points), max_points - len(cover.points)))
        if time.perf_counter() > deadline:
            budget = 0
        certificate = _lyapunov_certificate(cover, verdict, lyapunov, evaluator, budget)
        # The common-P proof may have added masses (all stable): list them too.
        ordered = sorted(cover.points.items(), key=lambda item: -item[0])
        mass_list = np.array([1.0 / g for g, _ in ordered])
        radii = np.array([p.rho for _, p in ordered])
        if float(radii.max()) > worst_rho:
            worst_kg, worst_rho = float(mass_list[int(np.argmax(radii))]), float(radii.max())
        mismatch = max(p.model_mismatch for p in cover.points.values())
    return IntervalAnalysis(
        feedback=feedback,
        mass_range_kg=(float(lo_kg), float(hi_kg)),
        master_mass_kg=float(scenario.plant.master_mass_kg),
        delays_ticks=(int(delays_ticks[0]), int(delays_ticks[1])),
        masses_kg=mass_list,
        spectral_radii=radii,
        worst_mass_kg=worst_kg,
        max_spectral_radius=worst_rho,
        verdict=verdict,
        uncovered_kg=tuple(sorted((1.0 / b, 1.0 / a) for a, b in cover.uncovered)),
        timed_out=cover.timed_out,
        spectral_radius_bound=bound,
        initial_grid=int(grid),
        cells=len(cover.cells),
        model_mismatch=mismatch,
        lyapunov=certificate,
        elapsed_s=time.perf_counter() - start,
    )


def _refine(
    cover: _Cover, evaluator: _Evaluator, gammas: list[float], max_points: int, deadline: float
) -> bool:
    """Cover [gamma_1, gamma_N] by cells, splitting where the test fails; True if an unstable mass shows."""
    stack = list(itertools.pairwise(gammas))[::-1]
    while stack:
        a, b = stack.pop()
        if time.perf_counter() > deadline:
            cover.uncovered.append((a, b))
            cover.timed_out = True
            continue
        mid = math.sqrt(a * b)
        left, right = cover.points[a], cover.points[b]
        margin_left = left.cell_margin(a, mid)
        margin_right = right.cell_margin(mid, b) if margin_left < 0.0 else math.inf
        if margin_left < 0.0 and margin_right < 0.0:
            cover.cells.append((a, mid, a, margin_left))
            cover.cells.append((mid, b, b, margin_right))
            continue
        if len(cover.points) >= max_points or b / a - 1.0 < 1e-9:
            cover.uncovered.append((a, b))
            continue
        point = evaluator.point(mid)
        cover.points[mid] = point
        if not point.rho < 1.0:
            return True
        stack.append((mid, b))
        stack.append((a, mid))
    return False


def common_lyapunov(
    matrices: Sequence[np.ndarray], rate: float, *, solver: str = "CLARABEL"
) -> tuple[np.ndarray | None, str]:
    """Search P = P^T >= I with M_j^T P M_j <= rate^2 P for every matrix, P as well conditioned as possible.

    An SDP (cvxpy): minimise t subject to I <= P <= t I and the LMIs. ``rate`` < 1 is the guaranteed
    decrease of V = x^T P x per period, V(M x) <= rate^2 V(x); it must exceed every matrix's spectral
    radius, and a margin below one is what lets the cell argument work in P's norm.

    Parameters
    ----------
    matrices : sequence of ndarray
        The period maps at the vertex masses, all in the same coordinates.
    rate : float
        The required contraction, in (0, 1).
    solver : str
        ``"CLARABEL"`` (default) or ``"SCS"``.

    Returns
    -------
    (ndarray or None, str)
        P when the solver reports it optimal and every LMI holds when re-checked with numpy
        eigenvalues; else None. The string says which solver answered and with what status.
    """
    import cvxpy as cp

    n = matrices[0].shape[0]
    eye = np.eye(n)
    p = cp.Variable((n, n), symmetric=True)
    bound = cp.Variable()
    constraints = [p >> eye, p << bound * eye]
    for m in matrices:
        lhs = m.T @ p @ m - rate * rate * p
        constraints.append(0.5 * (lhs + lhs.T) << 0)
    problem = cp.Problem(cp.Minimize(bound), constraints)
    try:
        with warnings.catch_warnings():
            # An inaccurate solution shows in the status, and every answer is re-checked below anyway.
            warnings.simplefilter("ignore", UserWarning)
            problem.solve(solver=solver)
    except cp.error.SolverError as error:
        return None, f"{solver}: error ({error})"
    status = f"{solver} via cvxpy {cp.__version__}: {problem.status}"
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or p.value is None:
        return None, status
    candidate = 0.5 * (np.asarray(p.value) + np.asarray(p.value).T)
    if np.linalg.eigvalsh(candidate)[0] <= 0.0:
        return None, status + ", but P is not positive definite"
    for m in matrices:
        if np.linalg.eigvalsh(m.T @ candidate @ m - candidate)[-1] >= 0.0:
            return None, status + ", but the numpy check of an LMI fails"
    return candidate, status


#: Fractions of the available margin 1 - rho_max^2 that the common P is asked to keep, in turn.
RATE_FRACTIONS = (0.5, 0.2, 0.05, 0.01)

#: Rounds of cutting planes (grid masses added to the SDP where its P fails).
SDP_ROUNDS = 3

#: Largest state (delay lines included) given to the SDP: cvxpy expands M^T P M into n^2 x n^2 Kronecker
#: coefficients per LMI, which for n = 66 (20 ms delays each way) would need tens of gigabytes.
SDP_MAX_STATES = 24


def _p_norm(p: np.ndarray, m: np.ndarray) -> float:
    """||m||_P = ||L^T m L^-T||, P = L L^T."""
    factor = np.linalg.cholesky(p)
    return float(np.linalg.norm(factor.T @ scipy.linalg.solve_triangular(factor, m.T, lower=True).T, 2))


def _common_on(
    maps: list[tuple[_GridPoint, np.ndarray]], chosen: list[int], rho_max: float
) -> tuple[np.ndarray | None, str]:
    """The SDP on the chosen vertices, asking for the largest of :data:`RATE_FRACTIONS` it can keep."""
    status = "not attempted"
    for fraction in RATE_FRACTIONS:
        rate = math.sqrt(1.0 - fraction * (1.0 - rho_max * rho_max))
        candidate, status = common_lyapunov([maps[i][1] for i in chosen], rate)
        if candidate is not None:
            return candidate, f"{status}, asked rate {rate:.8g} on {len(chosen)} vertices"
    return None, status


#: Vertex masses given to the common-Lyapunov SDP (spread over the grid, the worst included).
SDP_VERTICES = 40


def _lyapunov_certificate(
    cover: _Cover, verdict: str, search_common: bool, evaluator: _Evaluator, budget: int
) -> LyapunovCertificate:
    """A common P from the SDP when one exists, else the piecewise family of the cover."""
    points = [p for _, p in sorted(cover.points.items())]
    if verdict != "certified":
        return LyapunovCertificate(
            kind="none", covers_interval=False, verified_masses=0, failed_masses_kg=(), matrix=None,
            scaling=None, vertex_masses_kg=(), worst_contraction=None, solver="none",
            reason="no certificate: the loop is not stable at every grid mass, or not proven on every cell",
        )
    piecewise_reason = (f"one quadratic form per cell ({len(cover.cells)} cells): the periodic Lyapunov "
                        "metric of each grid mass, proven on its cell by the derivative bound")
    size = points[0].loop.size
    if not search_common or not all(p.ready for p in points) or size > SDP_MAX_STATES:
        skipped = "" if size <= SDP_MAX_STATES else (
            f"; no common P searched: the state has {size} dimensions (delay lines), more than the SDP's "
            f"{SDP_MAX_STATES}")
        return LyapunovCertificate(
            kind="piecewise", covers_interval=True, verified_masses=len(points), failed_masses_kg=(),
            matrix=None, scaling=None, vertex_masses_kg=(), worst_contraction=None, solver="none",
            reason=piecewise_reason + skipped,
        )
    worst = max(points, key=lambda p: p.rho)
    d = worst.scale
    maps = [(p, (1.0 / d)[:, None] * p.loop.period_map * d[None, :]) for p in points]
    chosen = list(range(0, len(maps), max(1, len(maps) // SDP_VERTICES)))
    worst_index = next(i for i, (p, _) in enumerate(maps) if p is worst)
    if worst_index not in chosen:
        chosen.append(worst_index)
    rho_max = worst.rho
    candidate, status = None, "not attempted"
    # Cutting planes: solve on the vertices, add the grid masses where the answer fails, solve again.
    for _ in range(SDP_ROUNDS):
        candidate, status = _common_on(maps, chosen, rho_max)
        if candidate is None:
            break
        failing = [i for i, (_, m) in enumerate(maps) if _p_norm(candidate, m) >= 1.0 and i not in chosen]
        if not failing:
            break
        chosen.extend(sorted(failing, key=lambda i: -_p_norm(candidate, maps[i][1]))[:SDP_VERTICES // 2])
    vertices = tuple(sorted(float(maps[i][0].loop.slave_mass_kg) for i in chosen))
    if candidate is None:
        return LyapunovCertificate(
            kind="piecewise", covers_interval=True, verified_masses=len(points), failed_masses_kg=(),
            matrix=None, scaling=None, vertex_masses_kg=vertices, worst_contraction=None, solver=status,
            reason=(f"{piecewise_reason}; no common P found on {len(vertices)} vertex masses ({status}, "
                    f"down to rate^2 = 1 - {RATE_FRACTIONS[-1]} (1 - rho_max^2))"),
        )
    norms = [_p_norm(candidate, m) for _, m in maps]
    failed = tuple(
        float(p.loop.slave_mass_kg) for (p, _), norm in zip(maps, norms, strict=True) if norm >= 1.0
    )
    covers = not failed and _common_covers_cells(cover, candidate, d, evaluator, budget)
    if failed:
        reason = (f"common P from {len(vertices)} vertex masses fails at {len(failed)} other grid masses; "
                  f"{piecewise_reason}")
    elif covers:
        reason = (f"common P: ||M||_P < 1 (M^T P M < P) at all {len(points)} grid masses by numpy "
                  "eigenvalues, and on every cell by the derivative bound: one quadratic Lyapunov function "
                  "for the whole interval")
    else:
        reason = (f"common P verified at all {len(points)} grid masses, but its margin is too thin for the "
                  f"cell argument between them within the point budget; {piecewise_reason}")
    return LyapunovCertificate(
        kind="common", covers_interval=covers, verified_masses=len(points) - len(failed),
        failed_masses_kg=failed, matrix=candidate, scaling=d, vertex_masses_kg=vertices,
        worst_contraction=max(norms), solver=status, reason=reason,
    )


def _common_cell_ok(point: _GridPoint, g_lo: float, g_hi: float, l_common: np.ndarray,
                    scaling: np.ndarray) -> bool:
    """The cell argument in the norm of a common P: ||M_j + delta M'_j||_P at the ends + ||R||_P < 1."""
    # From the point's scaled coordinates to the common ones: y_c = (d_point / d_common) y_point.
    ratio = point.scale / scaling
    to_common = l_common.T * ratio[None, :]  # L_c^T D_c^-1 D_p
    from_common = scipy.linalg.solve_triangular(l_common, np.eye(len(ratio)), lower=True).T / ratio[:, None]
    m = to_common @ point.m_scaled_period @ from_common
    mp = to_common @ point.m_prime_scaled_period @ from_common
    ends = np.array([m + delta * mp for delta in (g_lo - point.gamma, g_hi - point.gamma)])
    first = float(np.max(np.linalg.norm(ends, 2, axis=(1, 2))))
    if first >= 1.0:
        return False
    factor = point.metric_change(to_common, from_common)
    return first + factor * (point.remainder_bound(g_lo, g_hi) + 2.0 * point.model_gap) < 1.0


def _common_covers_cells(
    cover: _Cover, p_common: np.ndarray, scaling: np.ndarray, evaluator: _Evaluator, budget: int
) -> bool:
    """Prove the common P on every cell, splitting a cell at a new grid mass where the test fails.

    A cell may be tested from any grid mass inside it or at an end (the argument only needs the distance),
    so a failing cell gets a new mass at its middle, which then tests both halves at half the distance.
    """
    l_common = np.linalg.cholesky(p_common)
    pending = [(lo, hi, owner) for lo, hi, owner, _ in cover.cells]
    added = 0
    while pending:
        lo, hi, owner = pending.pop()
        if _common_cell_ok(cover.points[owner], lo, hi, l_common, scaling):
            continue
        if added >= budget or hi / lo - 1.0 < 1e-9:
            return False
        mid = math.sqrt(lo * hi)
        point = cover.points.get(mid) or evaluator.point(mid)
        cover.points[mid] = point
        added += 1
        if not point.ready:
            return False
        pending += [(lo, mid, mid), (mid, hi, mid)]
    return True


# ---------------------------------------------------------------------------------------------------------
# Delay margin
# ---------------------------------------------------------------------------------------------------------

#: Default longest delay scanned, in ticks (100 ms at 1 kHz): ten of the paper's periods.
DEFAULT_MAX_DELAY_TICKS = 100


@dataclass(frozen=True)
class DelayMargin:
    """The largest constant one-way delay (whole ticks) that keeps the linearised loop stable.

    Attributes
    ----------
    feedback : str
        The variant.
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"`` (the other direction at zero delay).
    slave_mass_kg : float
        The mass analysed (the variant's worst mass).
    margin_ticks : int or None
        Every delay 0 ... margin_ticks is stable and margin_ticks + 1 is not; None when every delay up to
        ``checked_ticks`` is stable.
    checked_ticks : int
        Every delay from 0 to this was checked.
    tick_s : float
        The tick, to convert ticks to seconds.
    spectral_radii : tuple of float
        rho at delays 0 ... (margin + 1, or checked_ticks).
    derived_from : str or None
        ``"slave_to_master"`` when this direction's radii were taken from that scan by the time-shift
        equivalence (see :func:`delay_margins`) and only spot-checked at ``spot_checks``; else None.
    spot_checks : tuple of int
        The delays at which a derived scan was recomputed in this direction and agreed.
    """

    feedback: str
    direction: str
    slave_mass_kg: float
    margin_ticks: int | None
    checked_ticks: int
    tick_s: float
    spectral_radii: tuple[float, ...]
    derived_from: str | None = None
    spot_checks: tuple[int, ...] = ()

    @property
    def margin_s(self) -> float | None:
        """The margin in seconds (whole ticks: the runtimes deliver messages at tick boundaries)."""
        return None if self.margin_ticks is None else self.margin_ticks * self.tick_s


def delay_margin(
    scenario: Scenario,
    direction: str,
    *,
    feedback: str | None = None,
    slave_mass_kg: float | None = None,
    max_ticks: int = DEFAULT_MAX_DELAY_TICKS,
    deadline: float | None = None,
) -> DelayMargin:
    """Scan constant delays of 0, 1, 2, ... ticks in one direction until the loop is unstable.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its own link delays are ignored).
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    feedback : str, optional
        The variant; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    max_ticks : int
        The longest delay checked.
    deadline : float, optional
        A ``time.perf_counter()`` instant after which no further delay is started (the cost of a delay
        grows with its cube); the margin then covers the delays checked, ``checked_ticks``.

    Returns
    -------
    DelayMargin
        The margin. Every delay up to it is checked, not only the last: rho need not be monotone in the
        delay.
    """
    if direction not in ("master_to_slave", "slave_to_master"):
        raise ValueError(f"direction must be master_to_slave or slave_to_master, got {direction!r}")
    feedback = feedback or scenario.controller.feedback
    mass = float(scenario.plant.slave_mass_kg if slave_mass_kg is None else slave_mass_kg)
    with single_threaded_blas():
        base = LinearLoop(scenario, feedback=feedback, slave_mass_kg=mass, master_to_slave_ticks=0,
                          slave_to_master_ticks=0)
        radii = [base.spectral_radius]
        margin = None if base.spectral_radius < 1.0 else -1
        for d in range(1, max_ticks + 1):
            if margin is not None or (deadline is not None and time.perf_counter() > deadline):
                break
            delays = {"master_to_slave_ticks": d if direction == "master_to_slave" else 0,
                      "slave_to_master_ticks": d if direction == "slave_to_master" else 0}
            loop = LinearLoop(scenario, feedback=feedback, slave_mass_kg=mass, master_map=base.master_map,
                              slave_blocks=base.slave_blocks, **delays)
            radii.append(loop.spectral_radius)
            if not loop.spectral_radius < 1.0:
                margin = d - 1
    checked = len(radii) - 1
    return DelayMargin(
        feedback=feedback, direction=direction, slave_mass_kg=mass,
        margin_ticks=margin, checked_ticks=checked, tick_s=scenario.tick_s, spectral_radii=tuple(radii),
    )


#: Relative agreement required between a derived radius and its recomputation.
EQUIVALENCE_TOLERANCE = 1e-8


def delay_margins(
    scenario: Scenario,
    *,
    feedback: str | None = None,
    slave_mass_kg: float | None = None,
    max_ticks: int = DEFAULT_MAX_DELAY_TICKS,
    deadline: float | None = None,
) -> dict[str, DelayMargin]:
    """The delay margin in both directions, scanning one and spot-checking the other.

    The master's loop (operator and robot) is time invariant: shifting its clock by d ticks turns a
    slave-to-master delay of d into a master-to-slave delay of d without changing any trajectory, so the
    two directions have the same nonzero spectrum for every d. The slave-to-master realisation is the
    smaller one (one delayed scalar instead of two), so it is scanned at every delay; the other direction
    is recomputed at a few delays (0, the margin and one above, the end of the scan, and some between) and
    must agree, else it is scanned in full too. Past ``deadline`` the scans stop (see
    :func:`delay_margin`) and only the essential spot checks (the ends and the margin) are made.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its own link delays are ignored).
    feedback : str, optional
        The variant; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    max_ticks : int
        The longest delay checked.
    deadline : float, optional
        A ``time.perf_counter()`` instant after which no further delay or optional spot check is started.

    Returns
    -------
    dict
        ``{"master_to_slave": DelayMargin, "slave_to_master": DelayMargin}``.
    """
    scanned = delay_margin(scenario, "slave_to_master", feedback=feedback, slave_mass_kg=slave_mass_kg,
                           max_ticks=max_ticks, deadline=deadline)
    last = len(scanned.spectral_radii) - 1
    essential = {0, last}  # last is checked_ticks
    if scanned.margin_ticks is not None and scanned.margin_ticks >= 0:
        essential |= {scanned.margin_ticks, scanned.margin_ticks + 1}
    between = set(np.linspace(0, last, 5).round().astype(int).tolist()) - essential
    checked: list[int] = []
    with single_threaded_blas():
        base = LinearLoop(scenario, feedback=scanned.feedback, slave_mass_kg=scanned.slave_mass_kg,
                          master_to_slave_ticks=0, slave_to_master_ticks=0)
        agree = True
        for d in [*sorted(essential), *sorted(between)]:
            if d in between and deadline is not None and time.perf_counter() > deadline:
                break
            checked.append(d)
            rho = LinearLoop(scenario, feedback=scanned.feedback, slave_mass_kg=scanned.slave_mass_kg,
                             master_to_slave_ticks=d, slave_to_master_ticks=0, master_map=base.master_map,
                             slave_blocks=base.slave_blocks).spectral_radius
            reference = scanned.spectral_radii[d]
            agree = agree and abs(rho - reference) <= EQUIVALENCE_TOLERANCE * max(1.0, reference)
    if agree:
        derived = DelayMargin(
            feedback=scanned.feedback, direction="master_to_slave", slave_mass_kg=scanned.slave_mass_kg,
            margin_ticks=scanned.margin_ticks, checked_ticks=scanned.checked_ticks, tick_s=scanned.tick_s,
            spectral_radii=scanned.spectral_radii, derived_from="slave_to_master",
            spot_checks=tuple(sorted(checked)),
        )
    else:
        derived = delay_margin(scenario, "master_to_slave", feedback=scanned.feedback,
                               slave_mass_kg=scanned.slave_mass_kg, max_ticks=max_ticks, deadline=deadline)
    return {"master_to_slave": derived, "slave_to_master": scanned}


# ---------------------------------------------------------------------------------------------------------
# Gain suggestion
# ---------------------------------------------------------------------------------------------------------

#: Masses (log-spaced, ends included) over which a candidate gain's worst spectral radius is taken.
SUGGESTION_MASSES = 9


@dataclass(frozen=True)
class GainSuggestion:
    """The gains that minimise the worst-case spectral radius over the mass range: a suggestion only.

    Attributes
    ----------
    feedback : str
        The variant.
    K1, K2 : float
        The suggested gains (K1 is the scenario's unless ``vary_k1``).
    worst_spectral_radius : float
        max over the suggestion's mass grid of rho with the suggested gains.
    current_worst_spectral_radius : float
        The same with the scenario's gains.
    worst_mass_kg : float
        Where the suggested gains' worst rho is.
    actuator_limit_N : float or None
        The slave's actuator limit used to bound the gains, if any.
    k1_max, k2_max : float
        The largest gains searched (from the actuator limit, or the default range).
    evaluations : int
        Candidate gain sets evaluated.
    note : str
        What the search assumed.
    """

    feedback: str
    K1: float
    K2: float
    worst_spectral_radius: float
    current_worst_spectral_radius: float
    worst_mass_kg: float
    actuator_limit_N: float | None
    k1_max: float
    k2_max: float
    evaluations: int
    note: str

    @property
    def margin(self) -> float:
        """1 - worst spectral radius: the per-period decay margin of the slowest mode."""
        return 1.0 - self.worst_spectral_radius


#: How long the master's own response is simulated to find the reference's span and the master's peak speed.
RESPONSE_WINDOW_S = 5.0


def _master_response(scenario: Scenario) -> tuple[float, float]:
    """(span of x_ref, peak |v_M|) over the master core's own run with no feedback force (saturation on).

    The span includes 0, where both robots start at rest.
    """
    master = MasterCore(scenario)
    ticks = round(min(scenario.duration_s, RESPONSE_WINDOW_S) / scenario.tick_s)
    low, high = min(0.0, master.reference_m), max(0.0, master.reference_m)
    peak = 0.0
    for _ in range(ticks):
        master.step(0.0)
        low, high = min(low, master.reference_m), max(high, master.reference_m)
        peak = max(peak, abs(master.state[1]))
    return high - low, peak


def suggest_gains(
    scenario: Scenario,
    feedback: str | None = None,
    *,
    vary_k1: bool = False,
    actuator_limit_N: float | None = None,
    k2_max: float | None = None,
    masses: int = SUGGESTION_MASSES,
) -> GainSuggestion:
    """Search K2 (and K1) for the smallest worst-case spectral radius over the mass range.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    feedback : str, optional
        The variant; default the scenario's.
    vary_k1 : bool
        Search K1 too: first K1 (log-spaced, at the current K2), then K2 at the best K1.
    actuator_limit_N : float, optional
        The slave's actuator limit; default ``plant.slave_force_limit_N``. With a limit, the gains are
        restricted so that the PD force for a tracking error the size of the reference's span, moving at
        the master's peak speed (both from the master core's own run with no feedback force, over the
        first few seconds), stays within the limit (K1 span + K2 v_peak <= limit): beyond it the actuator
        saturates and the linear analysis says nothing.
    k2_max : float, optional
        The largest K2 searched without a limit; default max(100, 10 K2) N s/m.
    masses : int
        Log-spaced masses over which the worst case is taken.

    Returns
    -------
    GainSuggestion
        The suggestion. Nothing is applied: the caller decides.
    """
    import scipy.optimize

    feedback = feedback or scenario.controller.feedback
    ctrl = scenario.controller
    limit = actuator_limit_N if actuator_limit_N is not None else scenario.plant.slave_force_limit_N
    lo_kg, hi_kg = ctrl.mass_range_kg
    grid = np.geomspace(lo_kg, hi_kg, masses) if hi_kg > lo_kg else np.array([lo_kg])
    base = with_changes(scenario, feedback=feedback)
    span, peak = _master_response(base) if limit is not None else (0.0, 0.0)
    with single_threaded_blas():
        master = _master_map(base)
        cache: dict[tuple[float, float], tuple[float, float]] = {}

        def worst(k1: float, k2: float) -> tuple[float, float]:
            key = (round(k1, 12), round(k2, 12))
            if key not in cache:
                sc = with_changes(base, K1=k1, K2=k2)
                radii = [LinearLoop(sc, slave_mass_kg=m, master_map=master).spectral_radius for m in grid]
                i = int(np.argmax(radii))
                cache[key] = (float(radii[i]), float(grid[i]))
            return cache[key]

        k1_max = ctrl.K1 * 10.0 if vary_k1 else ctrl.K1
        if limit is not None and span > 0:
            k1_max = min(k1_max, limit / span)
        k1_values = [ctrl.K1] if not vary_k1 else sorted(set(np.geomspace(max(k1_max / 100, 1e-3), k1_max, 7))
                                                         | {min(ctrl.K1, k1_max)})

        def k2_cap(k1: float) -> float:
            cap = k2_max if k2_max is not None else max(100.0, 10.0 * ctrl.K2)
            if limit is not None and peak > 0:
                cap = min(cap, max(limit - k1 * span, 0.0) / peak)
            return cap

        # Coordinate search: K1 first (at the current K2, within the limit), then K2 at the best K1.
        best = (math.inf, ctrl.K1, ctrl.K2)
        for k1 in k1_values:
            k2 = min(ctrl.K2, k2_cap(k1))
            value = worst(k1, k2)[0]
            if value < best[0]:
                best = (value, k1, k2)
        k1_best = best[1]
        cap = k2_cap(k1_best)
        candidates = [0.0, *np.geomspace(max(cap / 1000, 1e-6), cap, 12)] if cap > 0 else [0.0]
        for k2 in candidates:
            value = worst(k1_best, float(k2))[0]
            if value < best[0]:
                best = (value, k1_best, float(k2))
        k2_best = best[2]
        values = [v for v, _ in cache.values()]
        flat = max(values) - min(values) <= 1e-9 * max(1.0 - min(values), 1e-300)
        if cap > 0 and not flat:
            # Refine K2 on a log scale around the best candidate.
            lo = math.log(max(k2_best / 3.0, cap / 1e4))
            hi = math.log(min(max(k2_best, cap / 1e4) * 3.0, cap))
            if hi > lo:
                result = scipy.optimize.minimize_scalar(
                    lambda u: worst(k1_best, math.exp(u))[0], bounds=(lo, hi), method="bounded",
                    options={"xatol": 1e-3, "maxiter": 20},
                )
                if result.fun < best[0]:
                    best = (float(result.fun), k1_best, float(math.exp(result.x)))
        value, k1_best, k2_best = best
        current = worst(ctrl.K1, ctrl.K2)
        at = worst(k1_best, k2_best)[1]
    if limit is None:
        note = "no actuator limit configured: gains bounded only by the search range"
    else:
        note = (f"gains bounded by the actuator limit {limit:g} N: K1 {span:.3g} m + K2 {peak:.3g} m/s <= "
                "limit (the reference's span and the master's peak speed in its own run)")
    return GainSuggestion(
        feedback=feedback, K1=float(k1_best), K2=float(k2_best), worst_spectral_radius=float(value),
        current_worst_spectral_radius=float(current[0]), worst_mass_kg=float(at), actuator_limit_N=limit,
        k1_max=float(k1_max), k2_max=float(k2_cap(k1_best)), evaluations=len(cache), note=note,
    )
