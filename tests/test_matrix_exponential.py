"""The matrix exponential against closed forms, its group identity, and the maps the loops build."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import common.exact_flow as exact_flow
import slave_station.sampled_drive as sampled_drive
from common.matrix_exponential import THETA_13, expm
from common.scenario_file import load_scenario
from master_station.core import MasterCore
from slave_station.core import SlaveCore

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
#: Angles (the rotation generator's norms) from tiny to far past the bound (several squarings).
NORMS = [1e-8, 1e-3, 0.5, THETA_13 * 0.999, THETA_13 * 1.001, 20.0, 300.0, 4000.0]


@pytest.mark.parametrize("angle", NORMS)
def test_a_rotation_generator_gives_the_rotation(angle: float) -> None:
    # exp([[0, t], [-t, 0]]) = [[cos t, sin t], [-sin t, cos t]]: unscaled, and with many squarings.
    got = expm(np.array([[0.0, angle], [-angle, 0.0]]))
    c, s = math.cos(angle), math.sin(angle)
    # Squaring a rotation k times multiplies its rounding by about 2^k: relative to the angle.
    assert np.allclose(got, [[c, s], [-s, c]], rtol=0, atol=1e-15 * max(1.0, angle))


@pytest.mark.parametrize(("mass_kg", "stiffness_N_per_m", "damping_N_s_per_m", "duration_s"),
                         [(1.0, 100.0, 2.0, 1e-3), (0.1, 5e4, 50.0, 1e-3), (2.0, 400.0, 1.0, 2.0),
                          (0.5, 1e6, 800.0, 0.05)])
def test_a_damped_oscillator_follows_its_closed_form(mass_kg: float, stiffness_N_per_m: float,
                                                      damping_N_s_per_m: float, duration_s: float) -> None:
    # x'' = -(k x + c v) / m, underdamped: x(t) = e^(-z w t) (x0 cos(wd t) + (v0 + z w x0) / wd sin(wd t)).
    w = math.sqrt(stiffness_N_per_m / mass_kg)
    z = damping_N_s_per_m / (2 * math.sqrt(stiffness_N_per_m * mass_kg))
    wd, t = w * math.sqrt(1 - z * z), duration_s
    a = np.array([[0.0, 1.0], [-stiffness_N_per_m / mass_kg, -damping_N_s_per_m / mass_kg]])
    decay = math.exp(-z * w * t)
    c, s = math.cos(wd * t), math.sin(wd * t)
    expected = decay * np.array([[c + z * w / wd * s, s / wd],
                                 [-w * w / wd * s, c - z * w / wd * s]])
    got = expm(a * t)
    assert np.allclose(got, expected, rtol=0, atol=1e-13 * np.abs(expected).max())


@pytest.mark.parametrize("decay_per_s", [1e3, 1e5, 1e8])
@pytest.mark.parametrize("lower", [False, True])
def test_a_stiff_triangular_loop_keeps_its_slow_entries_to_the_last_digit(decay_per_s: float,
                                                                          lower: bool) -> None:
    # x' = v, v' = -r v over 1 ms, as a joint braked by a high-gain loop: exp = [[1, (1 - e^-rh) / r],
    # [0, e^-rh]]. The fast decay needs many squarings, whose rounding must not reach the slow entries:
    # each is the closed form's to a few units of roundoff (and its transpose for the lower form).
    h = 1e-3
    a = np.array([[0.0, h], [0.0, -decay_per_s * h]])
    expected = np.array([[1.0, -math.expm1(-decay_per_s * h) / decay_per_s],
                         [0.0, math.exp(-decay_per_s * h)]])
    got = expm(a.T) if lower else expm(a)
    assert np.allclose(got.T if lower else got, expected, rtol=4e-16, atol=0)


@pytest.mark.parametrize("size", [2, 4, 8])
@pytest.mark.parametrize("scale", [1e-3, 1.0, 30.0])
def test_a_nilpotent_chain_gives_its_finite_series(size: int, scale: float) -> None:
    # A chain of integrators (what carries a cubic input): exp(h N) has h^k / k! on its k-th diagonal.
    chain = np.diag(np.full(size - 1, scale), 1)
    expected = sum(np.diag(np.full(size - k, scale**k / math.factorial(k)), k) for k in range(size))
    assert np.allclose(expm(chain), expected, rtol=1e-14, atol=0)


def test_a_diagonal_gives_the_exponential_of_each_entry() -> None:
    values = np.array([-4000.0, -50.0, -1.0, 0.0, 1e-9, 3.0])
    assert np.allclose(np.diag(expm(np.diag(values))), np.exp(values), rtol=1e-13, atol=0)
    assert expm(np.zeros((3, 3))).tolist() == np.eye(3).tolist()


@settings(max_examples=200, deadline=None)
@given(arrays(np.float64, (5, 5), elements=st.floats(-3.0, 3.0)))
def test_the_exponential_of_minus_a_is_the_inverse(a: np.ndarray) -> None:
    # exp(A) exp(-A) = I, at every norm up to 15 (the squarings included), to the rounding that the
    # product of two such matrices carries: a few units of roundoff times ||exp(A)|| ||exp(-A)||.
    forward, backward = expm(a), expm(-a)
    condition = np.abs(forward).sum(axis=0).max() * np.abs(backward).sum(axis=0).max()
    assert np.abs(forward @ backward - np.eye(5)).max() <= 1e-14 * condition


def test_the_maps_of_every_bundled_scenario_agree_with_scipy(monkeypatch) -> None:
    # Every generator the loops exponentiate (both stations, every mode and level, the sampled drive's),
    # against scipy's implementation of the refined method.
    generators: list[np.ndarray] = []

    def recorded(a: np.ndarray) -> np.ndarray:
        generators.extend(np.array(a).reshape(-1, *a.shape[-2:]))
        return expm(a)

    monkeypatch.setattr(exact_flow, "expm", recorded)
    monkeypatch.setattr(sampled_drive, "expm", recorded)
    for path in sorted(SCENARIOS.glob("*.toml")):
        scenario = load_scenario(path)
        MasterCore(scenario), SlaveCore(scenario)
    assert len(generators) > 1000
    for a in generators:
        reference = scipy.linalg.expm(a)
        assert np.abs(expm(a) - reference).max() <= 1e-13 * np.abs(reference).max()


@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.zeros(4), np.array([[1.0, np.nan], [0.0, 1.0]])])
def test_what_is_not_a_finite_square_matrix_is_refused(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"square matrix|finite"):
        expm(bad)


@pytest.mark.parametrize("bad", [np.diag([800.0, 0.0]), 1e12 * np.array([[1.0, 1.0], [-1.0, -1.0]])])
def test_an_exponential_that_overflows_is_refused_not_returned(bad: np.ndarray) -> None:
    # e^800 is past the largest double; the other's scaling powers overflow on the way.
    with np.errstate(all="ignore"), pytest.raises(ValueError, match="overflow"):
        expm(bad)
