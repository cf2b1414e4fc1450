"""``teleop-scenario certify``: the paper's certificate, the sharper one, exit codes, JSON, report."""

from __future__ import annotations

import contextlib
import io
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

import scenarios.stability.certify as certify_module
from scenarios.cli import main
from scenarios.stability.margins import delay_margins
from tests.conftest import PAPER, ROOT, cli_process, paper, wait_while_running

DOCS = ROOT / "docs" / "stability.md"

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
        code = main(["certify", str(PAPER), "--both", "--json", str(out)])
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
                    "4. Gain suggestion", "5. Tracking", "Verdict: CERTIFIED"):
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
    assert capsys.readouterr() == ("", "")  # no report, and no progress either


def test_docs_explain_every_verdict() -> None:
    text = DOCS.read_text(encoding="utf-8")
    for word in ("certified", "unstable", "inconclusive", "does not claim", "Theorem 2", "delay margin",
                 "saturat"):
        assert word in text


# -- bounds, the time budget, the JSON file, Ctrl-C -------------------------------------------------------

#: A quick analysis: a narrow mass range, few masses and delays, no offline runs.
QUICK = ["--set", "controller.mass_range_kg=[0.9, 1.1]", "--grid", "3", "--max-delay-ticks", "1",
         "--no-simulate"]


@pytest.fixture
def no_analysis(monkeypatch):
    """Fail the test if the analysis starts: bad input must be refused before its seconds of work."""
    def refuse(*args, **kwargs):
        raise AssertionError("the analysis started")

    monkeypatch.setattr(certify_module, "certify", refuse)


