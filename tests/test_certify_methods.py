"""certify for every method, its tracking time constant and tracking gains, progress, --both, exit 3."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.loop import LinearLoop
from scenarios.stability.tracking import K1_FACTOR, SEARCH_POINTS
from tests.conftest import PAPER, SCENARIOS, paper

COMPARE = SCENARIOS / "compare_methods.toml"
#: A quick analysis: few masses and delays, no offline runs.
QUICK = ["--grid", "8", "--max-delay-ticks", "2", "--no-simulate"]


def _certify(tmp_path, *argv: str) -> tuple[int, dict]:
    out = tmp_path / "certify.json"
    code = main(["certify", *argv, "--json", str(out)])
    return code, json.loads(out.read_text())


def _switching_tracking_time_s(k1: float, mass: float) -> float:
    """The paper's slave creeping after a master at rest: each period the brake stops it, the PD pulls it
    for tau = T - T0 by K1 tau^2 / 2m of the error, and it coasts K1 tau / K0 more while braked."""
    scenario = paper()
    ctrl = scenario.controller
    tau = ctrl.period_s - ctrl.estimation_s
    return ctrl.period_s / (k1 * tau**2 / (2 * mass) + k1 * tau / ctrl.K0)


def test_progress_goes_to_stderr_and_only_the_configured_variant_is_analysed_unless_both(
        tmp_path, capsys) -> None:
    code, doc = _certify(tmp_path, str(PAPER), *QUICK, "--set", "controller.mass_range_kg=[0.5, 2]")
    err = capsys.readouterr().err
    assert code == 0 and set(doc["loop"]) == {"held"} and set(doc["delay_margin"]) == {"held"}
    for stage in ("the paper's Theorems 1 and 2", "the loop over 0.5 ... 2 kg (held", "delay margins",
                  "the gain suggestion", "tracking time constants"):
        assert stage in err
    code, doc = _certify(tmp_path, str(PAPER), *QUICK, "--set", "controller.mass_range_kg=[0.5, 2]", "--both",
                         "--quiet")
    assert code == 0 and set(doc["loop"]) == {"held", "continuous"}
    assert capsys.readouterr().err == ""


def test_a_slow_slave_is_reported_and_gains_that_meet_the_bound_are_offered_and_proven(tmp_path,
                                                                                     capsys) -> None:
    code, doc = _certify(tmp_path, str(PAPER), *QUICK)
    text = capsys.readouterr().out
    assert code == 0  # certified: slow is not unstable
    tracking = doc["tracking"]
    # The slowest is the heaviest load, at the closed form's time constant.
    assert tracking["worst_mass_kg"] == pytest.approx(10.0)
    assert tracking["worst_s"] == pytest.approx(_switching_tracking_time_s(200.0, 10.0), rel=0.02)
    assert tracking["slow"] is True and "WARNING: the slave closes a position error" in text
    suggestion = doc["tracking_suggestion"]
    assert suggestion["met"] is True and suggestion["verdict"] == "certified"
    assert suggestion["applied"] is False
    # The least forceful K1 on the search grid that meets 1 s at 10 kg by the closed form.
    needed = _switching_tracking_time_s(1.0, 10.0)  # the time constant falls as 1 / K1: this K1 gives 1 s
    k1 = suggestion["K1"]
    assert _switching_tracking_time_s(k1, 10.0) <= 1.0 * 1.02 and k1 >= needed * 0.98
    assert k1 < needed * K1_FACTOR ** (1 / (SEARCH_POINTS - 1))
    # What it asks of the actuator: at least K1 times the 0.25 m step, and no limit to hold it to.
    assert suggestion["force_N"] >= 0.25 * k1 and suggestion["actuator_limit_N"] is None
    assert "no actuator limit configured" in " ".join(text.split())
    # The margin suggestion states its range and its force too.
    margin = doc["gain_suggestion"]
    assert margin["K1_min"] == margin["K1_max"] == 200.0 and margin["K2_max"] > 0
    assert "searched K1 = 200 N/m (--suggest-k1 varies it), K2 in [0, 100] N s/m" in text


def test_with_an_actuator_limit_the_tracking_gains_stay_within_it_and_say_the_target_is_out_of_reach(
        tmp_path, capsys) -> None:
    code, doc = _certify(tmp_path, str(PAPER), *QUICK, "--set", "plant.slave_force_limit_N=100")
    text = " ".join(capsys.readouterr().out.split())
    assert code == 0
    suggestion = doc["tracking_suggestion"]
    # 100 N at the 0.25 m step leaves K1 <= 400 N/m: 19 s at 10 kg, far from 1 s.
    assert suggestion["met"] is False and suggestion["verdict"] is None
    assert suggestion["K1"] == pytest.approx(400.0) and suggestion["force_N"] <= 100.0 + 1e-9
    assert suggestion["time_constant_s"] == pytest.approx(_switching_tracking_time_s(400.0, 10.0), rel=0.02)
    assert suggestion["k1_range"] == pytest.approx([200.0, 400.0])
    assert "no gains in the range track within 1 s within the actuator limit" in text
    assert "within the 100 N actuator limit" in text
    assert doc["gain_suggestion"]["force_N"] <= 100.0 + 1e-9


def test_a_bound_the_slave_meets_gives_no_warning(tmp_path, capsys) -> None:
    code, doc = _certify(tmp_path, str(PAPER), *QUICK, "--slow-s", "60")
    assert code == 0 and doc["tracking"]["slow"] is False and doc["warnings"] == []
    assert doc["tracking_suggestion"] is None and "WARNING" not in capsys.readouterr().out


def test_cruise_is_certified_over_the_mass_range_and_its_runs_agree(tmp_path, capsys) -> None:
    code, doc = _certify(tmp_path, str(COMPARE), "--set", "controller.method=cruise",
                         "--max-delay-ticks", "2", "--no-simulate")
    text = capsys.readouterr().out
    assert code == 0 and doc["verdict"]["verdict"] == "certified"
    assert doc["paper"] is None and "not applicable" in text  # the paper's model is the switching method's
    # It closes a position error within a period or so at every mass: no warning.
    assert doc["tracking"]["worst_s"] < 0.05 and doc["warnings"] == []
    worst = doc["loop"]["held"]["worst_mass_kg"]
    for mass in sorted({0.1, 1.0, 10.0, round(worst, 6)}):
        scenario = paper("controller.method=cruise", f"plant.slave_mass_kg={mass}", "duration_s=3")
        summary = summarize(run_offline(scenario).trace, scenario, "offline")
        assert summary["stable"] and summary["completed"], mass
        assert abs(summary["final_slave_position_m"] - summary["final_master_position_m"]) < 1e-3, mass


def test_dob_is_unstable_below_its_nominal_mass_and_runs_agree_with_certify(tmp_path) -> None:
    # F_hat - F_E = (m_n - m) Q x_S'': below m_n the estimate takes mass off the master, which then
    # oscillates with the lagging estimate. certify finds it at the light end, and a run at each mass does
    # what the linear loop at that mass says: it settles, or it never does (it diverges, or grows until the
    # operator's force saturates and keeps oscillating at that limit: the run stays bounded, so its summary
    # says "stable", but the master still swings in the last second).
    code, doc = _certify(tmp_path, str(COMPARE), "--set", "controller.method=dob", *QUICK, "--quiet")
    assert code == 1 and doc["verdict"]["verdict"] == "unstable"
    loop = doc["loop"]["held"]
    assert loop["worst_mass_kg"] == pytest.approx(0.1) and loop["max_spectral_radius"] > 1.0
    with single_threaded_blas():
        radii = {m: LinearLoop(paper("controller.method=dob"), slave_mass_kg=m).spectral_radius
                 for m in (0.1, 0.5, 1.0, 10.0)}
    assert radii[0.1] > 1.0 and radii[0.5] > 1.0 and radii[1.0] < 1.0 and radii[10.0] < 1.0
    for mass, rho in radii.items():
        scenario = paper("controller.method=dob", f"plant.slave_mass_kg={mass}")
        trace = run_offline(scenario).trace
        summary = summarize(trace, scenario, "offline")
        last = trace.master_position_m[trace.time_s >= trace.time_s[-1] - 1.0]
        settled = summary["stable"] and float(np.ptp(last)) < 0.01
        assert settled is (rho < 1.0), (mass, summary["stable"], float(np.ptp(last)))
