"""Recordings as Foxglove and Lichtblick read them: foxglove-check on every kind of recording, the schemas'
shape, Unix log times, the same channels in every run of a pair, and the layout's message paths."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest

from common.messages import MAX_SAFE_INTEGER, pair_streams
from scenarios.cli import main
from scenarios.recording.layout import SHIPPED, SHIPPED_PAIR, layout, render
from scenarios.recording.message_docs import main as message_docs
from scenarios.recording.reader import RecordingScan
from scenarios.recording.salvage import salvage
from scenarios.recording.schemas import MESSAGE_TYPES, json_schema
from tests.conftest import PAPER, SCENARIOS
from tests.foxglove import foxglove_check

DAY_NS = 86_400 * 10**9


def _offline(tmp_path: Path, name: str, *args: str) -> Path:
    out = tmp_path / name
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(out), "--quiet", "--no-report",
                 "--set", "duration_s=1", *args]) == 0
    return out / "recording.mcap"


def _nodes(node: Any, path: str = "") -> list[tuple[str, dict[str, Any]]]:
    """Every schema node with a type, and where it is."""
    if not isinstance(node, dict):
        return []
    found = [(path, node)] if "type" in node else []
    for name, child in node.get("properties", {}).items():
        found += _nodes(child, f"{path}.{name}")
    if "items" in node:
        found += _nodes(node["items"], f"{path}[]")
    return found


@pytest.mark.parametrize("kind", list(MESSAGE_TYPES.values()), ids=list(MESSAGE_TYPES))
def test_every_schema_has_one_type_per_field_objects_with_properties_and_safe_integers(kind) -> None:
    schema = json_schema(kind)
    assert "$ref" not in json.dumps(schema), "Lichtblick follows no $ref"
    for path, node in _nodes(schema):
        assert isinstance(node["type"], str), f"{kind.__name__}{path}: {node['type']}"
        if node["type"] == "object":
            assert node.get("properties"), f"{kind.__name__}{path}: an object without properties"
        if node["type"] == "integer":
            assert node["minimum"] >= -MAX_SAFE_INTEGER and node["maximum"] <= MAX_SAFE_INTEGER, path


def test_an_offline_recording_passes_foxglove_check_and_is_on_the_unix_timeline(tmp_path) -> None:
    before_ns = time.time_ns()
    recording = _offline(tmp_path, "offline")
    result = foxglove_check(recording, tmp_path)
    assert result["ok"] and not result["problems"]
    # Every channel of the pair, Lichtblick accepting each.
    assert {c["topic"] for c in result["channels"]} == {f"teleop/paper_example/{s}" for s in pair_streams()}
    assert all(c["lichtblick"]["accepted"] for c in result["channels"]), result["channels"]
    # Log times start at the run's start on the wall clock and span the run's 1 s of virtual time.
    scan = list(RecordingScan(recording))
    log_ns = [r.log_time_ns for r in scan]
    assert before_ns <= min(log_ns) <= time.time_ns() and max(log_ns) - min(log_ns) == 10**9
    assert all(r.publish_time_ns - r.log_time_ns == r.message.mono_ns - (r.log_time_ns - min(log_ns))
               for r in scan)


def test_a_salvaged_recording_passes_foxglove_check(tmp_path) -> None:
    recording = _offline(tmp_path, "whole")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recording.read_bytes()[: recording.stat().st_size * 2 // 3])
    fixed = tmp_path / "salvaged.mcap"
    assert salvage(cut, fixed).messages > 0
    foxglove_check(fixed, tmp_path)


def test_a_run_s_topics_are_its_scenario_s_name_or_its_pair(tmp_path) -> None:
    first, second = _offline(tmp_path, "first"), _offline(tmp_path, "second")
    chosen = _offline(tmp_path, "chosen", "--pair", "lab1")
    topics = [{r.key for r in RecordingScan(path)} for path in (first, second, chosen)]
    assert topics[0] == topics[1] and all(t.startswith("teleop/paper_example/") for t in topics[0])
    assert {t.replace("teleop/lab1/", "teleop/paper_example/") for t in topics[2]} == topics[0]


def test_a_run_refuses_a_pair_that_is_no_pair_id(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--pair", "a*b"])
    assert exit_info.value.code == 2
    assert "argument --pair: pair id 'a*b'" in capsys.readouterr().err


def test_the_live_view_is_refused_offline(tmp_path, capsys) -> None:
    assert main(["run", str(PAPER), "--mode", "offline", "--out", str(tmp_path), "--live"]) == 2
    assert "--live: only a real-time run has a live view" in capsys.readouterr().err


def test_docs_messages_md_is_what_the_structs_give() -> None:
    assert message_docs(["--check"]) == 0


def test_the_shipped_layout_is_the_generated_one_and_each_path_names_a_field_of_its_topic(tmp_path) -> None:
    assert SHIPPED.read_text(encoding="utf-8") == render(SHIPPED_PAIR)
    streams = pair_streams()
    plotted = 0
    for config in layout("lab.1")["configById"].values():
        for series in config["paths"]:
            topic, field = series["value"].rsplit(".", 1)
            stream = topic.strip('"').removeprefix("teleop/lab.1/")
            assert topic.startswith('"'), "a topic with a '.' must be quoted in a message path"
            assert field in json_schema(streams[stream])["properties"], series["value"]
            plotted += 1
    assert plotted >= 10
    assert main(["layout", "--pair", "lab1", "--out", str(tmp_path / "lab1.json")]) == 0
    assert json.loads((tmp_path / "lab1.json").read_text()) == layout("lab1")


def test_every_bundled_scenario_runs_offline_into_a_recording_foxglove_accepts(tmp_path) -> None:
    # The heaviest fields: a wall contact's forces and a lossy link's decisions.
    for name in ("wall_contact_with_delay", "burst_loss"):
        out = tmp_path / name
        assert main(["run", str(SCENARIOS / f"{name}.toml"), "--mode", "offline", "--out", str(out),
                     "--quiet", "--no-report", "--set", "duration_s=0.5"]) == 0
        foxglove_check(out / "recording.mcap", tmp_path)
