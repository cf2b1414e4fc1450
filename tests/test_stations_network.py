"""The stations across a real network link (two namespaces), with skewed clocks, and the e-stop."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid

import pytest

from runtime.transport import free_loopback_port as free_port
from tests.conftest import SCENARIOS
from tests.realtime_judging import OtherLoad
from tests.stations import collector, netns_unavailable, station_args, two_hosts

#: Real-time processes: these tests run after the parallel part of the suite, on an idle machine.
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_example.toml"
STALE_MS = 200.0  # safety.stale_ms of the paper example


def test_two_hosts_in_network_namespaces(processes) -> None:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    with two_hosts(213) as hosts:
        try:
            common = ["--config", str(PAPER), "--pair", "netns", "--quiet", "--duration-s", "2"]
            processes.start("slave", "slave_station.station", *common, "-l", f"tcp/{hosts.addr_a}:7447",
                            prefix=hosts.prefix_a)
            processes.start("master", "master_station.station", *common, "-e", f"tcp/{hosts.addr_a}:7447",
                            prefix=hosts.prefix_b)
            for role in ("slave", "master"):
                code, err = processes.output(role, timeout_s=60)
                assert code == 0, err
                assert "(2000 operating)" in err, err
        finally:
            processes.stop_all()


def test_latency_is_right_with_unsynchronised_clocks(processes) -> None:
    load = OtherLoad()
    pair = f"skew-{uuid.uuid4().hex[:6]}"
    slave_port, master_port, sink_port = free_port(), free_port(), free_port()
    skew_ms = 3_600_000.0  # the slave's clock runs an hour ahead
    with collector(pair, sink_port) as sink:
        processes.start("slave", "slave_station.station",
                        *station_args(PAPER, pair, slave_port, [sink_port], "--clock-offset-ms",
                                      str(skew_ms)))
        processes.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, sink_port]))

        def synced(s) -> bool:
            status = s.latest_status("slave")
            return bool(status and status.state == "running" and status.round_trip_ns > 0
                        and status.latency_p50_ms == status.latency_p50_ms)  # not NaN

        sink.wait_for(synced, 30, "a synchronised, running slave")
        time.sleep(1.0)
        status = sink.latest_status("slave")
    # The master's clock is an hour behind the slave's: the estimate must say so. An offset taken from
    # one ping exchange is within half its round trip of the truth (the NTP bound: the two clocks here
    # differ by exactly the skew), which a busy machine lengthens; on an idle one that is well under a
    # millisecond. The one-way latency must be loopback-sized (on a busy machine: not stale). A true
    # latency is never negative, but with an offset known only to within half the round trip the
    # estimated latency may fall below zero by at most that much.
    error_ms = abs(status.clock_offset_ns / 1e6 + skew_ms)
    half_round_trip_ms = status.round_trip_ns / 2e6
    assert error_ms <= half_round_trip_ms + 1e-3, (error_ms, half_round_trip_ms)
    idle = load.idle()
    assert error_ms <= 1.0 or not idle, (error_ms, f"other processes used {load.share():.0%}")
    assert -half_round_trip_ms <= status.latency_p50_ms < (5.0 if idle else STALE_MS)
    # Nothing stamped ahead of now by the estimate; nothing stale, but for a stall of a busy machine.
    assert status.rejected["from_future"] == 0
    assert status.rejected["stale"] == 0 or not idle


def test_emergency_stop_holds_both_until_rearmed(processes) -> None:
    pair = f"estop-{uuid.uuid4().hex[:6]}"
    slave_port, master_port, sink_port = free_port(), free_port(), free_port()
    with collector(pair, sink_port) as sink:
        processes.start("slave", "slave_station.station", *station_args(PAPER, pair, slave_port, [sink_port]))
        processes.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, sink_port]))

        def both(state: str):
            def check(s) -> bool:
                m, sl = s.latest_status("master"), s.latest_status("slave")
                return bool(m and sl and m.state == state and sl.state == state)
            return check

        sink.wait_for(both("running"), 30, "both running")
        estop = ["-e", f"tcp/127.0.0.1:{slave_port}", "-e", f"tcp/127.0.0.1:{master_port}", "--pair", pair]
        assert subprocess.run([sys.executable, "-m", "runtime.estop", "engage", *estop],
                              capture_output=True, timeout=60, check=False).returncode == 0
        sink.wait_for(both("estop"), 10, "both in the emergency stop")
        time.sleep(0.5)
        assert sink.latest_status("slave").state == "estop", "the stop must hold until re-armed"
        assert subprocess.run([sys.executable, "-m", "runtime.estop", "rearm", *estop],
                              capture_output=True, timeout=60, check=False).returncode == 0
        sink.wait_for(both("running"), 10, "both running again")
