"""``teleop-scenario sweep``: grids of runs into one table, offline in parallel and in real time."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from scenarios.cli import main
from scenarios.sweep import grid, split_values
from tests.conftest import PAPER


def _rows(out: Path) -> list[dict[str, str]]:
    with (out / "sweep.csv").open() as handle:
        return list(csv.DictReader(handle))


def test_values_split_at_top_level_commas_only() -> None:
    assert split_values("controller.K2=0.5, 1,10") == ("controller.K2", ["0.5", "1", "10"])
    assert split_values("link.master_to_slave.outages=[[1.0, 0.5]],[[2.0, 0.1], [3.0, 0.1]]") == (
        "link.master_to_slave.outages", ["[[1.0, 0.5]]", "[[2.0, 0.1], [3.0, 0.1]]"])
    assert split_values('name="a,b",c') == ("name", ['"a,b"', "c"])
    with pytest.raises(ValueError, match="empty value"):
        split_values("controller.K2=1,,2")
    with pytest.raises(ValueError, match="KEY=V1,V2"):
        split_values("controller.K2")


def test_the_grid_is_the_product_of_the_swept_keys() -> None:
    swept, runs = grid(["controller.K2=1,2,3", "duration_s=1", "plant.slave_mass_kg=0.5,2"])
    assert swept == ["controller.K2", "plant.slave_mass_kg"]
    assert len(runs) == 3 * 2 and all("duration_s=1" in run for run in runs)
    assert len({tuple(run) for run in runs}) == 6


def test_an_offline_sweep_writes_a_row_per_run_and_an_invalid_combination_becomes_an_error_row(
        tmp_path: Path) -> None:
    # 20 kg is outside the paper example's mass_range_kg = [0.1, 10]: not a valid scenario.
    code = main(["sweep", str(PAPER), "--set", "duration_s=0.2", "--set", "controller.K2=0.5,1",
                 "--set", "plant.slave_mass_kg=1,20", "--jobs", "2", "--out", str(tmp_path), "--quiet"])
    assert code == 1
    rows = _rows(tmp_path)
    assert [(r["controller.K2"], r["plant.slave_mass_kg"]) for r in rows] == [
        ("0.5", "1"), ("0.5", "20"), ("1", "1"), ("1", "20")]
    for row in rows:
        if row["plant.slave_mass_kg"] == "20":
            assert "slave_mass_kg" in row["error"] and row["stable"] == ""
        else:
            assert row["error"] == "" and row["stable"] == "True"
            # At rest after 0.2 s of a 0.25 m step the slave has barely moved: |x_S| < |x_M| <= 0.25 m.
            assert 0.0 <= abs(float(row["final_slave_position_m"])) < 0.25
    assert (tmp_path / "sweep.png").stat().st_size > 0


@pytest.mark.realtime
def test_a_realtime_sweep_runs_each_combination_on_real_processes(tmp_path: Path) -> None:
    code = main(["sweep", str(PAPER), "--mode", "realtime", "--set", "duration_s=1", "--set",
                 "controller.K2=1,2", "--out", str(tmp_path), "--quiet"])
    rows = _rows(tmp_path)
    assert code == 0, rows
    assert [r["controller.K2"] for r in rows] == ["1", "2"]
    for i, row in enumerate(rows):
        assert row["error"] == "" and row["stable"] == "True"
        run = tmp_path / "runs" / str(i)
        summary = json.loads((run / "summary.json").read_text())
        assert summary["mode"] == "realtime" and summary["duration_s"] == 1.0
        assert (run / "recording.mcap").stat().st_size > 0
