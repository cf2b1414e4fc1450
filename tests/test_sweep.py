"""``teleop-scenario sweep``: grids of runs into one table, offline in parallel and in real time."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from scenarios.cli import main
from scenarios.report.sweep_plot import heatmap_figure, scale_top
from scenarios.sweeps import Axis, SweepInterrupted, grid, run_sweep, split_values
from tests.conftest import PAPER, cli_process, wait_while_running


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
    assert swept == [Axis(("controller.K2",), ("1", "2", "3")), Axis(("plant.slave_mass_kg",), ("0.5", "2"))]
    assert len(runs) == 3 * 2 and all("duration_s=1" in run for run in runs)
    assert len({tuple(run) for run in runs}) == 6


M2S, S2M = "link.master_to_slave.delay_ms", "link.slave_to_master.delay_ms"


def test_a_zip_sets_its_keys_together_as_one_axis_of_the_product() -> None:
    swept, runs = grid(["controller.K2=1,2"], [f"{M2S},{S2M}=0,20,50"])
    assert [axis.keys for axis in swept] == [("controller.K2",), (M2S, S2M)]
    # 2 x 3 runs, not 2 x 3 x 3: both delays take each value together.
    assert len(runs) == 6
    for run in runs:
        values = dict(text.split("=") for text in run)
        assert values[M2S] == values[S2M] in ("0", "20", "50")
    assert {(dict(t.split("=") for t in run)["controller.K2"], dict(t.split("=") for t in run)[M2S])
            for run in runs} == {(k, d) for k in ("1", "2") for d in ("0", "20", "50")}


@pytest.mark.parametrize(("sets", "zips"), [
    (["controller.K2=1,2"], ["controller.K2,controller.K1=1,2"]),
    ([], [f"{M2S},{S2M}=0,1", f"{S2M}=5"]),
    ([], [f"{M2S},{M2S}=0,1"]),
], ids=["set-and-zip", "two-zips", "within-a-zip"])
def test_a_key_in_two_axes_is_refused(sets: list[str], zips: list[str]) -> None:
    with pytest.raises(ValueError, match="given twice"):
        grid(sets, zips)


@pytest.mark.parametrize("text", [f"{M2S},=0,1", f",{M2S}=0", f"{M2S},{S2M}"])
def test_a_malformed_zip_is_refused(text: str) -> None:
    with pytest.raises(ValueError, match="--zip"):
        grid([], [text])


def test_a_zip_of_both_directions_delays_the_displayed_force_by_the_delay(tmp_path: Path) -> None:
    # A 1 Hz, 0.5 N sine shown d later differs from itself by sqrt(2) A sin(pi f d) RMS; the held estimate's
    # own error (estimate RMSE) adds to that or takes from it, at most by its size (triangle inequality).
    code = main(["sweep", str(PAPER), "--set", "duration_s=2", "--zip", f"{M2S},{S2M}=0,20,50",
                 "--jobs", "1", "--out", str(tmp_path), "--quiet"])
    assert code == 0
    rows = _rows(tmp_path)
    assert [(r[M2S], r[S2M]) for r in rows] == [("0", "0"), ("20", "20"), ("50", "50")]
    for i, row in enumerate(rows):
        delay_s = float(row[M2S]) / 1e3
        link = json.loads((tmp_path / "runs" / str(i) / "summary.json").read_text())["link"]
        assert link["master_to_slave"]["latency_ms"]["p50"] == link["slave_to_master"]["latency_ms"]["p50"]
        assert link["slave_to_master"]["latency_ms"]["p50"] == pytest.approx(float(row[S2M]), abs=1.0)
        lag_rms_N = 2 ** 0.5 * 0.5 * math.sin(math.pi * 1.0 * delay_s)
        assert abs(float(row["displayed_rmse_N"]) - lag_rms_N) <= float(row["estimate_rmse_N"]) + 2e-3, row
    # One swept axis: a one-row map.
    assert (tmp_path / "sweep.png").stat().st_size > 0


def test_a_mistyped_key_is_refused_before_any_run_even_when_quiet(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", str(PAPER), "--set", "controller.k2=1,2", "--out", str(out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert "controller.k2: unknown key; did you mean 'K2'?" in err
    assert "2 of the 2 combinations" in err
    assert not out.exists()


def test_a_bad_value_in_one_combination_refuses_the_whole_sweep(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", str(PAPER), "--set", "controller.K2=0,1", "--set",
                 "link.slave_to_master.loss=0.1,2", "--out", str(out), "--quiet"])
    assert code == 2
    err = capsys.readouterr().err
    assert "link.slave_to_master.loss: must be a probability in [0, 1], not 2" in err
    assert "2 of the 4 combinations" in err and not out.exists()


def test_nothing_to_sweep_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sweep", str(PAPER), "--out", str(tmp_path)]) == 2
    assert "give at least one --set" in capsys.readouterr().err


def test_an_offline_sweep_writes_a_row_per_run_and_an_invalid_combination_becomes_an_error_row(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # 20 kg is outside the paper example's mass_range_kg = [0.1, 10]: not a valid scenario. The command
    # refuses such a grid before it starts; run_sweep itself runs what it is given.
    sets = ["duration_s=0.2", "controller.K2=0.5,1", "plant.slave_mass_kg=1,20"]
    assert main(["sweep", str(PAPER), *[a for s in sets for a in ("--set", s)], "--out", str(tmp_path)]) == 2
    assert "plant.slave_mass_kg: 20.0 kg is outside controller.mass_range_kg" in capsys.readouterr().err
    run_sweep(PAPER, sets, tmp_path, jobs=2)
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


def _group_gone(pgid: int, within_s: float) -> bool:
    """Whether every process of the group has exited within ``within_s``."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


