"""``teleop-scenario run``: the files it writes, its exit codes, its determinism."""

from __future__ import annotations

import io
import json

import pytest

from scenarios.cli import main
from tests.conftest import PAPER, SCENARIOS

REQUIRED_KEYS = {
    "scenario", "mode", "duration_s", "rate_hz", "seed", "stable", "tracking_rmse_m", "tracking_max_abs_m",
    "final_master_position_m", "final_slave_position_m", "estimate_rmse_N", "estimate_max_abs_N",
    "displayed_rmse_N", "displayed_max_abs_N", "link",
}


def test_run_writes_summary_and_report(tmp_path, capsys) -> None:
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary.keys() >= REQUIRED_KEYS
    assert summary["stable"] is True and summary["mode"] == "offline"
    for direction in ("master_to_slave", "slave_to_master"):
        link = summary["link"][direction]
        assert {"sent", "delivered", "dropped"} <= link.keys()
        assert set(link["latency_ms"]) == {"p50", "p99", "max"}
        # N = 10,000 ticks plus the final sample at t = duration_s.
        assert link["sent"] == link["delivered"] == 10_001 and link["dropped"] == 0
    png = (tmp_path / "report.png").read_bytes()
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 20_000
    assert "stable" in capsys.readouterr().out


def test_same_file_twice_gives_identical_summary(tmp_path) -> None:
    for name in ("a", "b"):
        assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path / name), "--quiet",
                     "--no-report"]) == 0
    assert (tmp_path / "a" / "summary.json").read_bytes() == (tmp_path / "b" / "summary.json").read_bytes()


def test_unstable_run_exits_1_and_still_writes(tmp_path) -> None:
    code = main(["run", str(SCENARIOS / "paper_continuous.toml"), "--mode", "offline", "--out", str(tmp_path),
                 "--quiet", "--set", "plant.master_mass_kg=0.1", "--set", "plant.slave_mass_kg=0.1",
                 "--set", "controller.K2=10"])
    assert code == 1
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stable"] is False
    assert (tmp_path / "report.png").exists()


BUNDLED = sorted(SCENARIOS.glob("*.toml"))


def test_the_bundled_scenarios_are_all_there() -> None:
    assert {"paper_example", "paper_light", "paper_heavy", "constant_force", "wall_contact",
            "paper_continuous", "delay_20ms", "delay_100ms", "jitter", "loss_10pct", "burst_loss",
            "outage_500ms", "wall_contact_with_delay"} <= {f.stem for f in BUNDLED}


@pytest.mark.parametrize("path", BUNDLED, ids=[p.stem for p in BUNDLED])
def test_every_bundled_scenario_runs_stable(tmp_path, path) -> None:
    code = main(["run", str(path), "--mode", "offline", "--out", str(tmp_path), "--quiet", "--no-report"])
    assert code == 0, path
    first_line = path.read_text().splitlines()[0]
    assert first_line.startswith("# "), f"{path.name} must start with a comment saying what it shows"


def test_an_unwritable_summary_is_a_clear_error_not_a_traceback(tmp_path, capsys) -> None:
    (tmp_path / "summary.json").mkdir()  # in the way of the file
    code = main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--out", str(tmp_path),
                 "--quiet", "--no-report"])
    assert code == 2
    assert f"{tmp_path / 'summary.json'}: cannot write" in capsys.readouterr().err


def test_a_full_disk_while_recording_is_reported_and_keeps_what_was_written(tmp_path, capsys,
                                                                           monkeypatch) -> None:
    import scenarios.recording.sink
    from scenarios.recording.reader import read_recording

    class FillingDisk(io.FileIO):
        """A file on a disk that fills up after 2 MB."""

        def write(self, data) -> int:
            if self.tell() + len(data) > 2_000_000:
                raise OSError(28, "No space left on device")
            return super().write(data)

    monkeypatch.setattr(scenarios.recording.sink, "open", lambda path, mode: FillingDisk(path, "w"),
                        raising=False)
    code = main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--quiet", "--no-report"])
    assert code == 1
    assert "recording.mcap: cannot write: No space left on device" in capsys.readouterr().err
    # The chunks closed before the disk filled up are still there.
    assert read_recording(tmp_path / "recording.mcap").messages_read > 10_000


