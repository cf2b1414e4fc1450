"""``teleop-scenario certify``: the paper's certificate, the sharper one, exit codes, JSON, report."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from scenarios.cli import main
from tests.conftest import PAPER

DOCS = Path(__file__).resolve().parents[1] / "docs" / "stability.md"

#: A configuration for which Theorem 2 holds: heavily damped, a long phase 2, a narrow mass range, so that
#: e^P is strongly contractive and even 3 alpha E1 is (100 ms ticks keep the period at 11 ticks).
FEASIBLE = [
    "--set", "timing.rate_hz=10", "--set", "controller.period_s=1.1", "--set", "controller.estimation_s=0.1",
    "--set", "controller.K1=30", "--set", "controller.K2=12", "--set", "controller.mass_range_kg=[0.9, 1.1]",
    "--set", "duration_s=5",
]


def closed_form_alpha_beta(m: float, K1: float, K2: float, h: float) -> tuple[float, float]:
    """e^P = alpha I + beta P, P = [[0, 1], [-K1/m, -K2/m]] h (Lagrange-Sylvester, distinct eigenvalues)."""
    p = np.array([[0.0, 1.0], [-K1 / m, -K2 / m]]) * h
    l1, l2 = np.linalg.eigvals(p).astype(complex)
    alpha = (l1 * np.exp(l2) - l2 * np.exp(l1)) / (l1 - l2)
    beta = (np.exp(l1) - np.exp(l2)) / (l1 - l2)
    return float(alpha.real), float(beta.real)


def test_paper_example(tmp_path) -> None:
    # One run of the whole command (about 11 s of CPU) serves every check of the paper's example; a
    # module fixture would run once per xdist worker.
    out = tmp_path / "paper.json"
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(["certify", str(PAPER), "--json", str(out)])
    doc, text = json.loads(out.read_text()), buffer.getvalue()

    # The paper's LMIs are infeasible, and the vertex spectral radii say why: Gamma_1,2 = 3 alpha E1 are
    # triangular with diagonal 3 alpha, so their spectral radius is 3 |alpha| at the extremes of alpha over
    # the masses, close to 3 because e^P is close to I over a 5 ms phase 2.
    t2 = doc["paper"]["theorem2"]
    assert t2["feasible"] is False and t2["omega"] is None
    radii = t2["vertex_spectral_radii"]
    assert len(radii) == 8
    h = 0.01 - 0.005
    alphas = [closed_form_alpha_beta(m, 200.0, 1.0, h)[0] for m in np.geomspace(0.1, 10.0, 401)]
    assert radii[0] == pytest.approx(3 * min(alphas), rel=1e-6)
    assert radii[1] == pytest.approx(3 * max(alphas), rel=1e-6)
    assert radii[0] > 1.0 and radii[1] > 1.0
    assert "INFEASIBLE" in text and f"Gamma_1 {radii[0]:.4g}" in text
    # Theorem 1 as the paper states it, and the true tail beside it.
    t1 = doc["paper"]["theorem1"]
    assert t1["bound"] == pytest.approx(t1["mu"] ** t1["terms_N"] / (1 - t1["mu"]))
    assert t1["true_tail_norm"] <= t1["bound"]

    # The sharper analysis certifies the loop that runs: exit 0.
    assert code == 0 and doc["verdict"]["certified"] is True and doc["verdict"]["variant"] == "held"
    for variant in ("held", "continuous"):
        loop = doc["loop"][variant]
        assert loop["verdict"] == "certified"
        assert loop["max_spectral_radius"] <= loop["spectral_radius_bound"] < 1.0
        # Heavy loads track slowly: the worst mass is the heaviest.
        assert loop["worst_mass_kg"] == pytest.approx(10.0)
        assert loop["model_mismatch"] < 1e-12
        assert loop["lyapunov"]["covers_interval"] is True
    # With "held" the memory of a braked slave carries ~K0 exp(-K0 T0 / m) v_S back: the loop is a
    # cascade, and no delay can destabilise it; the offline runs of the scenario agree.
    for direction in ("master_to_slave", "slave_to_master"):
        assert doc["delay_margin"]["held"][direction]["margin_ticks"] is None
    runs = doc["offline_delay_runs"]
    assert len(runs) == 2 and all(run["stable"] for run in runs)
    # K2 barely moves the slowest mode (1 - K1 tau^2 / 2m): nothing worth changing, nothing applied.
    suggestion = doc["gain_suggestion"]
    assert suggestion["applied"] is False and suggestion["worth_changing"] is False
    assert abs(suggestion["worst_spectral_radius"] - suggestion["current"]["worst_spectral_radius"]) < 1e-6
    for heading in ("1. The paper's certificate", "2. The loop as simulated", "3. Delay margin",
                    "4. Gain suggestion", "Verdict: CERTIFIED"):
        assert heading in text
    # The 30 s target is for the command on an idle machine; leave room for a loaded CI worker.
    assert doc["timing_s"]["total_s"] < 90.0


def test_feasible_case_is_certified_and_omega_satisfies_36(tmp_path, capsys) -> None:
    out = tmp_path / "feasible.json"
    code = main(["certify", str(PAPER), *FEASIBLE, "--grid", "8", "--max-delay-ticks", "3", "--no-simulate",
                 "--json", str(out)])
    doc = json.loads(out.read_text())
    t2 = doc["paper"]["theorem2"]
    assert t2["feasible"] is True and code == 0
    omega = np.array(t2["omega"])
    varsigma = t2["varsigma"]
    assert 0.0 < varsigma < 1.0
    assert np.linalg.eigvalsh(omega)[0] > 0.0
    # The vertices from closed-form alpha, beta (eqs. 22-29), independently of the library.
    K1, K2, T, T0 = 30.0, 12.0, 1.1, 0.1
    h = T - T0
    ab = np.array([closed_form_alpha_beta(m, K1, K2, h) for m in np.linspace(0.9, 1.1, 2001)])
    a_lo, a_hi = ab[:, 0].min(), ab[:, 0].max()
    b_lo, b_hi = ab[:, 1].min(), ab[:, 1].max()
    g_lo, g_hi = 1 / 1.1, 1 / 0.9
    e1 = np.array([[1.0, T0], [0.0, 1.0]])
    u = np.array([[0.0, h], [0.0, 0.0]])
    low = np.array([[0.0, 0.0], [-K1 * h, -K2 * h]])
    vertices = [3 * a_lo * e1, 3 * a_hi * e1, 3 * b_lo * u @ e1, 3 * b_hi * u @ e1,
                3 * b_lo * g_lo * low @ e1, 3 * b_lo * g_hi * low @ e1, 3 * b_hi * g_lo * low @ e1,
                3 * b_hi * g_hi * low @ e1]
    np.testing.assert_allclose(np.array(t2["vertices"]), np.array(vertices), rtol=0, atol=1e-6)
    for gamma in vertices:
        # (36): Gamma^T Omega Gamma - Omega <= -varsigma Omega, checked with numpy eigenvalues.
        lhs = gamma.T @ omega @ gamma - (1.0 - varsigma) * omega
        assert np.linalg.eigvalsh(0.5 * (lhs + lhs.T))[-1] <= 1e-9 * np.linalg.norm(omega, 2)
    assert "FEASIBLE" in capsys.readouterr().out


def test_unstable_configured_variant_exits_1(tmp_path) -> None:
    out = tmp_path / "unstable.json"
    code = main(["certify", str(PAPER), "--set", "controller.feedback=continuous",
                 "--set", "plant.master_mass_kg=0.1", "--set", "plant.slave_mass_kg=0.1",
                 "--set", "controller.K2=10", "--set", "controller.mass_range_kg=[0.1, 1.0]",
                 "--grid", "6", "--max-delay-ticks", "2", "--no-simulate", "--quiet", "--json", str(out)])
    assert code == 1
    doc = json.loads(out.read_text())
    expected = {"variant": "continuous", "certified": False, "verdict": "unstable", "exit_code": 1}
    assert doc["verdict"] == expected
    assert doc["loop"]["continuous"]["max_spectral_radius"] > 1.0


@pytest.mark.parametrize(("argv", "fragments"), [
    (["certify", "no/such/file.toml"], ["no/such/file.toml", "no such file"]),
    (["certify", str(PAPER), "--set", "controller.K9=1"], ["controller.K9", "unknown key"]),
    (["certify", str(PAPER), "--set", "controller.K2=-1"], ["controller.K2"]),
    (["certify", str(PAPER), "--grid", "1"], ["--grid"]),
    (["certify", str(PAPER), "--mu", "2", "--no-simulate"], ["mu"]),
    (["certify", str(PAPER), "--mu", "0.5", "--theta", "400"], ["--mu", "--theta"]),
])
def test_bad_input_exits_2_naming_the_problem(argv, fragments, capsys) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err


def test_quiet_prints_nothing(tmp_path, capsys) -> None:
    code = main(["certify", str(PAPER), "--set", "controller.mass_range_kg=[0.9, 1.1]", "--grid", "3",
                 "--max-delay-ticks", "1", "--no-simulate", "--quiet"])
    assert code == 0
    assert capsys.readouterr().out == ""


def test_docs_explain_every_verdict() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for word in ("certified", "unstable", "inconclusive", "does not claim", "Theorem 2", "delay margin",
                 "saturat"):
        assert word in text
