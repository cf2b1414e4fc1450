"""A common quadratic Lyapunov function for the period map over the whole mass interval.

The common quadratic Lyapunov function (one P for the whole interval) is searched by an SDP (cvxpy,
Clarabel) on the grid masses and then proven on the cells between them in the same way as the piecewise
metrics of :mod:`scenarios.stability.cells`: the same remainder bound, measured in P's norm.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from scenarios.stability.cells import Cover, Evaluator, GridPoint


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
    maps: list[tuple[GridPoint, np.ndarray]], chosen: list[int], rho_max: float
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


def lyapunov_certificate(
    cover: Cover, verdict: str, search_common: bool, evaluator: Evaluator, budget: int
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
    # Without the search the cover may have kept only the radii of its masses (interval._Settled).
    size = points[0].loop.size if search_common else 0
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


def _common_cell_ok(point: GridPoint, g_lo: float, g_hi: float, l_common: np.ndarray,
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
    cover: Cover, p_common: np.ndarray, scaling: np.ndarray, evaluator: Evaluator, budget: int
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
