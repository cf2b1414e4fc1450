"""The live view (``teleop-scenario run --live``) as a client that is not ours sees it: the recording's
channels and schemas advertised, and the run's messages at its rate, each valid against its schema."""

from __future__ import annotations

import json
import time

import jsonschema
import pytest
from mcap.reader import make_reader

from runtime.transport import free_loopback_port
from tests.conftest import PAPER, cli_process
from tests.live_client import Received, listen, open_client

pytestmark = pytest.mark.realtime

RATE_HZ = 1000.0  # the paper example's
DAY_NS = 86_400 * 10**9
#: What the client subscribes to: the control streams and the stations' statuses, as a layout would.
SUBSCRIBED = {f"teleop/paper_example/{name}" for name in
              ("master/state", "slave/feedback", "master/status", "slave/status")}


def _recorded(path) -> tuple[dict[str, bytes], dict[str, int]]:
    """The recording's channels (topic to schema) and its message count per topic."""
    with path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    schemas = {c.topic: summary.schemas[c.schema_id].data for c in summary.channels.values()}
    counts = {summary.channels[i].topic: n for i, n in summary.statistics.channel_message_counts.items()}
    return schemas, counts


def test_the_live_view_serves_the_recording_s_channels_and_the_run_s_messages(tmp_path) -> None:
    port = free_loopback_port()
    received = Received()
    with cli_process("run", str(PAPER), "--out", str(tmp_path), "--no-report", "--quiet",
                     "--set", "duration_s=3", "--live", str(port)) as proc:
        with open_client(port, timeout_s=60) as client:
            while proc.poll() is None:
                listen(client, 0.5, received, SUBSCRIBED)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == 0, err
    now_ns = time.time_ns()
    schemas, counts = _recorded(tmp_path / "recording.mcap")
    advertised = {c["topic"]: c for c in received.channels.values()}
    # The same channels as the recording, with the same schemas, as JSON with JSON Schema.
    assert set(advertised) == set(schemas)
    for topic, channel in advertised.items():
        assert (channel["encoding"], channel["schemaEncoding"]) == ("json", "jsonschema")
        assert json.loads(channel["schema"]) == json.loads(schemas[topic]), topic
    states = received.messages["teleop/paper_example/master/state"]
    # Connected before the stations started, the client got (nearly) every master state recorded...
    assert len(states) >= 0.95 * counts["teleop/paper_example/master/state"], (len(states), counts)
    # ...at the run's rate, stamped in Unix time...
    times_ns = [t for t, _ in states]
    rate_hz = (len(states) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9)
    assert 0.9 * RATE_HZ <= rate_hz <= 1.1 * RATE_HZ, rate_hz
    assert abs(times_ns[-1] - now_ns) < DAY_NS
    # ...and every message of every topic validates against the schema advertised with it.
    for topic, messages in received.messages.items():
        validator = jsonschema.Draft202012Validator(json.loads(advertised[topic]["schema"]))
        for _, message in messages:
            validator.validate(message)
    assert {t for t, m in received.messages.items() if m} == SUBSCRIBED
    # The stations' liveliness, as status messages of the server.
    shown = " | ".join(s["message"] for s in received.statuses)
    assert "master station up" in shown and "slave station up" in shown, shown
