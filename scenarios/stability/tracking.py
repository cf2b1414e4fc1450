"""How fast the slave closes a position error, and tracking gains that make it close one in a given time.

A loop can be certified stable and still useless: with the paper's gains a 10 kg slave closes a position
error with a time constant of about 40 s. The *tracking time constant* here is that of the slave's own
loop (the robot, the law's states) following a master held at rest, over one period of the law:
``period / -ln rho_S``, rho_S the spectral radius of the product of the slave's tick maps on its own state.
It leaves out the operator and the master, whose own slowest mode (about 1 s in the paper's example, the
zero of H at -1/s) no slave gain can move, and which the whole loop's spectral radius reports besides.

:func:`suggest_tracking_gains` searches the tracking PD's gains (K1 and the damping, see
:func:`scenarios.stability.gains.damping`) for the least forceful ones whose tracking time constant
meets a target at every mass of a grid over the mass range, within the actuator limit if one is set,
and then proves the loop with them over the whole interval
(:func:`scenarios.stability.interval.analyse_interval`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from common.config import Scenario
from common.controller import control_law
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.gains import damping, master_response
from scenarios.stability.interval import DEFAULT_GRID, analyse_interval
from scenarios.stability.loop import spectral_radius, with_changes
from scenarios.stability.slave_model import slave_model

#: Log-spaced masses (ends included) over which the tracking time constant's worst case is taken.
TRACKING_MASSES = 9
#: The default bound on the tracking time constant, s: beyond it certify warns and suggests gains.
DEFAULT_SLOW_S = 1.0
#: The search: K1 from the scenario's up to this factor above it (or what the actuator limit allows) ...
K1_FACTOR = 100.0
#: ... on this many log-spaced values, and the damping on as many from 0 up to critical damping of the
#: heaviest load at the largest K1 (or what the limit allows).
SEARCH_POINTS = 11
#: Candidates proven over the interval, the least forceful first, before giving up.
PROOF_ATTEMPTS = 3


def tracking_time_constant_s(scenario: Scenario, mass_kg: float) -> float:
    """The slave's tracking time constant at one mass (see the module).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario: its law, gains and tick.
    mass_kg : float
        The slave's mass.

    Returns
    -------
    float
        ``period / -ln rho_S`` in seconds; infinite when the slave's loop does not decay.
    """
    at_mass = with_changes(scenario, slave_mass_kg=mass_kg)
    law = control_law(at_mass)
    blocks = slave_model(at_mass, law).blocks
    n = law.control(law.modes[0]).size
    product = np.eye(n)
    for tick in range(law.period_ticks):
        product = blocks[law.mode(tick)][:, :n] @ product
    rho = spectral_radius(product)
    if not 0.0 < rho < 1.0:
        return 0.0 if rho == 0.0 else math.inf
    return law.period_ticks * scenario.tick_s / -math.log(rho)


@dataclass(frozen=True)
class TrackingTimes:
    """The tracking time constant over a grid of the mass range.

    Attributes
    ----------
    masses_kg : tuple of float
        The masses.
    time_constants_s : tuple of float
        The tracking time constant at each.
    """

    masses_kg: tuple[float, ...]
    time_constants_s: tuple[float, ...]

    @property
    def worst_s(self) -> float:
        """The largest tracking time constant."""
        return max(self.time_constants_s)

    @property
    def worst_mass_kg(self) -> float:
        """Where it is."""
        return self.masses_kg[int(np.argmax(self.time_constants_s))]


def _grid(scenario: Scenario, masses: int) -> np.ndarray:
    lo, hi = scenario.controller.mass_range_kg
    return np.geomspace(lo, hi, masses) if hi > lo else np.array([lo])


def tracking_times(scenario: Scenario, masses: int = TRACKING_MASSES) -> TrackingTimes:
    """The tracking time constant at log-spaced masses of ``controller.mass_range_kg``, ends included.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    masses : int
        How many masses.

    Returns
    -------
    TrackingTimes
        The time constants.
    """
    grid = _grid(scenario, masses)
    with single_threaded_blas():
        values = tuple(tracking_time_constant_s(scenario, float(m)) for m in grid)
    return TrackingTimes(tuple(float(m) for m in grid), values)


@dataclass(frozen=True)
class TrackingSuggestion:
    """Gains that make the slave track within a target time, or the best the search found.

    Attributes
    ----------
    target_s : float
        The target tracking time constant.
    damping_key : str
        The damping's key (``K2`` or ``tracking_K2``).
    met : bool
        Whether gains meeting the target were found within the range (and the limit).
    K1, K2 : float
        The gains: the least forceful that meet the target, or else the fastest found.
    time_constant_s : float
        Their worst tracking time constant over the mass grid.
    force_N : float
        The PD force they ask for at an error of the reference's span moving at the master's peak
        speed, K1 span + K2 v_peak.
    k1_range, k2_range : tuple of float
        The range searched.
    actuator_limit_N : float or None
        The limit the force was held to, if any.
    verdict : str or None
        The interval analysis of the loop with these gains (``certified``, ``unstable``,
        ``inconclusive``); None when nothing met the target.
    proven : int
        Candidates whose proof was attempted.
    """

    target_s: float
    damping_key: str
    met: bool
    K1: float
    K2: float
    time_constant_s: float
    force_N: float
    k1_range: tuple[float, float]
    k2_range: tuple[float, float]
    actuator_limit_N: float | None
    verdict: str | None
    proven: int


def suggest_tracking_gains(
    scenario: Scenario,
    feedback: str,
    target_s: float,
    *,
    delays_ticks: tuple[int, int] = (0, 0),
    grid: int = DEFAULT_GRID,
    time_budget_s: float = 60.0,
) -> TrackingSuggestion:
    """The least forceful tracking gains whose tracking time constant is at most ``target_s``.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    feedback : str
        The variant to prove the loop with.
    target_s : float
        The target time constant, s.
    delays_ticks : tuple of int
        The constant link delays of the proof.
    grid : int
        The proof's initial grid of masses.
    time_budget_s : float
        Wall time for the search and the proofs together.

    Returns
    -------
    TrackingSuggestion
        The gains, their force and the verdict of the loop with them.
    """
    deadline = time.perf_counter() + time_budget_s
    ctrl = scenario.controller
    key, k2_now = damping(ctrl)
    limit = scenario.plant.slave_force_limit_N
    span, peak = master_response(scenario)
    heaviest = ctrl.mass_range_kg[1]
    k1_top = K1_FACTOR * ctrl.K1
    if limit is not None and span > 0:
        k1_top = max(min(k1_top, limit / span), ctrl.K1)  # the least stiffness the limit leaves, if any
    k1_values = np.geomspace(ctrl.K1, k1_top, SEARCH_POINTS) if k1_top > ctrl.K1 else np.array([ctrl.K1])
    k2_top = max(2.0 * math.sqrt(k1_values[-1] * heaviest), k2_now)
    if limit is not None and peak > 0:
        k2_top = max(min(k2_top, limit / peak), k2_now)
    k2_values = np.concatenate([[0.0], np.geomspace(k2_top / 1e3, k2_top, SEARCH_POINTS - 1)])
    masses = _grid(scenario, TRACKING_MASSES)
    candidates = []
    with single_threaded_blas():
        for k1 in k1_values:
            for k2 in k2_values:
                force = k1 * span + k2 * peak
                if (limit is not None and force > limit) or (candidates and time.perf_counter() > deadline):
                    continue
                gains = with_changes(scenario, K1=float(k1), **{key: float(k2)})
                slowest = max(tracking_time_constant_s(gains, float(m)) for m in masses)
                candidates.append((slowest, force, float(k1), float(k2)))
    ranges = (float(k1_values[0]), float(k1_values[-1])), (0.0, float(k2_top))
    meeting = sorted((c for c in candidates if c[0] <= target_s), key=lambda c: (c[1], c[2]))
    if not meeting:
        fastest = min(candidates, default=(math.inf, ctrl.K1 * span + k2_now * peak, ctrl.K1, k2_now))
        return TrackingSuggestion(target_s, key, False, fastest[2], fastest[3], fastest[0], fastest[1],
                                  *ranges, limit, None, 0)
    verdict, proven, chosen = None, 0, meeting[0]
    for candidate in meeting[:PROOF_ATTEMPTS]:
        left = deadline - time.perf_counter()
        if left <= 0:
            break
        gains = with_changes(scenario, K1=candidate[2], **{key: candidate[3]})
        proven += 1
        chosen = candidate
        verdict = analyse_interval(gains, feedback, grid=grid, delays_ticks=delays_ticks, lyapunov=False,
                                   time_budget_s=left).verdict
        if verdict == "certified":
            break
    return TrackingSuggestion(target_s, key, True, chosen[2], chosen[3], chosen[0], chosen[1], *ranges, limit,
                              verdict, proven)
