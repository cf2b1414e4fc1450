"""The station processes over Zenoh on loopback: operation, start order, watchdog, hostile input."""

from __future__ import annotations

import math
import signal
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.messages import (
    MASTER_STATE,
    MASTER_STATUS,
    SLAVE_FEEDBACK,
    SLAVE_STATUS,
    SLAVE_TRUTH,
    MasterState,
    key,
)
from common.scenario_file import load_scenario
from common.wire import encode
from runtime.journal import index_records, journal_files, read_header
from runtime.transport import free_loopback_port as free_port
from runtime.transport import peer_config
from tests.conftest import SCENARIOS
from tests.realtime_judging import (
    Messages,
    OtherLoad,
    input_age_s,
    outside_stretches,
    safe_state_problems,
    stretches,
)
from tests.stations import Collector, Processes, collector, station_args

#: Real-time processes: these tests run on their own, before the parallel part of the suite.
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_example.toml"
LIGHT = SCENARIOS / "paper_light.toml"


def _pair() -> str:
    return f"test-{uuid.uuid4().hex[:8]}"


def _start(procs: Processes, role: str, config, pair: str, listen: int, connect: list[int], *extra: str):
    """Start a station that also connects to the test's collector (the last port in ``connect``)."""
    module = "master_station.station" if role == "master" else "slave_station.station"
    return procs.start(role, module, *station_args(config, pair, listen, connect, *extra))


def _published(sink: Collector) -> Messages:
    """Everything the stations published that the collector received."""
    names = (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, MASTER_STATUS, SLAVE_STATUS)
    return Messages.of(message for name in names for message in sink.get(name))


def _check_journals(directory: Path, pair: str, sink: Collector) -> None:
    """Each station's journal holds every message it sent, from seq 0 on, as the collector received them."""
    files = journal_files([directory])
    assert sorted(path.name.split("-")[0] for path in files) == ["master", "slave"]
    for path in files:
        data = path.read_bytes()
        header, start = read_header(data, path)
        assert header.pair == pair
        index = index_records(data, start)
        ends = index.offset + index.length
        for number, stream in enumerate(index.streams):
            rows = np.flatnonzero(index.stream == number)
            assert index.seq[rows].tolist() == list(range(rows.size)), f"{stream}: a seq missing or repeated"
            kept = {int(index.seq[row]): data[int(index.offset[row]):int(ends[row])] for row in rows}
            received = [m for m in sink.get(stream) if m.epoch == header.epoch]
            assert received, stream
            # As bytes: a Status's latencies are NaN before its first input, and NaN equals nothing.
            differ = [m.seq for m in received if kept.get(m.seq) != encode(m)]
            assert not differ, (stream, differ[:5], len(received))


def _both_running(sink) -> bool:
    master, slave = sink.latest_status("master"), sink.latest_status("slave")
    return bool(master and slave and master.state == "running" and slave.state == "running")