@pytest.mark.parametrize(("argv", "fragments"), [
    (["--grid", "100000000"], ["--grid 100000000", "at most 3000", "memory"]),
    (["--grid", "3001"], ["--grid 3001", "at most 3000"]),
    (["--max-delay-ticks", "100000000"], ["--max-delay-ticks 100000000", "at most 1000", "GB"]),
    (["--max-delay-ticks", "1001"], ["--max-delay-ticks 1001", "at most 1000"]),
])
def test_grid_and_delay_scan_are_bounded(argv, fragments, no_analysis, capsys) -> None:
    assert main(["certify", str(PAPER), "--no-simulate", *argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for fragment in fragments:
        assert fragment in err
    # The largest allowed values are accepted (the analysis is reached).
    with pytest.raises(AssertionError, match="the analysis started"):
        main(["certify", str(PAPER), "--grid", "3000", "--max-delay-ticks", "1000"])


def test_the_time_budget_stops_the_grid_and_the_delay_scan(tmp_path) -> None:
    # Without the budget checked between delays, scanning 1000 ticks takes many minutes.
    out = tmp_path / "budget.json"
    with cli_process("certify", str(PAPER), "--no-simulate", "--grid", "3000", "--max-delay-ticks", "1000",
                     "--time-budget", "0.5", "--both", "--json", str(out)) as proc:
        text, err = proc.communicate(timeout=90)
    assert proc.returncode == 3, err  # inconclusive: neither certified nor unstable
    assert "the loop over 0.1 ... 10 kg (continuous" in err  # the progress, on standard error
    doc = json.loads(out.read_text())
    for variant in ("held", "continuous"):
        assert doc["loop"][variant]["timed_out"] is True and doc["loop"][variant]["verdict"] == "inconclusive"
        for direction in ("master_to_slave", "slave_to_master"):
            margin = doc["delay_margin"][variant][direction]
            # What was established: every delay up to checked_ticks is stable, and no more is claimed.
            assert margin["timed_out"] is True and margin["margin_ticks"] is None
            assert 0 < margin["checked_ticks"] < margin["requested_ticks"] == 1000
    assert "the time budget ran out before 1000 ticks" in " ".join(text.split())  # the report wraps lines


def test_a_deadline_that_is_not_reached_leaves_the_delay_scan_as_it_was() -> None:
    # One with a margin within the scan and one stable throughout.
    margin_case = paper("controller.feedback=continuous", "plant.master_mass_kg=0.1",
                        "plant.slave_mass_kg=0.1", "controller.K0=100000", "controller.K2=3.5")
    for scenario, feedback, mass, has_margin in ((margin_case, "continuous", 0.1, True),
                                                 (paper(), "held", 10.0, False)):
        expected = delay_margins(scenario, feedback=feedback, slave_mass_kg=mass, max_ticks=30)
        got = delay_margins(scenario, feedback=feedback, slave_mass_kg=mass, max_ticks=30,
                            deadline=time.perf_counter() + 600.0)
        assert got == expected
        assert (got["slave_to_master"].margin_ticks is not None) is has_margin
        if not has_margin:
            assert got["slave_to_master"].checked_ticks == 30


def test_a_deadline_already_past_stops_the_delay_scan_at_the_first_delay() -> None:
    cut = delay_margins(paper(), feedback="held", slave_mass_kg=10.0, max_ticks=30, deadline=0.0)
    for margin in cut.values():
        # Only the loop without delay was evaluated, and no instability is claimed beyond it.
        assert margin.checked_ticks == 0 and margin.margin_ticks is None


def _file_in_the_way(tmp_path: Path) -> str:
    (tmp_path / "file").write_text("")
    return str(tmp_path / "file" / "out.json")


@pytest.mark.parametrize(("make_path", "reason"), [
    (_file_in_the_way, "is not a directory"),
    (lambda tmp_path: str(tmp_path / "no" / "out.json"), "no directory"),
    (lambda tmp_path: str(tmp_path), "is a directory"),
    (lambda tmp_path: "", "empty"),
], ids=["parent-is-a-file", "no-directory", "a-directory", "empty"])
def test_an_unwritable_json_file_is_refused_before_the_analysis(tmp_path, no_analysis, capsys, make_path,
                                                                reason) -> None:
    path = make_path(tmp_path)
    before = sorted(tmp_path.rglob("*"))
    assert main(["certify", str(PAPER), "--json", path]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and f"--json {path}: cannot write: " in err and reason in err, err
    assert sorted(tmp_path.rglob("*")) == before  # the check wrote nothing


def test_when_the_json_file_fails_at_the_end_the_results_are_still_printed(capsys) -> None:
    # /dev/full opens for writing, so it passes the early check, and then every write fails (ENOSPC).
    assert main(["certify", str(PAPER), *QUICK, "--json", "/dev/full"]) == 2
    captured = capsys.readouterr()
    assert "Verdict: CERTIFIED" in captured.out
    assert "--json /dev/full: cannot write: " in captured.err and "Traceback" not in captured.err


def _cpu_s(pid: int) -> float:
    """User plus system CPU time of a process so far (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# Processes and a signal timed against their progress: run on their own, before the parallel part.
@pytest.mark.realtime
def test_ctrl_c_exits_130_with_one_line(tmp_path) -> None:
    out = tmp_path / "c.json"
    # --grid 3000 with the default budget analyses for minutes: the signal comes in the middle of it.
    with cli_process("certify", str(PAPER), "--grid", "3000", "--json", str(out)) as proc:
        # Start-up and imports take about 0.7 s of CPU; past 1.5 s the analysis is running.
        wait_while_running(proc, lambda: _cpu_s(proc.pid) >= 1.5, 60, "certify getting going")
        os.killpg(proc.pid, signal.SIGINT)
        text, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    # One line says so, after the progress lines of the analyses started.
    *progress, last = err.strip().splitlines()
    assert "Traceback" not in err and last == "teleop-scenario certify: interrupted"
    assert progress and all(line.endswith(" ...") for line in progress)
    assert text == "" and not out.exists()


def test_ctrl_c_during_an_offline_run_stops_the_command(monkeypatch, tmp_path, capsys) -> None:
    # run_offline (and its fast path, which certify uses) keeps a run stopped by Ctrl-C as a shorter one;
    # certify must not go on and report it.
    import scenarios.batch.fast

    real = scenarios.batch.fast.run_offline_fast

    def pressed(fraction: float) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(scenarios.batch.fast, "run_offline_fast",
                        lambda scenario: real(scenario, progress=pressed))
    out = tmp_path / "c.json"
    argv = ["certify", str(PAPER), "--set", "controller.mass_range_kg=[0.9, 1.1]", "--grid", "3",
            "--max-delay-ticks", "1", "--set", "duration_s=1", "--json", str(out)]
    assert main(argv) == 130
    captured = capsys.readouterr()
    assert captured.out == "" and "interrupted" in captured.err and not out.exists()
