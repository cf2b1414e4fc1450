"""Real-time recordings as Foxglove reads them: foxglove-check passes, two runs of one scenario have the
same topics, and publish times line up with the recorder's clock even when a station's clock is off."""

from __future__ import annotations

import statistics

import pytest

from common.messages import SLAVE_FEEDBACK, key
from scenarios.realtime import run_realtime
from scenarios.recording.reader import RecordingScan
from tests.conftest import PAPER, paper
from tests.foxglove import foxglove_check

pytestmark = pytest.mark.realtime

HOUR_NS = 3_600 * 10**9
#: Published to received on loopback, typically (the median), with a loaded machine's stalls.
LINE_UP_NS = 50_000_000


def test_two_real_time_runs_have_the_same_topics_pass_foxglove_check_and_line_up(tmp_path) -> None:
    scenario = paper("duration_s=2")
    topics, slave_offsets = [], []
    runs = (("first", {}), ("slave_an_hour_ahead", {"slave": ["--clock-offset-ms", "3600000"]}))
    for run_name, extra in runs:
        out = tmp_path / run_name
        run = run_realtime(PAPER, ["duration_s=2"], scenario, out, station_args=extra)
        assert run.failure is None, run.failure
        foxglove_check(run.recording, tmp_path)
        scan = list(RecordingScan(run.recording))
        topics.append({r.key for r in scan})
        feedback = [r for r in scan if r.key == key("paper_example", SLAVE_FEEDBACK)]
        # Once the stations have measured their clocks' offset, the slave's publish times are on the
        # master's (here: the recorder's) wall clock, whatever the slave's own says.
        settled = feedback[len(feedback) // 2:]
        slave_offsets.append(statistics.median(abs(r.publish_time_ns - r.log_time_ns) for r in settled))
        if extra:
            assert all(r.message.wall_ns - r.log_time_ns > HOUR_NS // 2 for r in settled)
    assert topics[0] == topics[1] and all(t.startswith("teleop/paper_example/") for t in topics[0])
    assert max(slave_offsets) < LINE_UP_NS, slave_offsets
