"""The paper's stability certificate for the sampled tracking-error dynamics (Sec. 3.2.2, eqs. 11-43).

This module implements Theorem 1 (truncation bound for the series of ``e^P``) and Theorem 2 (common
quadratic Lyapunov function over the eight vertex matrices ``Gamma_i``) exactly as the paper states them,
including the factor 3 in the vertices. It is a pure library: floats in, frozen dataclasses out, no I/O.

Notation (paper): ``h = T - T0``, ``A2 = [[0, 1], [-K1/m, -K2/m]]``, ``P = A2 h = U + L/m`` (eqs. 19-20),
``E1 = e^{A1 T0} = [[1, T0], [0, 1]]`` (eq. 15) and ``Q = e^P E1`` (eq. 14). Cayley-Hamilton gives
``P^i = a_i I + b_i P`` (eq. 16), so ``e^P = alpha(m) I + beta(m) P`` with ``alpha = sum a_i/i!`` and
``beta = sum b_i/i!`` (eq. 18).

For the paper's own example (m in [0.1, 10] kg, K1 = 200, K2 = 1, T = 0.01, T0 = 0.005) Theorem 2 is
infeasible: ``Gamma_1 = 3 alpha_low E1`` and ``Gamma_2 = 3 alpha_high E1`` have spectral radius close to 3,
and (36) requires every vertex to have spectral radius below one. `theorem2` reports that rather than
"fixing" the factor 3; a sharper analysis belongs elsewhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

__all__ = [
    "DEFAULT_MU",
    "Theorem1Result",
    "Theorem2Result",
    "exponential_coefficients",
    "mass_grid",
    "theorem1",
    "theorem2",
]

#: Default geometric rate of Theorem 1. With mu = 1/2 the bound mu^N / (1 - mu) is 2^(1 - N), which for the
#: paper's example is already below double-precision resolution at the smallest admissible N.
DEFAULT_MU: float = 0.5

# Vertex labels in the order of the paper's definitions under eq. (29).
_VERTEX_NAMES: tuple[str, ...] = tuple(f"Gamma_{i}" for i in range(1, 9))

# The SDP asks for (1 - varsigma) Omega - Gamma^T Omega Gamma >= _LMI_MARGIN * I with Omega >= I, so that a
# solution accurate to solver tolerance still satisfies (36) exactly when re-checked with numpy.
_LMI_MARGIN: float = 1e-7
# Relative tolerance of the independent numpy check (relative to ||Omega||_2).
_VERIFY_RTOL: float = 1e-9
# Bisection on varsigma stops when the bracket is this fraction of the admissible interval.
_VARSIGMA_RTOL: float = 1e-3
_MAX_BISECTIONS: int = 30


@dataclass(frozen=True)
class Theorem1Result:
    """Outcome of Theorem 1 (eqs. 31-35) on a mass grid.

    Attributes
    ----------
    lambda_max : float
        Max over the mass grid of the largest eigenvalue of ``P^T P`` (eq. 31).
    theta : float
        The scalar vartheta used.
    mu : float
        ``sqrt(lambda_max / theta)``; always < 1.
    terms : int
        N, the smallest integer with ``sqrt(theta^i) < i!`` for all ``i >= N``.
    bound : float
        ``mu^N / (1 - mu)`` (eq. 32).
    true_tail_norm : float
        Max over the mass grid of ``|| sum_{i>=N} P^i / i! ||_2``.
    worst_mass_kg : float
        Mass at which ``lambda_max`` is attained.
    """

    lambda_max: float
    theta: float
    mu: float
    terms: int
    bound: float
    true_tail_norm: float
    worst_mass_kg: float


@dataclass(frozen=True)
class Theorem2Result:
    """Outcome of Theorem 2 (LMIs 36) for the eight vertex matrices.

    Attributes
    ----------
    feasible : bool
        True only if a solver found ``(Omega, varsigma)`` and the independent numpy check of (36) passed.
    terms : int
        N used to truncate the alpha/beta series.
    alpha_range : tuple of float
        ``(alpha_low, alpha_high)``, eqs. (22)-(23), extrema on the mass grid.
    beta_range : tuple of float
        ``(beta_low, beta_high)``, eqs. (24)-(25), extrema on the mass grid.
    gamma_range : tuple of float
        ``(1 / M_max, 1 / M_min)`` in 1/kg.
    vertices : tuple of numpy.ndarray
        ``Gamma_1 .. Gamma_8`` as defined under eq. (29), factor 3 included (read-only arrays).
    vertex_spectral_radii : tuple of float
        Spectral radius of each vertex.
    omega : numpy.ndarray or None
        The certificate ``Omega`` (read-only) when feasible.
    varsigma : float or None
        The largest ``varsigma`` found feasible by bisection, when feasible.
    reason : str
        Why (36) is infeasible, or what was certified.
    solver : str
        Solver that produced the answer, or ``"none"`` when no solver was needed.
    """

    feasible: bool
    terms: int
    alpha_range: tuple[float, float]
    beta_range: tuple[float, float]
    gamma_range: tuple[float, float]
    vertices: tuple[np.ndarray, ...]
    vertex_spectral_radii: tuple[float, ...]
    omega: np.ndarray | None
    varsigma: float | None
    reason: str
    solver: str


# ---------------------------------------------------------------------------------------------------------
# Validation and shared building blocks
# ---------------------------------------------------------------------------------------------------------


def _validate(
    mass_range_kg: tuple[float, float],
    K1: float,
    K2: float,
    period_s: float,
    estimation_s: float,
    mass_grid_points: int,
) -> tuple[float, float]:
    try:
        m_min, m_max = (float(v) for v in mass_range_kg)
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"mass_range_kg must be a pair of numbers (M_min, M_max), got {mass_range_kg!r}"
        ) from exc
    values = {
        "M_min": m_min,
        "M_max": m_max,
        "K1": K1,
        "K2": K2,
        "period_s": period_s,
        "estimation_s": estimation_s,
    }
    for name, value in values.items():
        if not math.isfinite(float(value)):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if m_min <= 0.0 or m_max <= 0.0:
        raise ValueError(f"masses must be positive, got mass_range_kg = ({m_min}, {m_max})")
    if m_min > m_max:
        raise ValueError(f"M_min must not exceed M_max, got mass_range_kg = ({m_min}, {m_max})")
    if K1 <= 0.0:
        raise ValueError(f"K1 must be positive (a stiffness in N/m), got {K1}")
    if K2 < 0.0:
        raise ValueError(f"K2 must be non-negative (a damping in N*s/m), got {K2}")
    if period_s <= 0.0:
        raise ValueError(f"period_s (T) must be positive, got {period_s}")
    # The paper takes T0 positive (Sec. 3.2.1) and phase 2 of length T - T0 > 0.
    if not 0.0 < estimation_s < period_s:
        raise ValueError(
            f"need 0 < estimation_s (T0) < period_s (T), got T0 = {estimation_s}, T = {period_s}"
        )
    if isinstance(mass_grid_points, bool) or not isinstance(mass_grid_points, (int, np.integer)):
        raise ValueError(f"mass_grid_points must be an integer, got {mass_grid_points!r}")
    if mass_grid_points < 2:
        raise ValueError(f"mass_grid_points must be at least 2 (both endpoints), got {mass_grid_points}")
    return m_min, m_max


def mass_grid(mass_range_kg: tuple[float, float], points: int) -> np.ndarray:
    """Return the mass grid on which all extrema over ``m`` are taken.

    Parameters
    ----------
    mass_range_kg : tuple of float
        ``(M_min, M_max)`` in kg, ``0 < M_min <= M_max``.
    points : int
        Number of grid points (>= 2).

    Returns
    -------
    numpy.ndarray
        ``numpy.linspace(M_min, M_max, points)``: uniform, both endpoints included exactly.
    """
    m_min, m_max = float(mass_range_kg[0]), float(mass_range_kg[1])
    grid = np.linspace(m_min, m_max, int(points))
    # linspace can round the last point; the endpoints matter because lambda_max is attained there.
    grid[0], grid[-1] = m_min, m_max
    return grid


def _p_matrices(
    masses_kg: np.ndarray, K1: float, K2: float, period_s: float, estimation_s: float
) -> np.ndarray:
    h = period_s - estimation_s
    p = np.zeros((masses_kg.size, 2, 2))
    p[:, 0, 1] = h
    p[:, 1, 0] = -K1 * h / masses_kg
    p[:, 1, 1] = -K2 * h / masses_kg
    return p


def _series_coefficients(trace: np.ndarray, det: np.ndarray, terms: int) -> tuple[np.ndarray, np.ndarray]:
    """Return the truncated ``alpha = sum_{i<N} a_i/i!`` and ``beta = sum_{i<N} b_i/i!`` (eqs. 16-18).

    Cayley-Hamilton for a 2x2 matrix, ``P^2 = tr(P) P - det(P) I``, gives ``P^{i+1} = a_i P + b_i P^2``,
    i.e. ``a_{i+1} = -det b_i`` and ``b_{i+1} = a_i + tr b_i`` with ``a_0 = 1, b_0 = 0``. The recurrence is
    carried on ``a_i/i!`` and ``b_i/i!`` directly so that neither ``a_i`` nor ``i!`` can overflow.
    """
    a_scaled = np.ones_like(trace)
    b_scaled = np.zeros_like(trace)
    alpha = np.zeros_like(trace)
    beta = np.zeros_like(trace)
    for i in range(terms):
        alpha += a_scaled
        beta += b_scaled
        a_scaled, b_scaled = -det * b_scaled / (i + 1), (a_scaled + trace * b_scaled) / (i + 1)
    return alpha, beta


def exponential_coefficients(
    mass_kg: float, K1: float, K2: float, period_s: float, estimation_s: float, terms: int
) -> tuple[float, float]:
    """Return the truncated Cayley-Hamilton coefficients of ``e^P`` for one mass.

    Parameters
    ----------
    mass_kg : float
        Mass m in kg (> 0).
    K1, K2 : float
        Phase-2 stiffness (N/m) and damping (N*s/m).
    period_s, estimation_s : float
        Cycle period T and estimation phase T0, in s.
    terms : int
        N; the series are summed over ``i = 0 .. N-1``.

    Returns
    -------
    tuple of float
        ``(alpha, beta)`` with ``e^P ~= alpha I + beta P``, computed by the recurrence from the characteristic
        polynomial of ``P = A2 (T - T0)``, not from a matrix exponential.
    """
    _validate((mass_kg, mass_kg), K1, K2, period_s, estimation_s, 2)
    _check_terms(terms)
    h = period_s - estimation_s
    trace = np.array([-K2 * h / mass_kg])
    det = np.array([K1 * h * h / mass_kg])
    alpha, beta = _series_coefficients(trace, det, int(terms))
    return float(alpha[0]), float(beta[0])


def _check_terms(terms: int) -> None:
    if isinstance(terms, bool) or not isinstance(terms, (int, np.integer)) or terms < 1:
        raise ValueError(f"terms must be a positive integer, got {terms!r}")


# ---------------------------------------------------------------------------------------------------------
# Theorem 1
# ---------------------------------------------------------------------------------------------------------


def _root_factorial_holds(theta: float, i: int) -> bool:
    # sqrt(theta^i) < i!  <=>  theta^i < (i!)^2; exact rational arithmetic, since theta is a binary float.
    return Fraction(theta) ** i < math.factorial(i) ** 2


def _smallest_terms(theta: float) -> int:
    """Smallest N with ``sqrt(theta^i) < i!`` for every ``i >= N``.

    With ``r_i = sqrt(theta)^i / i!`` the ratio ``r_{i+1}/r_i = sqrt(theta)/(i+1)`` shows that ``r`` rises
    while ``i + 1 < sqrt(theta)`` and falls afterwards, and ``r_0 = 1``. Hence ``{i : r_i >= 1}`` is
    ``{0, ..., N-1}`` and N is the first index with ``r_N < 1``; once ``theta <= (N+1)^2`` every later
    ratio is <= 1, so ``r_i <= r_N < 1`` for all ``i >= N``. The search runs in floating-point logarithms and
    the result is then confirmed (and corrected by one if rounding misled it) in exact arithmetic.
    """
    half_log = 0.5 * math.log(theta)
    n = 0
    while not (n * half_log < math.lgamma(n + 1) and (n + 1) ** 2 >= theta):
        n += 1
    while n > 0 and _root_factorial_holds(theta, n - 1):
        n -= 1
    while not _root_factorial_holds(theta, n):
        n += 1
    # The "for all i >= N" part: the monotone decrease of r_i beyond N needs theta <= (N+1)^2, exactly.
    if not Fraction(theta) <= (n + 1) ** 2:
        raise RuntimeError(f"internal error: N = {n} does not satisfy theta <= (N+1)^2 for theta = {theta}")
    return n


def _tail_norms(p: np.ndarray, terms: int) -> np.ndarray:
    """``|| sum_{i>=N} P^i/i! ||_2`` for each matrix in the batch ``p``.

    ``expm(P) - sum_{i<N} P^i/i!`` would be dominated by rounding (about eps * ||e^P||) whenever the tail is
    smaller than that, which is the usual case. The tail series is summed directly instead, with terms
    ``T_i = T_{i-1} P / i``: each term carries a rounding error relative to its own size, and summation stops
    once the rigorous remainder ``||T_K|| q / (1 - q)``, ``q = ||P|| / (K+1) < 1``, is negligible.
    """
    n = p.shape[0]
    p_norm = np.linalg.norm(p, ord=2, axis=(1, 2))
    term = np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    for i in range(1, terms + 1):
        term = term @ p / i
    tail = np.zeros_like(term)
    k = terms
    max_k = terms + 100_000
    while True:
        tail += term
        term_norm = np.linalg.norm(term, ord=2, axis=(1, 2))
        q = p_norm / (k + 1)
        tail_norm = np.linalg.norm(tail, ord=2, axis=(1, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            remainder = np.where(q < 1.0, term_norm * q / (1.0 - q), np.inf)
        done = (term_norm == 0.0) | (remainder <= 1e-17 * tail_norm)
        if np.all(done):
            return tail_norm
        if k >= max_k:
            raise RuntimeError("tail series of e^P did not converge")
        k += 1
        term = term @ p / k


def theorem1(
    mass_range_kg: tuple[float, float],
    K1: float,
    K2: float,
    period_s: float,
    estimation_s: float,
    *,
    mu: float | None = None,
    theta: float | None = None,
    mass_grid_points: int = 2001,
) -> Theorem1Result:
    """Apply Theorem 1: bound the truncation error of the series of ``e^P`` (eqs. 31-35).

    Parameters
    ----------
    mass_range_kg : tuple of float
        ``(M_min, M_max)`` in kg, ``0 < M_min <= M_max``.
    K1, K2 : float
        Phase-2 stiffness (N/m, > 0) and damping (N*s/m, >= 0).
    period_s, estimation_s : float
        Cycle period T and estimation phase T0 in s, ``0 < T0 < T``.
    mu : float, optional
        Desired rate ``mu`` in (0, 1); sets ``theta = lambda_max / mu^2``. Default `DEFAULT_MU` when neither
        `mu` nor `theta` is given.
    theta : float, optional
        The paper's vartheta; must exceed ``lambda_max`` so that ``mu < 1``. Give `mu` or `theta`, not both.
    mass_grid_points : int, optional
        Points of the uniform mass grid (both endpoints included).

    Returns
    -------
    Theorem1Result
        ``lambda_max`` (eq. 31), ``theta``, ``mu``, the smallest admissible ``N``, the bound (eq. 32), the
        actual worst tail norm on the grid and the mass where ``lambda_max`` is attained.

    Raises
    ------
    ValueError
        On non-positive or reversed masses, ``T0 >= T``, ``mu`` outside (0, 1), ``theta <= lambda_max``
        (i.e. ``mu >= 1``), or both `mu` and `theta` given.

    Notes
    -----
    ``lambda_max`` is the max over the grid, but here that is also the max over the whole interval:
    ``||P||_2 = ||U + L/m||_2`` is a convex function of ``1/m``, so its maximum is at ``M_min`` or ``M_max``,
    both of which are grid points. ``true_tail_norm`` is the max over the grid only.

    N is the smallest integer with ``sqrt(theta^i) < i!`` for all ``i >= N``. "For all i" is verified, not
    sampled: ``sqrt(theta)^i / i!`` starts at 1 and is unimodal, so after its first value below 1 (checked in
    exact rational arithmetic) and ``theta <= (N+1)^2`` (also exact) it only decreases.
    """
    m_min, m_max = _validate(mass_range_kg, K1, K2, period_s, estimation_s, mass_grid_points)
    if mu is not None and theta is not None:
        raise ValueError("give either mu or theta, not both (they determine each other via lambda_max)")
    if mu is not None and not (math.isfinite(mu) and 0.0 < mu < 1.0):
        raise ValueError(f"mu must lie in (0, 1) for the geometric series of Theorem 1 to converge, got {mu}")
    if theta is not None and not (math.isfinite(theta) and theta > 0.0):
        raise ValueError(f"theta must be a positive finite number, got {theta}")

    masses = mass_grid((m_min, m_max), mass_grid_points)
    p = _p_matrices(masses, K1, K2, period_s, estimation_s)
    largest_eig = np.linalg.eigvalsh(np.swapaxes(p, 1, 2) @ p)[:, -1]
    worst = int(np.argmax(largest_eig))
    lambda_max = float(largest_eig[worst])

    if theta is None:
        theta = lambda_max / (DEFAULT_MU if mu is None else mu) ** 2
    mu_used = math.sqrt(lambda_max / theta)
    if not mu_used < 1.0:
        raise ValueError(
            f"mu = sqrt(lambda_max / theta) = {mu_used:.6g} >= 1 (lambda_max = {lambda_max:.6g}, "
            f"theta = {theta:.6g}); Theorem 1 needs theta > lambda_max"
        )
    terms = _smallest_terms(theta)
    bound = mu_used**terms / (1.0 - mu_used)
    true_tail = float(np.max(_tail_norms(p, terms)))
    return Theorem1Result(
        lambda_max=lambda_max,
        theta=float(theta),
        mu=mu_used,
        terms=terms,
        bound=bound,
        true_tail_norm=true_tail,
        worst_mass_kg=float(masses[worst]),
    )


# ---------------------------------------------------------------------------------------------------------
# Theorem 2
# ---------------------------------------------------------------------------------------------------------


def _vertices(
    alpha_range: tuple[float, float],
    beta_range: tuple[float, float],
    gamma_range: tuple[float, float],
    K1: float,
    K2: float,
    period_s: float,
    estimation_s: float,
) -> tuple[np.ndarray, ...]:
    h = period_s - estimation_s
    e1 = np.array([[1.0, estimation_s], [0.0, 1.0]])  # eq. (15)
    u = np.array([[0.0, h], [0.0, 0.0]])  # eq. (19)
    low_rank = np.array([[0.0, 0.0], [-K1 * h, -K2 * h]])  # L, eq. (20)
    a_lo, a_hi = alpha_range
    b_lo, b_hi = beta_range
    g_lo, g_hi = gamma_range
    # The factor 3 is the paper's: it pairs with rho_i = zeta/3 so that the rho_i sum to one (eq. 30).
    vertices = (
        3.0 * a_lo * e1,
        3.0 * a_hi * e1,
        3.0 * b_lo * u @ e1,
        3.0 * b_hi * u @ e1,
        3.0 * b_lo * g_lo * low_rank @ e1,
        3.0 * b_lo * g_hi * low_rank @ e1,
        3.0 * b_hi * g_lo * low_rank @ e1,
        3.0 * b_hi * g_hi * low_rank @ e1,
    )
    for vertex in vertices:
        vertex.setflags(write=False)
    return vertices


def _lmi_slack(omega: np.ndarray, vertex: np.ndarray, varsigma: float) -> np.ndarray:
    # Eigenvalues of (1 - varsigma) Omega - Gamma^T Omega Gamma; (36) holds iff all are >= 0.
    slack = (1.0 - varsigma) * omega - vertex.T @ omega @ vertex
    return np.linalg.eigvalsh(0.5 * (slack + slack.T))


def _verify(omega: np.ndarray, vertices: tuple[np.ndarray, ...], varsigma: float) -> bool:
    if not np.all(np.isfinite(omega)):
        return False
    if not np.allclose(omega, omega.T, rtol=0.0, atol=1e-12 * np.abs(omega).max()):
        return False
    if not np.linalg.eigvalsh(omega)[0] > 0.0:
        return False
    tol = _VERIFY_RTOL * np.linalg.norm(omega, ord=2)
    return all(_lmi_slack(omega, vertex, varsigma)[0] >= -tol for vertex in vertices)


def _solve_lmis(vertices: tuple[np.ndarray, ...], varsigma: float) -> tuple[np.ndarray | None, str]:
    """One SDP feasibility problem of (36) at fixed varsigma; returns a numpy-verified Omega or None."""
    import cvxpy as cp

    omega = cp.Variable((2, 2), symmetric=True)
    eye = np.eye(2)
    constraints = [omega >> eye]  # (36) is homogeneous in Omega, so Omega > 0 may be normalised to Omega >= I
    for vertex in vertices:
        slack = (1.0 - varsigma) * omega - vertex.T @ omega @ vertex
        # cvxpy cannot see that the expression is symmetric; symmetrising it changes nothing mathematically.
        constraints.append(0.5 * (slack + slack.T) >> _LMI_MARGIN * eye)
    problem = cp.Problem(cp.Minimize(cp.trace(omega)), constraints)

    attempts: list[tuple[str, dict[str, float | int]]] = [("CLARABEL", {})]
    attempts.append(("SCS", {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iters": 200_000}))
    installed = set(cp.installed_solvers())
    statuses: list[str] = []
    for name, options in attempts:
        if name not in installed:
            statuses.append(f"{name}: not installed")
            continue
        try:
            problem.solve(solver=name, **options)
        except cp.error.SolverError as exc:
            statuses.append(f"{name}: error ({exc})")
            continue
        statuses.append(f"{name}: {problem.status}")
        if problem.status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE) and name == "CLARABEL":
            # An interior-point infeasibility certificate is trustworthy; SCS would not overturn it.
            return None, "; ".join(statuses)
        if problem.status in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) and omega.value is not None:
            candidate = np.array(omega.value, dtype=float)
            candidate = 0.5 * (candidate + candidate.T)
            if _verify(candidate, vertices, varsigma):
                return candidate, f"{name} via cvxpy {cp.__version__}"
            statuses[-1] += " but failed the numpy check of (36)"
    return None, "; ".join(statuses)


def _spectral_radius(matrix: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def theorem2(
    mass_range_kg: tuple[float, float],
    K1: float,
    K2: float,
    period_s: float,
    estimation_s: float,
    *,
    terms: int | None = None,
    mass_grid_points: int = 2001,
) -> Theorem2Result:
    """Apply Theorem 2: search a common quadratic Lyapunov function for the vertices ``Gamma_i`` (eq. 36).

    Parameters
    ----------
    mass_range_kg : tuple of float
        ``(M_min, M_max)`` in kg, ``0 < M_min <= M_max``.
    K1, K2 : float
        Phase-2 stiffness (N/m, > 0) and damping (N*s/m, >= 0).
    period_s, estimation_s : float
        Cycle period T and estimation phase T0 in s, ``0 < T0 < T``.
    terms : int, optional
        N, the number of series terms for alpha and beta. Default: N from `theorem1` with `DEFAULT_MU`.
    mass_grid_points : int, optional
        Points of the uniform mass grid (both endpoints included).

    Returns
    -------
    Theorem2Result
        Ranges, vertices, their spectral radii and, when feasible, ``(Omega, varsigma)``.

    Raises
    ------
    ValueError
        On invalid masses, gains, times, grid size or `terms`.

    Notes
    -----
    ``alpha_low/high`` and ``beta_low/high`` (eqs. 22-25) are the min/max of the truncated series over the
    uniform mass grid, not over the continuum; off-grid extrema are not searched.

    The vertices are the truncated ``Gamma_i`` (the paper's Remark after Theorem 2 does the same); they
    over-approximate ``Q = e^P E1`` in the sense of eq. (30): ``Q`` is a convex combination of them.

    (36) with ``Omega > 0`` implies ``|lambda|^2 <= 1 - varsigma < 1`` for every eigenvalue ``lambda`` of
    every ``Gamma_i`` (apply it to an eigenvector). If any vertex has spectral radius >= 1 the LMIs are
    therefore infeasible for every varsigma and no solver is called. Otherwise (36) is bilinear in
    ``(Omega, varsigma)`` but, for fixed varsigma, an SDP in Omega (normalised ``Omega >= I``), and
    feasibility is monotone in varsigma; varsigma is bisected on ``(0, 1 - max rho(Gamma_i)^2)`` for the
    largest feasible value. An SDP answer only counts once its Omega passes an independent eigenvalue check
    of (36).
    """
    m_min, m_max = _validate(mass_range_kg, K1, K2, period_s, estimation_s, mass_grid_points)
    truncation_note = ""
    if terms is None:
        t1 = theorem1((m_min, m_max), K1, K2, period_s, estimation_s, mass_grid_points=mass_grid_points)
        terms = t1.terms
        truncation_note = f"; Theorem 1 bounds the truncation error of e^P by {t1.bound:.3g}"
    _check_terms(terms)
    terms = int(terms)

    masses = mass_grid((m_min, m_max), mass_grid_points)
    h = period_s - estimation_s
    alpha, beta = _series_coefficients(-K2 * h / masses, K1 * h * h / masses, terms)
    alpha_range = (float(alpha.min()), float(alpha.max()))
    beta_range = (float(beta.min()), float(beta.max()))
    gamma_range = (1.0 / m_max, 1.0 / m_min)
    vertices = _vertices(alpha_range, beta_range, gamma_range, K1, K2, period_s, estimation_s)
    radii = tuple(_spectral_radius(v) for v in vertices)
    header = f"N = {terms} series terms{truncation_note}"

    def result(
        feasible: bool, omega: np.ndarray | None, varsigma: float | None, reason: str, solver: str
    ) -> Theorem2Result:
        if omega is not None:
            omega.setflags(write=False)
        return Theorem2Result(
            feasible=feasible,
            terms=terms,
            alpha_range=alpha_range,
            beta_range=beta_range,
            gamma_range=gamma_range,
            vertices=vertices,
            vertex_spectral_radii=radii,
            omega=omega,
            varsigma=varsigma,
            reason=f"{reason} ({header})",
            solver=solver,
        )

    offending = [(name, r) for name, r in zip(_VERTEX_NAMES, radii, strict=True) if r >= 1.0]
    if offending:
        listed = ", ".join(f"{name} (spectral radius {r:.6g})" for name, r in offending)
        reason = (
            f"LMIs (36) are infeasible for every varsigma in (0, 1): they imply spectral radius(Gamma_i) <= "
            f"sqrt(1 - varsigma) < 1 for every vertex, but {listed} violate this"
        )
        if radii[0] >= 1.0 or radii[1] >= 1.0:
            # Say where the excess comes from, so nobody mistakes it for a solver failure.
            reason += (
                "; Gamma_1,2 = 3 alpha E1 are triangular with spectral radius 3|alpha|, so the paper's "
                "factor 3 excludes every case with |alpha| >= 1/3"
            )
        return result(False, None, None, reason, "none")

    upper = 1.0 - max(radii) ** 2
    # Start well inside the admissible interval: the paper's remark asks for varsigma bounded away from 0.
    lo = upper * 1e-3
    omega, status = _solve_lmis(vertices, lo)
    if omega is None:
        reason = (
            f"no Omega satisfies (36) even for varsigma = {lo:.3g} (necessary condition holds: all "
            f"spectral radii < 1, so varsigma <= {upper:.6g} is not excluded a priori); solver: {status}"
        )
        return result(False, None, None, reason, status)
    best, best_solver = omega, status
    hi = upper
    for _ in range(_MAX_BISECTIONS):
        if hi - lo <= _VARSIGMA_RTOL * upper:
            break
        mid = 0.5 * (lo + hi)
        omega, status = _solve_lmis(vertices, mid)
        if omega is None:
            hi = mid
        else:
            lo, best, best_solver = mid, omega, status
    reason = (
        f"certified: Omega (numpy-verified) satisfies (36) for all eight vertices with varsigma = {lo:.6g}; "
        f"varsigma cannot exceed 1 - max rho(Gamma_i)^2 = {upper:.6g}"
    )
    return result(True, best, lo, reason, best_solver)