def test_the_report_of_a_run_with_no_samples_is_drawn(tmp_path) -> None:
    from scenarios.report.plot import write_report
    from scenarios.report.summary import summarize
    from scenarios.report.trace import TraceBuilder
    from tests.conftest import paper

    empty = TraceBuilder().trace()
    summary = summarize(empty, paper(), "realtime")
    write_report(empty, summary, paper().controller.period_s, tmp_path / "report.png")
    assert (tmp_path / "report.png").read_bytes().startswith(b"\x89PNG")


def test_a_report_in_the_run_s_own_folder_keeps_what_the_runner_knew(tmp_path) -> None:
    run = tmp_path / "run"
    assert main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.2", "--out", str(run),
                 "--quiet", "--no-report"]) == 0
    # As a real-time run that lost a process writes it: the recording cannot know why the run failed.
    summary = json.loads((run / "summary.json").read_text())
    summary["failure"] = "the slave died (exit code -9)"
    (run / "summary.json").write_text(json.dumps(summary))
    recording = str(run / "recording.mcap")
    assert main(["report", recording, "--quiet", "--no-report"]) == 0
    assert json.loads((run / "summary.json").read_text())["failure"] == "the slave died (exit code -9)"
    elsewhere = tmp_path / "elsewhere"
    assert main(["report", recording, "--out", str(elsewhere), "--quiet", "--no-report"]) == 0
    assert "failure" not in json.loads((elsewhere / "summary.json").read_text())


def test_the_first_line_says_which_mode_runs_and_why(tmp_path, capsys, monkeypatch) -> None:
    import scenarios.run_command

    # run's default is real time (sweep's and the quick start's is offline): the first line says so before
    # anything starts. The real-time run itself is not what this is about.
    monkeypatch.setattr(scenarios.run_command, "_command_run_realtime", lambda args, scenario, out, pair: 0)
    assert main(["run", str(PAPER), "--out", str(tmp_path), "--no-report"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == (
        "paper_example: realtime run (run's default; --mode offline runs the deterministic simulation in one "
        "process, as sweep does by default)")
    assert main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--out", str(tmp_path),
                 "--no-report"]) == 0
    assert capsys.readouterr().out.splitlines()[0] == "paper_example: offline run (--mode offline)"
    assert main(["sweep", str(PAPER), "--set", "duration_s=0.1", "--set", "controller.K2=1,2", "--jobs", "1",
                 "--out", str(tmp_path / "sweep")]) == 0
    assert capsys.readouterr().out.splitlines()[0] == (
        "sweep of 2 offline runs over controller.K2 (sweep's default; --mode realtime runs real processes)")
    assert main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=0.1", "--out", str(tmp_path),
                 "--no-report", "--quiet"]) == 0
    assert capsys.readouterr().out == ""


def test_the_speed_line_keeps_two_digits_below_ten_times_real_time(tmp_path) -> None:
    from scenarios.report.summary import describe

    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--quiet", "--no-report",
                 "--set", "duration_s=1"]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    # 1 s simulated: in 2.6 s (a first run that compiles), 0.5 s, and 1 ms of wall time.
    assert ", 0.38x real time)" in describe(summary, 2.6)
    assert ", 2x real time)" in describe(summary, 0.5)
    assert ", 1000x real time)" in describe(summary, 1e-3)


def test_the_phase_lock_is_refused_offline(tmp_path, capsys) -> None:
    # Offline both stations tick on one virtual clock: there is no slave clock to lock, and a run that
    # ignored the option would pass off an unlocked result as a locked one.
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--phase-lock"]) == 2
    assert "--phase-lock: only a real-time run has a slave clock to lock" in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()
