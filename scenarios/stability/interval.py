"""Linear stability of the simulated loop for every slave mass of an interval, proven cell by cell."""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from common.config import Scenario
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.cells import Cover, Evaluator
from scenarios.stability.lyapunov import LyapunovCertificate, lyapunov_certificate

#: Default number of log-spaced grid masses, and the most the adaptive refinement may add up to.
DEFAULT_GRID = 64
DEFAULT_MAX_POINTS = 3000
#: Wall-time budget of one interval analysis; long delay lines make every mass expensive.
DEFAULT_TIME_BUDGET_S = 60.0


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


def _refine_worst(evaluator: Evaluator, masses: np.ndarray, radii: np.ndarray) -> tuple[float, float]:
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
        evaluator = Evaluator(scenario, feedback, delays_ticks)
        masses = np.geomspace(lo_kg, hi_kg, grid) if hi_kg > lo_kg else np.array([lo_kg])
        masses[0], masses[-1] = lo_kg, hi_kg
        gammas = sorted({1.0 / m for m in masses})
        cover = Cover()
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
            unstable = _refine(cover, evaluator, gammas, max_points, deadline, keep_points=lyapunov)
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
        certificate = lyapunov_certificate(cover, verdict, lyapunov, evaluator, budget)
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


@dataclass(frozen=True)
class _Settled:
    """What the report needs of a grid mass whose cells are all decided: its radius and model mismatch."""

    rho: float
    model_mismatch: float


def _refine(
    cover: Cover, evaluator: Evaluator, gammas: list[float], max_points: int, deadline: float,
    keep_points: bool = True,
) -> bool:
    """Cover [gamma_1, gamma_N] by cells, splitting where the test fails; True if an unstable mass shows.

    Without ``keep_points`` a grid mass is cut down to :class:`_Settled` once both its cells are decided
    (a sampled drive's analysis evaluates thousands of masses of about 110 kB each).
    """
    stack = list(itertools.pairwise(gammas))[::-1]
    open_cells = dict.fromkeys(gammas, 0)  # the cells of each grid mass still on the stack
    for a, b in stack:
        open_cells[a] += 1
        open_cells[b] += 1

    def decided(*ends: float) -> None:
        for g in ends:
            open_cells[g] -= 1
            if not keep_points and open_cells[g] == 0:
                point = cover.points[g]
                cover.points[g] = _Settled(point.rho, point.model_mismatch)

    while stack:
        a, b = stack.pop()
        if time.perf_counter() > deadline:
            cover.uncovered.append((a, b))
            cover.timed_out = True
            decided(a, b)
            continue
        mid = math.sqrt(a * b)
        left, right = cover.points[a], cover.points[b]
        margin_left = left.cell_margin(a, mid)
        margin_right = right.cell_margin(mid, b) if margin_left < 0.0 else math.inf
        if margin_left < 0.0 and margin_right < 0.0:
            cover.cells.append((a, mid, a, margin_left))
            cover.cells.append((mid, b, b, margin_right))
            decided(a, b)
            continue
        if len(cover.points) >= max_points or b / a - 1.0 < 1e-9:
            cover.uncovered.append((a, b))
            decided(a, b)
            continue
        point = evaluator.point(mid)
        cover.points[mid] = point
        if not point.rho < 1.0:
            return True
        stack.append((mid, b))
        stack.append((a, mid))
        open_cells[mid] = 2
    return False
