"""The Python API (scenarios.api): the same scenarios, runs and files as the commands, and its examples."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import scenarios
from common.scenario_file import scenario_toml
from scenarios import api
from scenarios.cli import main
from scenarios.report.summary import summarize
from tests.conftest import PAPER, ROOT, SCENARIOS

SHORT = {"duration_s": 1.0}


def test_every_public_name_is_importable_from_the_package() -> None:
    assert set(scenarios.API) == set(api.__all__)
    for name in api.__all__:
        assert getattr(scenarios, name) is getattr(api, name)
    with pytest.raises(AttributeError, match="no attribute 'nothing'"):
        _ = scenarios.nothing


def test_overrides_as_a_mapping_are_the_commands_overrides() -> None:
    mapped = api.load_scenario(PAPER, {"controller.K2": 5, "controller.feedback": "continuous",
                                       "controller.mass_range_kg": [0.5, 2.0],
                                       "environment": {"kind": "constant", "force_N": 1.5}})
    texts = api.load_scenario(str(PAPER), ["controller.K2=5", "controller.feedback=continuous",
                                           "controller.mass_range_kg=[0.5, 2.0]",
                                           'environment={kind = "constant", force_N = 1.5}'])
    assert mapped == texts
    assert (mapped.controller.K2, mapped.environment.force_N) == (5.0, 1.5)


@pytest.mark.parametrize("path", sorted(SCENARIOS.glob("*.toml")), ids=lambda p: p.stem)
def test_a_scenario_written_as_text_loads_back_the_same(path: Path) -> None:
    scenario = api.load_scenario(path)
    assert api.load_scenario(scenario_toml(scenario)) == scenario
    assert api.load_scenario(scenario) == scenario  # a scenario, overridden with nothing


def test_a_bad_value_is_one_error_naming_the_key_and_the_reason() -> None:
    with pytest.raises(api.ScenarioError) as raised:
        api.load_scenario(PAPER, {"controller.K2": -1})
    assert raised.value.key == "controller.K2"
    assert "must be a finite number >= 0 N·s/m" in raised.value.reason
    assert str(PAPER) in raised.value.source and "controller.K2=-1" in raised.value.source
    with pytest.raises(api.ScenarioError, match="no such file"):
        api.load_scenario(ROOT / "no_such.toml")
    text = api.load_scenario("duration_s = 2\n[controller]\nK1 = 300.0\n")
    assert (text.duration_s, text.controller.K1, text.name) == (2.0, 300.0, "scenario")


def test_a_run_gives_the_commands_summary_and_its_trace(tmp_path: Path) -> None:
    scenario = api.load_scenario(PAPER, SHORT)
    result = api.run(scenario, out=tmp_path / "api", report=True)
    assert main(["run", str(PAPER), "--mode", "offline", "--set", "duration_s=1", "--out",
                 str(tmp_path / "cli"), "--quiet", "--no-report"]) == 0
    written = json.loads((tmp_path / "api" / "summary.json").read_text())
    assert written == json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert {"recording.mcap", "summary.json", "scenario.toml", "report.png"} <= {
        p.name for p in (tmp_path / "api").iterdir()}
    # The trace is on the tick grid t_k = k h, from 0 to the duration, and the recording holds it.
    trace = result.trace
    assert np.allclose(trace.time_s, np.arange(scenario.ticks + 1) * scenario.tick_s)
    again = api.read_recording(result.recording)
    assert np.array_equal(again.trace.slave_position_m, trace.slave_position_m)
    # The scenario the folder keeps is the one that ran.
    assert api.load_scenario(tmp_path / "api" / "scenario.toml") == scenario
    # Without a folder nothing is written, and the figures are the same.
    alone = api.run(scenario)
    assert (alone.recording, alone.out) == (None, None)
    assert alone.summary == result.summary
    assert result.summary.stable and math.isclose(result.summary.duration_s, 1.0)
    # The phase lock is the slave's clock of a real-time run: offline it is refused, as on the command line.
    with pytest.raises(ValueError, match="phase_lock"):
        api.run(scenario, phase_lock=True)


def test_salvage_rewrites_a_cut_off_recording_and_refuses_journals_it_cannot_match(tmp_path: Path) -> None:
    result = api.run(api.load_scenario(PAPER, SHORT), out=tmp_path / "run")
    data = result.recording.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    readable = api.read_recording(cut)
    assert readable.truncated
    salvaged = scenarios.salvage(cut, tmp_path / "fixed.mcap")
    assert salvaged.messages == readable.messages_read and salvaged.merged is None
    fixed = api.read_recording(tmp_path / "fixed.mcap")
    assert not fixed.truncated and fixed.messages_read == readable.messages_read
    # An offline run has no stations' journals: none can be matched to it, and a folder that is not one
    # is named.
    with pytest.raises(api.RecordingError, match="not a real-time recording of a pair"):
        scenarios.salvage(cut, tmp_path / "again.mcap", [tmp_path])
    with pytest.raises(api.RecordingError, match="no-logs: no such directory"):
        scenarios.salvage(cut, tmp_path / "again.mcap", [tmp_path / "no-logs"])
    assert not (tmp_path / "again.mcap").exists()


def test_the_typed_summary_has_every_key_of_summary_json() -> None:
    scenario = api.load_scenario(PAPER, SHORT)
    keys = set(summarize(api.run(scenario).trace, scenario, "offline"))
    fields = {field.name for field in dataclasses.fields(api.Summary)}
    # ``interrupted`` comes from the runtime; ``failure`` only from a real-time run.
    assert fields == keys | {"interrupted", "failure"}


def test_a_sweep_varies_what_it_is_asked_to_and_the_delay_costs_transparency(tmp_path: Path) -> None:
    scenario = api.load_scenario(PAPER, SHORT)
    delays = "link.master_to_slave.delay_ms,link.slave_to_master.delay_ms"
    result = api.sweep(scenario, {"plant.slave_mass_kg": [0.5, 2.0], delays: [0, 20, 60]}, jobs=1,
                       out=tmp_path)
    assert len(result.rows) == 6 and (tmp_path / "sweep.csv").exists()
    assert all(row["link.master_to_slave.delay_ms"] == row["link.slave_to_master.delay_ms"]
               for row in result.rows)
    for mass in ("0.5", "2.0"):
        errors = [row["displayed_rmse_N"] for row in result.rows if row["plant.slave_mass_kg"] == mass]
        # The display lags F_E by the feedback's delay: a 0.5 N, 1 Hz sine shown d late errs by about
        # 0.5 sqrt(2) sin(pi d / 1 s) N RMS, so the error grows with the delay.
        assert errors == sorted(errors) and errors[0] < errors[-1] / 5, errors
    with pytest.raises(api.ScenarioError, match=r"plant\.slave_mass_kg"):
        api.sweep(scenario, {"plant.slave_mass_kg": [1.0, -1.0]}, out=tmp_path / "bad")


def test_the_report_figure_is_the_one_of_report_png() -> None:
    result = api.run(api.load_scenario(PAPER, SHORT))
    figure = api.plot_report(result)
    assert len(figure.axes) >= 6  # six panels (one has a twin axis for the phase)
    import matplotlib.pyplot as plt

    plt.close(figure)


def test_the_api_document_is_what_the_docstrings_give() -> None:
    from scenarios.api_docs import main as api_docs

    assert api_docs(["--check"]) == 0, "docs/api.md is out of date: run python -m scenarios.api_docs"


def _example(*args: str) -> subprocess.CompletedProcess[str]:
    environment = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, *args], cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env=environment, check=False)


def test_the_examples_run(tmp_path: Path) -> None:
    scan = _example("examples/k2_scan.py", "--duration-s", "0.5", "--out", str(tmp_path / "k2.png"))
    assert scan.returncode == 0, scan.stderr
    assert (tmp_path / "k2.png").stat().st_size > 0 and scan.stdout.count("stable True") == 4
    study = _example("examples/delay_study.py", "--duration-s", "0.5", "--out", str(tmp_path / "delays"))
    assert study.returncode == 0, study.stderr
    assert (tmp_path / "delays" / "sweep.csv").exists()
    friction = _example("examples/friction_study.py", "--duration-s", "0.5", "--out", str(tmp_path / "f.png"))
    assert friction.returncode == 0, friction.stderr
    assert (tmp_path / "f.png").stat().st_size > 0 and "switching_fc" in friction.stdout
    api.run(api.load_scenario(PAPER, SHORT), out=tmp_path / "run")
    read = _example("examples/read_recording.py", str(tmp_path / "run" / "recording.mcap"))
    assert read.returncode == 0, read.stderr
    assert "paper_example, offline" in read.stdout and (tmp_path / "run" / "recording.png").exists()


def test_the_ten_line_script_of_the_api_document_runs(tmp_path: Path) -> None:
    text = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    script = text.split("```python\n", 1)[1].split("```", 1)[0]
    assert len(script.strip().splitlines()) <= 10
    (tmp_path / "script.py").write_text(script.replace('"scenarios/paper_example.toml"', repr(str(PAPER))))
    ran = subprocess.run([sys.executable, "script.py"], cwd=tmp_path, capture_output=True, text=True,
                         timeout=300, env={**os.environ, "MPLBACKEND": "Agg"}, check=False)
    assert ran.returncode == 0, ran.stderr
    assert (tmp_path / "slave_positions.png").stat().st_size > 0