# Processes and a signal timed against their progress: run on their own, before the parallel part.
@pytest.mark.realtime
def test_ctrl_c_stops_an_offline_sweep_at_once_and_still_writes_the_table(tmp_path: Path) -> None:
    # Three runs of 0.05 s, then three of 300 s (at about 40x real time, several seconds of wall time
    # each): on two workers the short ones finish, long ones are in progress or waiting when Ctrl-C comes.
    out = tmp_path / "sweep"
    short = [out / "runs" / str(i) / "summary.json" for i in range(3)]
    with cli_process("sweep", str(PAPER), "--set", "duration_s=0.05,300", "--set", "controller.K2=1,2,3",
                     "--jobs", "2", "--out", str(out)) as sweep:
        wait_while_running(sweep, lambda: all(summary.exists() for summary in short), 120,
                           "the short runs finishing")
        # The whole group, as the terminal's Ctrl-C does: the workers get SIGINT too.
        os.killpg(sweep.pid, signal.SIGINT)
        signalled = time.monotonic()
        _, log = sweep.communicate(timeout=30)
        after_s = time.monotonic() - signalled
        gone = _group_gone(sweep.pid, 5.0)
    assert sweep.returncode == 130, log
    # Not the time the long runs take (one 300 s run alone takes some 8 s of wall time here): the pending
    # ones are cancelled, those in progress stopped.
    assert after_s < 5.0, f"exited {after_s:.2f} s after Ctrl-C\n{log}"
    assert gone, "a worker outlived the sweep"
    assert "Traceback" not in log and "interrupted" in log and "sweep.csv" in log, log
    rows = _rows(out)
    assert [(r["duration_s"], r["controller.K2"]) for r in rows] == [
        (d, k) for d in ("0.05", "300") for k in ("1", "2", "3")]
    for row in rows[:3]:
        assert row["error"] == "" and row["stable"] == "True" and row["completed"] == "True", row
        assert 0.0 < float(row["tracking_rmse_m"]) < 0.25
    for i, row in enumerate(rows[3:], start=3):
        assert row["error"] == "interrupted" and row["stable"] == "" and row["tracking_rmse_m"] == "", row
        # A run cut short leaves no summary that could pass for a finished (or merely incomplete) run.
        assert not (out / "runs" / str(i) / "summary.json").exists()
    assert not (out / "sweep.png").exists()


