"""``teleop-scenario compare``: every method at every slave mass, its files, its refusals, real time."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import time
from pathlib import Path

import pytest

from scenarios.cli import main
from scenarios.offline import run_offline
from scenarios.recording.reader import read_recording
from scenarios.report.summary import summarize
from tests.conftest import PAPER, SCENARIOS, cli_process, wait_while_running
from tests.realtime_judging import against_offline

COMPARE = SCENARIOS / "compare_methods.toml"
METRICS = ("tracking_rmse_m", "estimate_rmse_N", "displayed_rmse_N")


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "compare.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_compare_writes_its_table_its_figure_and_a_folder_per_run(tmp_path: Path) -> None:
    code = main(["compare", str(COMPARE), "--methods", "switching,force_sensor", "--masses", "0.1,1",
                 "--set", "duration_s=0.5", "--out", str(tmp_path), "--jobs", "2", "--quiet"])
    assert code == 0
    rows = _rows(tmp_path)
    assert [(r["method"], float(r["slave_mass_kg"])) for r in rows] == [
        ("switching", 0.1), ("switching", 1.0), ("force_sensor", 0.1), ("force_sensor", 1.0)]
    for row in rows:
        folder = tmp_path / f"{row['method']}_{float(row['slave_mass_kg']):g}kg"
        summary = json.loads((folder / "summary.json").read_text())
        assert summary["method"] == row["method"] and summary["slave_mass_kg"] == float(row["slave_mass_kg"])
        # Every figure of the run's summary is in its row, the link's tables flattened.
        assert float(row["tracking_rmse_m"]) == summary["tracking_rmse_m"]
        assert int(row["link.master_to_slave.sent"]) == summary["link"]["master_to_slave"]["sent"]
        assert row["error"] == "" and row["stable"] == "True"
        # The recording is the run's: report would redraw it.
        assert len(read_recording(folder / "recording.mcap").trace) == summary["samples"]
        # All four loops decay; the slowest mode of each is the operator's own (the zero of H at -1/s)
        # or slower, never faster.
        assert float(row["linear_spectral_radius"]) < 1.0
        assert float(row["linear_time_constant_s"]) >= 0.99
    sensor = [r for r in rows if r["method"] == "force_sensor"]
    assert all(float(r["estimate_rmse_N"]) == 0.0 for r in sensor)  # an ideal sensor reads F_E itself
    table = (tmp_path / "compare.md").read_text()
    assert "## m_S = 0.1 kg" in table and "## m_S = 1 kg" in table and "| force_sensor |" in table
    assert (tmp_path / "compare.png").stat().st_size > 10_000


@pytest.mark.parametrize(("drive", "fitted"),
                         [([], False), (["drive.kind=sampled", "controller.K0=1000"], True)])
def test_compare_runs_by_default_every_method_its_drive_runs(tmp_path: Path, drive, fitted) -> None:
    sets = [arg for item in ["duration_s=0.02", *drive] for arg in ("--set", item)]
    assert main(["compare", str(COMPARE), "--masses", "1", *sets, "--out", str(tmp_path), "--quiet"]) == 0
    methods = [r["method"] for r in _rows(tmp_path)]
    assert ("switching_fit" in methods) == fitted  # it fits a sampled drive's samples
    others = {"switching", "cruise", "cruise_tick", "dob", "force_sensor", "switching_fc", "dob_fc"}
    assert others <= set(methods)


@pytest.mark.parametrize(("arguments", "expected"), [
    (["--methods", "switching,magic"], ["controller.method", "unknown method 'magic'", "cruise"]),
    (["--masses", "0.1,20"], ["plant.slave_mass_kg", "outside controller.mass_range_kg"]),
    (["--masses", "1,heavy"], ["plant.slave_mass_kg", "'heavy' is not a number"]),
    (["--masses", "1,1"], ["--masses", "given twice"]),
    (["--masses", "0.1,0.10"], ["--masses", "0.10 is given twice"]),
    (["--set", "controller.method=dob"], ["controller.method", "--methods"]),
    (["--set", "controller.K2=-1"], ["controller.K2"]),
    (["--jobs", "0"], ["--jobs", "at least 1"]),
])
def test_compare_refuses_bad_input_before_any_run(tmp_path: Path, capsys, arguments, expected) -> None:
    out = tmp_path / "out"
    code = main(["compare", str(COMPARE), "--out", str(out), "--quiet", *arguments])
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    for text in expected:
        assert text in err
    assert not out.exists()


@pytest.mark.realtime
def test_a_realtime_compare_agrees_with_the_offline_one(tmp_path: Path) -> None:
    arguments = ["--methods", "switching,force_sensor", "--masses", "1", "--set", "duration_s=3", "--quiet"]
    assert main(["compare", str(COMPARE), "--out", str(tmp_path / "off"), *arguments]) == 0
    assert main(["compare", str(COMPARE), "--mode", "realtime", "--out", str(tmp_path / "rt"),
                 *arguments]) == 0
    for offline, realtime in zip(_rows(tmp_path / "off"), _rows(tmp_path / "rt"), strict=True):
        assert realtime["mode"] == "realtime" and realtime["stable"] == "True" and realtime["error"] == ""
        assert offline["method"] == realtime["method"] and offline["error"] == ""
        path = tmp_path / "rt" / f"{realtime['method']}_1kg" / "recording.mcap"
        recording = read_recording(path)
        alone = run_offline(recording.scenario).trace
        # The table's figures are its runs' own: the offline run of the scenario, and the recording.
        for row, trace, mode in ((offline, alone, "offline"), (realtime, recording.trace, "realtime")):
            expected = summarize(trace, recording.scenario, mode)
            for key in METRICS:
                assert float(row[key]) == pytest.approx(expected[key], rel=1e-9, abs=1e-15), (mode, key)
        # As for run (tests/realtime_judging.py): the errors beside the offline run's at the same ticks,
        # away from any watchdog trip that load caused, whose fade must be right.
        judged = against_offline(path, alone)
        assert not judged.problems, judged.problems
        assert judged.displayed_ticks > 1000 and judged.tracking_ticks > 1000, judged.report  # 1 s at least
        # The slave tracks a sample one loopback latency plus up to a tick older than offline, which at the
        # master's peak speed of about 1 m/s adds about a millimetre.
        assert judged.tracking_m[0] == pytest.approx(judged.tracking_m[1], rel=0.10, abs=1e-3), judged.report
        assert judged.estimate_N[0] <= judged.estimate_N[1] + 0.006, (judged.estimate_N, judged.report)
        assert judged.displayed_N[0] <= judged.displayed_N[1] + judged.allowance_N, \
            (judged.displayed_N, judged.allowance_N, judged.report)
        if realtime["method"] == "force_sensor":
            assert float(realtime["estimate_rmse_N"]) == 0.0  # the reading and F_E of the same slave sample


# Processes and a signal timed against their progress: run on their own, before the parallel part.
@pytest.mark.realtime
def test_ctrl_c_stops_a_compare_and_keeps_the_table_of_what_ran(tmp_path: Path) -> None:
    # Four runs of 120 s one after another (--jobs 1), each 2-4 s of wall time (20 s runs took 0.4 s, and
    # on a busy machine all four could finish before the signal came): Ctrl-C comes once the first has
    # written its summary.
    out = tmp_path / "compare"
    first = out / "switching_0.1kg" / "summary.json"
    with cli_process("compare", str(PAPER), "--methods", "switching,dob", "--masses", "0.1,1", "--jobs", "1",
                     "--set", "duration_s=120", "--out", str(out)) as compare:
        wait_while_running(compare, first.exists, 120, "the first run")
        os.killpg(compare.pid, signal.SIGINT)
        signalled = time.monotonic()
        _, log = compare.communicate(timeout=30)
    assert compare.returncode == 130, log
    assert time.monotonic() - signalled < 10.0
    assert "Traceback" not in log and "interrupted" in log and "compare.csv" in log, log
    rows = _rows(out)
    assert len(rows) == 4
    done = [r for r in rows if r["error"] != "interrupted"]
    assert 1 <= len(done) < 4 and all(r["stable"] == "True" and math.isfinite(float(r["tracking_rmse_m"]))
                                  for r in done)
    assert (out / "compare.md").exists() and not (out / "compare.png").exists()