def test_stations_track_and_display_the_estimate(processes, tmp_path) -> None:
    load = OtherLoad()
    scenario = load_scenario(LIGHT)
    pair, slave_port, master_port, sink_port = _pair(), free_port(), free_port(), free_port()
    journals = ("--journal-dir", str(tmp_path))
    with collector(pair, sink_port) as sink:
        _start(processes, "slave", LIGHT, pair, slave_port, [sink_port], "--duration-s", "3", *journals)
        _start(processes, "master", LIGHT, pair, master_port, [slave_port, sink_port], "--duration-s", "3",
               *journals)
        for role in ("master", "slave"):
            code, err = processes.output(role, timeout_s=60)
            assert code == 0, err
            assert "stopped after" in err
        time.sleep(0.2)
        published = _published(sink)
    _check_journals(tmp_path, pair, sink)
    states, truth = published.master_states, published.truth
    running = [s for s in states if s.feedback_force_N != 0.0 or s.position_m != 0.0]
    assert len(running) > 2500, "the master published fewer than 2.5 s of operation"
    # A watchdog that a busy machine trips must have done the safe state right; the errors are judged
    # away from it (tests/realtime_judging.py).
    found = stretches(published)
    problems = safe_state_problems(published, found, scenario)
    assert not problems, problems
    # Same host, same monotonic clock: the true F_E at each master tick by interpolation.
    truth_t = np.array([m.mono_ns for m in truth], dtype=float)
    truth_f = np.array([m.environment_force_N for m in truth])
    master_ns = np.array([m.mono_ns for m in running], dtype=np.int64)
    master_t = master_ns.astype(float)
    displayed = np.array([m.feedback_force_N for m in running])
    skip = 20  # the first ticks, before the first memory update has reached the master
    inside = (master_t > truth_t[0]) & (master_t < truth_t[-1]) & (np.arange(master_t.size) >= skip)
    inside &= outside_stretches(master_ns, found, scenario)
    error = displayed[inside] - np.interp(master_t[inside], truth_t, truth_f)
    # The held value lags F_E by up to a period T, plus the age of the feedback: a loopback latency on an
    # idle machine (5 ms allowed), else what the master measured (p99 latency of each Status window, a
    # tick and its loop's lateness). |dF_E/dt| <= 0.5 * 2 pi N/s.
    slope = 0.5 * 2 * math.pi
    period, latency_allowance = 0.01, 0.005
    if load.idle():
        age = np.full(error.size, latency_allowance)
    else:
        age = np.fmax(latency_allowance, input_age_s(master_ns[inside], published.statuses["master"],
                                                     scenario.tick_s))
    # The 99th percentile: a single scheduling stall of the VM (a few ms, a few times a minute) makes
    # the displayed value briefly older than that, which is the watchdog's business, not this bound's.
    if error.size < 1000:
        pytest.skip(f"the machine was too busy to judge the run (its safe states were right): {error.size} "
                    f"ticks to judge; out of running: {found}")
    assert np.percentile(np.abs(error) / (slope * (period + age)), 99) <= 1.0, \
        (np.percentile(np.abs(error), 99), f"other processes used {load.share():.0%} of the machine")
    # Tracking: after 3 s a 0.1 kg slave is within a few millimetres of the master (offline: < 1 mm).
    final_master = running[-1].position_m
    final_slave = truth[-1].slave_position_m
    assert abs(final_master - 0.25) < 0.01
    assert abs(final_master - final_slave) < 0.005


@pytest.mark.parametrize("first", ["slave", "master"])
def test_start_order_does_not_matter(processes, first: str) -> None:
    pair, slave_port, master_port, sink_port = _pair(), free_port(), free_port(), free_port()
    with collector(pair, sink_port) as sink:
        if first == "slave":
            _start(processes, "slave", PAPER, pair, slave_port, [sink_port])
            time.sleep(1.5)
            _start(processes, "master", PAPER, pair, master_port, [slave_port, sink_port])
        else:
            _start(processes, "master", PAPER, pair, master_port, [slave_port, sink_port])
            time.sleep(1.5)
            _start(processes, "slave", PAPER, pair, slave_port, [sink_port])
        sink.wait_for(_both_running, 30, "both stations running")