def test_ctrl_c_in_a_run_by_run_sweep_keeps_the_rows_of_the_runs_done(tmp_path: Path) -> None:
    # The realtime mode runs one combination after the other in the sweep's process, as this fake does;
    # its run_one raises KeyboardInterrupt when Ctrl-C stopped the run in progress.
    ran: list[list[str]] = []

    def run_one(path: str, overrides: list[str], out: str) -> dict[str, Any]:
        ran.append(overrides)
        if len(ran) == 2:
            raise KeyboardInterrupt
        return {"stable": True, "completed": True, "tracking_rmse_m": 0.01}

    with pytest.raises(SweepInterrupted) as stopped:
        run_sweep(PAPER, ["controller.K2=1,2,3"], tmp_path, jobs=1, run_one=run_one)
    assert len(ran) == 2, "the sweep went on after Ctrl-C"
    rows = _rows(tmp_path)
    assert [r["controller.K2"] for r in rows] == ["1", "2", "3"]
    assert rows[0]["error"] == "" and rows[0]["stable"] == "True" and rows[0]["tracking_rmse_m"] == "0.01"
    assert [r["error"] for r in rows[1:]] == ["interrupted", "interrupted"]
    assert [r["error"] for r in stopped.value.rows] == ["", "interrupted", "interrupted"]


def test_a_key_given_twice_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match=r"controller\.K2 given twice"):
        grid(["controller.K2=1,2", "duration_s=0.05", "controller.K2=3,4"])
    code = main(["sweep", str(PAPER), "--set", "controller.K2=1,2", "--set", "controller.K2=3,4",
                 "--out", str(tmp_path / "sweep")])
    assert code == 2
    assert "controller.K2 given twice" in capsys.readouterr().err
    assert not (tmp_path / "sweep").exists()  # refused before anything ran


@pytest.mark.parametrize("jobs", ["0", "-5"])
def test_jobs_below_one_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str], jobs: str) -> None:
    code = main(["sweep", str(PAPER), "--set", "controller.K2=1,2", "--jobs", jobs, "--out", str(tmp_path)])
    assert code == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err
    assert not (tmp_path / "sweep.csv").exists()


@pytest.mark.parametrize(("under", "reason"), [("", "exists and is not a directory"),
                                               ("x", "Not a directory")])
def test_an_out_that_cannot_be_a_directory_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                      under: str, reason: str) -> None:
    a_file = tmp_path / "a_file"
    a_file.write_text("not a directory\n")
    out = a_file / under if under else a_file
    code = main(["sweep", str(PAPER), "--set", "duration_s=0.05", "--out", str(out)])
    assert code == 2
    err = capsys.readouterr().err
    assert f"--out {out}: " in err and reason in err and "Traceback" not in err
    assert a_file.read_text() == "not a directory\n"


# -- sweep.png -----------------------------------------------------------------------------------------------


def _made_up_row(k2: str, delay: str, displayed_N: float, stable: bool = True,
                 error: str = "") -> dict[str, Any]:
    return {"controller.K2": k2, M2S: delay, "stable": "" if error else str(stable), "error": error,
            "tracking_rmse_m": 0.0143, "estimate_rmse_N": 0.0118, "displayed_rmse_N": displayed_N}


def _panel(fig: Any, words: str) -> Any:
    return next(ax for ax in fig.axes if words in ax.get_title())


def _cell_texts(ax: Any) -> list[str]:
    return [text.get_text() for text in ax.texts]


@pytest.mark.parametrize(("largest", "top"), [(0.01446, 0.02), (0.2, 0.2), (0.21, 0.5), (3.0, 5.0),
                                               (7.0, 10.0), (0.0, 1.0)])
def test_an_error_scale_ends_at_the_largest_value_rounded_up_to_1_2_or_5(largest: float, top: float) -> None:
    assert scale_top([largest / 2, largest, math.nan]) == pytest.approx(top)


