"""Tests of the paper's certificate (Sec. 3.2.2); each assertion is an independently checked fact."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg

from scenarios.stability.paper import (
    Theorem1Result,
    Theorem2Result,
    exponential_coefficients,
    theorem1,
    theorem2,
)

# The paper's example (Sec. 4 and DESIGN.md section 2).
PAPER = {"mass_range_kg": (0.1, 10.0), "K1": 200.0, "K2": 1.0, "period_s": 0.01, "estimation_s": 0.005}
# Heavily damped, long phase 2, narrow mass range: e^P is strongly contractive, so even 3*alpha*E1 is.
# K2 = 12 keeps the eigenvalues of P real and distinct on the whole range (discriminant 144 - 120 m > 0).
CONTRACTIVE = {"mass_range_kg": (0.9, 1.1), "K1": 30.0, "K2": 12.0, "period_s": 1.01, "estimation_s": 0.01}


def p_matrix(m: float, K1: float, K2: float, period_s: float, estimation_s: float) -> np.ndarray:
    h = period_s - estimation_s
    return np.array([[0.0, 1.0], [-K1 / m, -K2 / m]]) * h


def closed_form_alpha_beta(p: np.ndarray) -> tuple[float, float]:
    # Lagrange-Sylvester for distinct eigenvalues: e^P = alpha I + beta P.
    l1, l2 = np.linalg.eigvals(p).astype(complex)
    assert abs(l1 - l2) > 1e-9, "closed form needs distinct eigenvalues"
    alpha = (l1 * np.exp(l2) - l2 * np.exp(l1)) / (l1 - l2)
    beta = (np.exp(l1) - np.exp(l2)) / (l1 - l2)
    assert abs(alpha.imag) < 1e-12 and abs(beta.imag) < 1e-12
    return float(alpha.real), float(beta.real)


def grid(case: dict, points: int) -> np.ndarray:
    lo, hi = case["mass_range_kg"]
    return np.linspace(lo, hi, points)


def params(case: dict) -> tuple[float, float, float, float]:
    return case["K1"], case["K2"], case["period_s"], case["estimation_s"]


def independent_vertices(case: dict, points: int) -> list[np.ndarray]:
    """Gamma_1..Gamma_8 (text under eq. 29) from closed-form alpha/beta extrema on the grid."""
    K1, K2, T, T0 = params(case)
    ab = np.array([closed_form_alpha_beta(p_matrix(m, K1, K2, T, T0)) for m in grid(case, points)])
    a_lo, a_hi = ab[:, 0].min(), ab[:, 0].max()
    b_lo, b_hi = ab[:, 1].min(), ab[:, 1].max()
    m_min, m_max = case["mass_range_kg"]
    g_lo, g_hi = 1.0 / m_max, 1.0 / m_min
    h = T - T0
    e1 = np.array([[1.0, T0], [0.0, 1.0]])
    u = np.array([[0.0, h], [0.0, 0.0]])
    low = np.array([[0.0, 0.0], [-K1 * h, -K2 * h]])
    return [
        3 * a_lo * e1,
        3 * a_hi * e1,
        3 * b_lo * u @ e1,
        3 * b_hi * u @ e1,
        3 * b_lo * g_lo * low @ e1,
        3 * b_lo * g_hi * low @ e1,
        3 * b_hi * g_lo * low @ e1,
        3 * b_hi * g_hi * low @ e1,
    ]


@pytest.fixture(scope="module")
def paper_t1() -> Theorem1Result:
    return theorem1(**PAPER)


@pytest.fixture(scope="module")
def paper_t2() -> Theorem2Result:
    return theorem2(**PAPER, mass_grid_points=401)


@pytest.fixture(scope="module")
def contractive_t2() -> Theorem2Result:
    return theorem2(**CONTRACTIVE, mass_grid_points=201)


# ---------------------------------------------------------------------------------------------------------
# Cayley-Hamilton coefficients
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [0.1, 0.37, 1.0, 4.2, 10.0])
def test_alpha_beta_match_closed_form_and_expm(m: float, paper_t1: Theorem1Result) -> None:
    K1, K2, T, T0 = params(PAPER)
    p = p_matrix(m, K1, K2, T, T0)
    alpha, beta = exponential_coefficients(m, K1, K2, T, T0, paper_t1.terms)
    alpha_cf, beta_cf = closed_form_alpha_beta(p)
    assert alpha == pytest.approx(alpha_cf, abs=1e-12)
    assert beta == pytest.approx(beta_cf, abs=1e-12)
    np.testing.assert_allclose(alpha * np.eye(2) + beta * p, scipy.linalg.expm(p), rtol=0, atol=1e-12)


def test_alpha_beta_truncation_is_partial_sum() -> None:
    # With N terms the coefficients must reproduce sum_{i<N} P^i / i! exactly (up to rounding).
    K1, K2, T, T0 = params(PAPER)
    m = 0.2
    p = p_matrix(m, K1, K2, T, T0)
    for n in (1, 2, 3, 7):
        partial = sum(np.linalg.matrix_power(p, i) / math.factorial(i) for i in range(n))
        alpha, beta = exponential_coefficients(m, K1, K2, T, T0, n)
        np.testing.assert_allclose(alpha * np.eye(2) + beta * p, partial, rtol=0, atol=1e-14)


# ---------------------------------------------------------------------------------------------------------
# Theorem 2 on the paper's example
# ---------------------------------------------------------------------------------------------------------


def test_paper_example_is_infeasible_and_names_offending_vertices(paper_t2: Theorem2Result) -> None:
    assert not paper_t2.feasible
    assert paper_t2.omega is None and paper_t2.varsigma is None
    radii = np.array(paper_t2.vertex_spectral_radii)
    offending = [f"Gamma_{i + 1}" for i in np.flatnonzero(radii >= 1.0)]
    assert offending, "the paper example must have vertices with spectral radius >= 1"
    for name in offending:
        assert name in paper_t2.reason
    for i in np.flatnonzero(radii < 1.0):
        assert f"Gamma_{i + 1} " not in paper_t2.reason
    assert "infeasible" in paper_t2.reason


def test_paper_example_ranges_match_closed_form(paper_t2: Theorem2Result) -> None:
    K1, K2, T, T0 = params(PAPER)
    ab = np.array([closed_form_alpha_beta(p_matrix(m, K1, K2, T, T0)) for m in grid(PAPER, 401)])
    assert paper_t2.alpha_range == pytest.approx((ab[:, 0].min(), ab[:, 0].max()), abs=1e-12)
    assert paper_t2.beta_range == pytest.approx((ab[:, 1].min(), ab[:, 1].max()), abs=1e-12)
    assert paper_t2.gamma_range == pytest.approx((1 / 10.0, 1 / 0.1), rel=1e-15)


def test_paper_example_vertex_spectral_radii(paper_t2: Theorem2Result) -> None:
    K1, K2, T, T0 = params(PAPER)
    h = T - T0
    a_lo, a_hi = paper_t2.alpha_range
    b_lo, b_hi = paper_t2.beta_range
    g_lo, g_hi = paper_t2.gamma_range
    # 3 alpha E1 is upper triangular with diagonal 3 alpha; U E1 is nilpotent; L E1 is lower triangular with
    # diagonal (0, -(K1 T0 + K2) h).
    lower_diag = (K1 * T0 + K2) * h
    expected = [
        3 * abs(a_lo),
        3 * abs(a_hi),
        0.0,
        0.0,
        3 * abs(b_lo) * g_lo * lower_diag,
        3 * abs(b_lo) * g_hi * lower_diag,
        3 * abs(b_hi) * g_lo * lower_diag,
        3 * abs(b_hi) * g_hi * lower_diag,
    ]
    np.testing.assert_allclose(paper_t2.vertex_spectral_radii, expected, rtol=1e-12, atol=1e-12)
    # The factor 3 pushes Gamma_1, Gamma_2 to about 3: alpha is close to 1 because e^P is close to I.
    assert paper_t2.vertex_spectral_radii[0] >= 1.0 and paper_t2.vertex_spectral_radii[1] >= 1.0
    for reported, independent in zip(paper_t2.vertices, independent_vertices(PAPER, 401), strict=True):
        np.testing.assert_allclose(reported, independent, rtol=0, atol=1e-11)


def test_vertices_contain_q_as_convex_combination(paper_t2: Theorem2Result) -> None:
    # Eq. (30): Q = e^P E1 = sum rho_i Gamma_i with rho_i >= 0 summing to 1, for every grid mass.
    K1, K2, T, T0 = params(PAPER)
    e1 = np.array([[1.0, T0], [0.0, 1.0]])
    a_lo, a_hi = paper_t2.alpha_range
    b_lo, b_hi = paper_t2.beta_range
    g_lo, g_hi = paper_t2.gamma_range
    for m in grid(PAPER, 401)[::40]:
        p = p_matrix(m, K1, K2, T, T0)
        alpha, beta = closed_form_alpha_beta(p)
        z1 = (a_hi - alpha) / (a_hi - a_lo)
        z2 = (b_hi - beta) / (b_hi - b_lo)
        z3 = (g_hi - 1.0 / m) / (g_hi - g_lo)
        rho = (
            np.array([z1, 1 - z1, z2, 1 - z2, z2 * z3, z2 * (1 - z3), (1 - z2) * z3, (1 - z2) * (1 - z3)]) / 3
        )
        assert np.all(rho >= -1e-12) and rho.sum() == pytest.approx(1.0, abs=1e-14)
        combo = sum(r * g for r, g in zip(rho, paper_t2.vertices, strict=True))
        np.testing.assert_allclose(combo, scipy.linalg.expm(p) @ e1, rtol=0, atol=1e-10)


def test_result_arrays_are_read_only(paper_t2: Theorem2Result) -> None:
    with pytest.raises(ValueError):
        paper_t2.vertices[0][0, 0] = 0.0


# ---------------------------------------------------------------------------------------------------------
# Theorem 2 on a constructed contractive case
# ---------------------------------------------------------------------------------------------------------


def test_contractive_case_is_certified(contractive_t2: Theorem2Result) -> None:
    r = contractive_t2
    assert r.feasible, r.reason
    assert r.omega is not None and r.varsigma is not None
    assert 0.0 < r.varsigma < 1.0
    omega = np.asarray(r.omega)
    np.testing.assert_array_equal(omega, omega.T)
    assert np.linalg.eigvalsh(omega)[0] > 0.0
    tol = 1e-9 * np.linalg.norm(omega, 2)
    for gamma in independent_vertices(CONTRACTIVE, 201):
        slack = (1.0 - r.varsigma) * omega - gamma.T @ omega @ gamma
        assert np.linalg.eigvalsh(slack)[0] >= -tol


def test_contractive_case_varsigma_respects_known_bounds(contractive_t2: Theorem2Result) -> None:
    vertices = independent_vertices(CONTRACTIVE, 201)
    radii = [max(abs(np.linalg.eigvals(g))) for g in vertices]
    norms = [np.linalg.norm(g, 2) for g in vertices]
    # Necessary condition of (36): rho(Gamma_i)^2 <= 1 - varsigma.
    assert contractive_t2.varsigma <= 1.0 - max(radii) ** 2 + 1e-12
    # Omega = I certifies varsigma = 1 - max ||Gamma_i||^2, so the largest feasible varsigma is at least that.
    assert contractive_t2.varsigma >= 1.0 - max(norms) ** 2
    # The closed form divides by l1 - l2, so it agrees with the series only to about 1e-11 here.
    np.testing.assert_allclose(contractive_t2.vertex_spectral_radii, radii, rtol=1e-10, atol=1e-14)


# ---------------------------------------------------------------------------------------------------------
# Theorem 1
# ---------------------------------------------------------------------------------------------------------


def check_terms_condition(theta: float, n: int) -> None:
    exact = Fraction(theta)
    # sqrt(theta^i) < i!  <=>  theta^i < (i!)^2, checked exactly far beyond N.
    for i in range(n, n + 400):
        assert exact**i < math.factorial(i) ** 2, i
    if n > 0:
        assert not exact ** (n - 1) < math.factorial(n - 1) ** 2, "N must be the smallest admissible"


def test_theorem1_paper_example(paper_t1: Theorem1Result) -> None:
    r = paper_t1
    K1, K2, T, T0 = params(PAPER)
    masses = grid(PAPER, 2001)
    lam = np.array([np.linalg.eigvalsh(p.T @ p)[-1] for p in (p_matrix(m, K1, K2, T, T0) for m in masses)])
    assert r.lambda_max == pytest.approx(lam.max(), rel=1e-12)
    assert r.worst_mass_kg == pytest.approx(masses[lam.argmax()], rel=1e-15)
    assert r.mu < 1.0
    assert r.mu == pytest.approx(math.sqrt(r.lambda_max / r.theta), rel=1e-15)
    check_terms_condition(r.theta, r.terms)
    assert r.bound == pytest.approx(r.mu**r.terms / (1 - r.mu), rel=1e-12)
    assert 0.0 <= r.true_tail_norm <= r.bound


def test_theorem1_lambda_max_at_an_endpoint() -> None:
    # ||U + L/m||_2 is convex in 1/m, so no interior mass may beat both endpoints.
    K1, K2, T, T0 = params(PAPER)
    ends = [np.linalg.norm(p_matrix(m, K1, K2, T, T0), 2) ** 2 for m in PAPER["mass_range_kg"]]
    r = theorem1(**PAPER, mass_grid_points=2)
    assert r.lambda_max == pytest.approx(max(ends), rel=1e-12)
    dense = theorem1(**PAPER, mass_grid_points=5001)
    assert dense.lambda_max == pytest.approx(r.lambda_max, rel=1e-12)


def test_theorem1_tail_equals_expm_minus_partial_sum() -> None:
    # A near-normal case where the tail is far above rounding, so expm(P) - S_N is a meaningful reference.
    case = {"mass_range_kg": (0.5, 2.0), "K1": 1.0, "K2": 3.0, "period_s": 1.5, "estimation_s": 0.5}
    r = theorem1(**case, mu=0.95, mass_grid_points=21)
    K1, K2, T, T0 = params(case)
    reference = 0.0
    for m in grid(case, 21):
        p = p_matrix(m, K1, K2, T, T0)
        partial = sum(np.linalg.matrix_power(p, i) / math.factorial(i) for i in range(r.terms))
        reference = max(reference, np.linalg.norm(scipy.linalg.expm(p) - partial, 2))
    assert reference > 1e-8
    assert r.true_tail_norm == pytest.approx(reference, rel=1e-6)
    assert r.true_tail_norm <= r.bound
    assert r.mu == pytest.approx(0.95, rel=1e-14)
    check_terms_condition(r.theta, r.terms)


@pytest.mark.parametrize("mu", [0.2, 0.5, 0.9, 0.99])
def test_theorem1_bound_holds_for_any_mu(mu: float) -> None:
    r = theorem1(**CONTRACTIVE, mu=mu, mass_grid_points=51)
    assert r.theta == pytest.approx(r.lambda_max / mu**2, rel=1e-14)
    assert r.true_tail_norm <= r.bound
    check_terms_condition(r.theta, r.terms)


def test_theorem1_theta_argument() -> None:
    base = theorem1(**PAPER, mass_grid_points=11)
    r = theorem1(**PAPER, theta=4.0 * base.lambda_max, mass_grid_points=11)
    assert r.mu == pytest.approx(0.5, rel=1e-14)
    assert r.terms == base.terms


def test_theorem2_uses_theorem1_terms_by_default(paper_t1: Theorem1Result) -> None:
    assert theorem2(**PAPER, mass_grid_points=2001).terms == paper_t1.terms
    assert theorem2(**PAPER, terms=7, mass_grid_points=11).terms == 7


# ---------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("func", [theorem1, theorem2])
@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"mass_range_kg": (0.0, 1.0)}, "positive"),
        ({"mass_range_kg": (-1.0, 1.0)}, "positive"),
        ({"mass_range_kg": (2.0, 1.0)}, "M_min must not exceed M_max"),
        ({"estimation_s": 0.01}, "T0"),
        ({"estimation_s": 0.02}, "T0"),
        ({"estimation_s": 0.0}, "T0"),
        ({"period_s": -0.01}, "period_s"),
        ({"K1": 0.0}, "K1"),
        ({"K2": -1.0}, "K2"),
        ({"mass_grid_points": 1}, "mass_grid_points"),
    ],
)
def test_bad_input_raises(func, changes: dict, message: str) -> None:
    kwargs = {**PAPER, **changes}
    with pytest.raises(ValueError, match=message):
        func(**kwargs)


@pytest.mark.parametrize("mu", [1.0, 1.5, 0.0, -0.3])
def test_bad_mu_raises(mu: float) -> None:
    with pytest.raises(ValueError, match="mu"):
        theorem1(**PAPER, mu=mu)


def test_theta_not_above_lambda_max_raises() -> None:
    lam = theorem1(**PAPER, mass_grid_points=11).lambda_max
    with pytest.raises(ValueError, match=r"mu .* >= 1"):
        theorem1(**PAPER, theta=lam, mass_grid_points=11)
    with pytest.raises(ValueError, match="theta"):
        theorem1(**PAPER, theta=-1.0)
    with pytest.raises(ValueError, match="not both"):
        theorem1(**PAPER, mu=0.5, theta=4 * lam)


def test_bad_terms_raises() -> None:
    with pytest.raises(ValueError, match="terms"):
        theorem2(**PAPER, terms=0)