def test_slave_holds_safely_when_master_dies_and_resumes_with_a_new_master(processes) -> None:
    load = OtherLoad()
    pair, slave_port, master_port, sink_port = _pair(), free_port(), free_port(), free_port()
    watchdog_ms = 50.0
    with collector(pair, sink_port) as sink:
        _start(processes, "slave", PAPER, pair, slave_port, [sink_port])
        master = _start(processes, "master", PAPER, pair, master_port, [slave_port, sink_port])
        sink.wait_for(_both_running, 30, "both stations running")
        time.sleep(1.0)
        first_epoch = sink.get(MASTER_STATE)[-1].epoch
        master.send_signal(signal.SIGKILL)
        master.wait(timeout=10)
        sink.wait_for(lambda s: s.latest_status("slave").state == "safe", 15, "the slave's safe state")
        time.sleep(0.5)
        states = sink.get(MASTER_STATE)
        feedback = sink.get(SLAVE_FEEDBACK)
        last_master_ns = max(m.mono_ns for m in states)
        invalid = [f for f in feedback if not f.valid and f.mono_ns > last_master_ns]
        assert invalid, "no invalid feedback after the master died"
        # The slave flags its feedback invalid within watchdog_ms plus a tick (1 ms) of the last
        # master state it could have received, plus the loopback latency: well under 5 ms on an idle
        # machine, else as the slave measured it (p99 of its Status window, a tick, its lateness).
        latency_ms = 5.0
        if not load.idle():
            measured = input_age_s(np.array([last_master_ns]), _published(sink).statuses["slave"], 1e-3)[0]
            latency_ms = max(latency_ms, float(np.nan_to_num(measured * 1e3)))
        assert (invalid[0].mono_ns - last_master_ns) / 1e6 <= watchdog_ms + 1.0 + latency_ms
        # ... and not before: the master state it held (which the feedback names) was watchdog_ms old.
        assert invalid[0].mono_ns - invalid[0].master_mono_ns >= watchdog_ms * 1e6
        # The hold is a spring K1 = 200 N/m with critical damping for the heaviest load,
        # D = 2 sqrt(K1 * 10 kg): F_E (|F_E| <= 0.5 N) deflects it by at most 0.5 / K1, and the velocity
        # it had when the master died carries it at most m v0 / D further.
        truth = [t for t in sink.get(SLAVE_TRUTH) if t.mono_ns >= invalid[0].mono_ns]
        v0 = abs(truth[0].slave_velocity_m_per_s)
        bound = 0.5 / 200.0 + 1.0 * v0 / (2 * math.sqrt(200.0 * 10.0)) + 2e-4
        held = [t.slave_position_m for t in truth]
        assert max(abs(x - held[0]) for x in held) <= bound, "the slave did not hold its position"
        # A new master: operation resumes under the new epoch.
        _start(processes, "master", PAPER, pair, master_port, [slave_port, sink_port])
        sink.wait_for(_both_running, 30, "both stations running again")
        new_epoch = sink.get(MASTER_STATE)[-1].epoch
        assert new_epoch != first_epoch
        sink.wait_for(lambda s: s.latest_status("slave").peer_epoch == new_epoch, 5,
                      "the new epoch at the slave")


def test_hostile_messages_are_counted_and_ignored(processes) -> None:
    load = OtherLoad()
    pair, slave_port, master_port, sink_port = _pair(), free_port(), free_port(), free_port()
    with collector(pair, sink_port) as sink:
        _start(processes, "slave", PAPER, pair, slave_port, [sink_port])
        _start(processes, "master", PAPER, pair, master_port, [slave_port, sink_port])
        sink.wait_for(_both_running, 30, "both stations running")
        time.sleep(0.5)
        genuine = sink.get(MASTER_STATE)[-1]
        good = encode(genuine)
        hostile = {
            "malformed": [b"\x00garbage", good[: len(good) // 2], b""],
            "wrong_version": [encode(_replace(genuine, schema_version=99))],
            "non_finite": [encode(_replace(genuine, position_m=math.nan, seq=genuine.seq + 10**9)),
                           encode(_replace(genuine, velocity_m_per_s=math.inf, seq=genuine.seq + 10**9))],
            # A replay of an old message of the live epoch: behind the stream.
            "out_of_order": [good],
        }
        before = sink.latest_status("slave").rejected
        with zenoh.open(peer_config(connect=[f"tcp/127.0.0.1:{slave_port}"])) as attacker:
            publisher = attacker.declare_publisher(key(pair, MASTER_STATE))
            time.sleep(0.5)
            for payloads in hostile.values():
                for payload in payloads:
                    publisher.put(payload)
                    time.sleep(0.01)
            time.sleep(0.5)

        def counted(s) -> bool:
            after = s.latest_status("slave").rejected
            return all(after[r] - before[r] >= len(p) for r, p in hostile.items())

        sink.wait_for(counted, 5, "every hostile message counted under its reason")
        if load.idle():
            assert sink.latest_status("slave").state == "running"
        else:  # a starved station may be riding through a stall: it comes back by itself
            sink.wait_for(lambda s: s.latest_status("slave").state == "running", 10, "the slave running")
        published = _published(sink)
    # Ignored: the slave never left running but for a watchdog that a stall of its genuine input
    # tripped, and then held as it should (its feedback names the master state it held).
    problems = safe_state_problems(published, stretches(published), load_scenario(PAPER))
    assert not problems, problems


def _replace(message: MasterState, **changes) -> MasterState:
    import msgspec

    return msgspec.structs.replace(message, **changes)