def test_the_maps_show_a_small_difference_as_small_and_write_every_value() -> None:
    # Two delays whose displayed errors differ by 0.4 %, and an unstable run with a huge one.
    rows = [_made_up_row("1", "0", 0.0500), _made_up_row("1", "20", 0.0502),
            _made_up_row("5", "0", 0.0501), _made_up_row("5", "20", 1.2e5, stable=False)]
    fig = heatmap_figure(rows, [("controller.K2", "controller.K2"), (M2S, "delay")])
    ax = _panel(fig, "displayed-force")
    norm = ax.images[0].norm
    # The scale starts at 0 and ends at 0.1 N: the 0.4 % is 0.2 % of the scale, not all of it.
    assert (norm.vmin, norm.vmax) == (0.0, pytest.approx(0.1))
    assert norm(0.0502) - norm(0.0500) < 0.01
    assert norm(1.2e5) > 1.0  # the unstable run is above the scale, not stretching it
    assert sorted(_cell_texts(ax)) == ["0.05", "0.0501", "0.0502", "1.2e+05\nunstable"]
    bar_label = ax.images[0].colorbar.ax.get_ylabel()
    assert "0 (perfect) to 0.1 N" in bar_label and "rounded up" in bar_label, bar_label
    assert sorted(_cell_texts(_panel(fig, "stability"))) == ["UNSTABLE", "stable", "stable", "stable"]
    for words in ("tracking", "estimate"):
        assert sorted(_cell_texts(_panel(fig, words)))[-1].endswith("unstable"), words


def test_a_failed_run_is_a_grey_cell_that_says_so() -> None:
    rows = [_made_up_row("1", "0", 0.05), _made_up_row("1", "20", math.nan, error="RuntimeError: boom")]
    fig = heatmap_figure(rows, [(M2S, "delay")])
    for words in ("stability", "tracking", "estimate", "displayed-force"):
        ax = _panel(fig, words)
        assert "failed" in _cell_texts(ax), words
        assert np.ma.getmaskarray(ax.images[0].get_array())[0, 1]  # drawn in the colour of a missing value


def test_a_recorded_sweeps_runs_have_the_topics_of_run(tmp_path: Path) -> None:
    # One Foxglove layout opens every recording of a scenario: run's, and each of a sweep's runs.
    from scenarios.recording.reader import read_recording

    assert main(["sweep", str(PAPER), "--set", "duration_s=0.2", "--set", "controller.K2=1,2", "--record",
                 "--out", str(tmp_path / "sweep"), "--quiet"]) == 0
    assert main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.2", "--out",
                 str(tmp_path / "run"), "--quiet", "--no-report"]) == 0
    alone = read_recording(tmp_path / "run" / "recording.mcap")
    for i in range(2):
        swept = read_recording(tmp_path / "sweep" / "runs" / str(i) / "recording.mcap")
        assert swept.pair == alone.pair == "paper_example"
        assert set(swept.messages_per_key) == set(alone.messages_per_key)


def test_loading_a_grid_at_once_gives_what_loading_each_combination_gives() -> None:
    from common.scenario_file import ConfigError, load_scenario, load_scenarios

    table = "link.master_to_slave={delay_ms = 2.0, loss = 0.1}"
    runs = [["controller.K2=1"], ["controller.K2=2", "plant.slave_mass_kg=0.5"], [],
            # A table set whole, then a key inside it: the second run must not see the first's change.
            [table, "link.master_to_slave.loss=0.3"], [table],
            ["plant.slave_mass_kg=20"], ["controller.k2=1"], ["controller.K2"], ["controller.K2=1"]]
    for overrides, got in zip(runs, load_scenarios(PAPER, runs), strict=True):
        try:
            expected: object = load_scenario(PAPER, overrides)
        except ConfigError as error:
            assert isinstance(got, ConfigError) and str(got) == str(error), overrides
        else:
            assert got == expected, overrides
    missing = load_scenarios(PAPER.with_name("no_such.toml"), [[], ["controller.K2=1"]])
    assert [str(e) for e in missing] == [f"{PAPER.with_name('no_such.toml')}: no such file"] * 2


def test_a_sweep_validates_each_combination_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import common.scenario_file as scenario_file

    validated = []
    validate = scenario_file.scenario_from_document
    monkeypatch.setattr(scenario_file, "scenario_from_document",
                        lambda document, *args, **kwargs: validated.append(1) or validate(document, *args,
                                                                                        **kwargs))
    assert main(["sweep", str(PAPER), "--set", "duration_s=0.05", "--set", "controller.K2=1,2,3", "--set",
                 "seed=0,1", "--out", str(tmp_path), "--quiet"]) == 0
    # The base scenario once (its errors come before the grid's), then each of the 6 combinations.
    assert len(validated) == 1 + 6 and len(_rows(tmp_path)) == 6
