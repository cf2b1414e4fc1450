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

#: Real-time processes: these tests run on their own, before the parallel part of the suite.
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


def _estop(action: str, pair: str, *flags: str, prefix: tuple[str, ...] = ()) -> subprocess.CompletedProcess:
    command = [*prefix, sys.executable, "-m", "runtime.estop", action, "--pair", pair, *flags]
    return subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)


def _both(state: str):
    def check(sink) -> bool:
        m, sl = sink.latest_status("master"), sink.latest_status("slave")
        return bool(m and sl and m.state == state and sl.state == state)
    return check


def test_emergency_stop_through_the_slave_holds_both_until_rearmed(processes) -> None:
    # The two-host setup of docs/commands.md on loopback: the master connects to the listening slave, and
    # the e-stop reaches the slave only; the slave passes the command on, and both acknowledge it.
    pair = f"estop-{uuid.uuid4().hex[:6]}"
    slave_port, master_port, sink_port = free_port(), free_port(), free_port()
    with collector(pair, sink_port) as sink:
        processes.start("slave", "slave_station.station", *station_args(PAPER, pair, slave_port, [sink_port]))
        processes.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, sink_port]))
        sink.wait_for(_both("running"), 30, "both running")
        engaged = _estop("engage", pair, "-e", f"tcp/127.0.0.1:{slave_port}", "--reason", "test")
        assert engaged.returncode == 0, engaged.stderr
        assert "acknowledged by master" in engaged.stderr and "now estop) and slave" in engaged.stderr, \
            engaged.stderr
        sink.wait_for(_both("estop"), 10, "both in the emergency stop")
        time.sleep(0.5)
        assert sink.latest_status("slave").state == "estop", "the stop must hold until re-armed"
        wrong = _estop("engage", "lab2", "-e", f"tcp/127.0.0.1:{slave_port}", "--timeout", "1")
        assert wrong.returncode == 1 and "no station of pair lab2" in wrong.stderr, wrong.stderr
        rearmed = _estop("rearm", pair, "-e", f"tcp/127.0.0.1:{slave_port}")
        assert rearmed.returncode == 0, rearmed.stderr
        sink.wait_for(_both("running"), 10, "both running again")


def test_emergency_stop_through_a_router_reaches_both(processes) -> None:
    pair = f"estop-{uuid.uuid4().hex[:6]}"
    router_port = free_port()
    router = ["--mode", "client", "-e", f"tcp/127.0.0.1:{router_port}"]
    processes.start("router", "runtime.router", "-l", f"tcp/127.0.0.1:{router_port}")
    common = ["--config", str(PAPER), "--pair", pair, "--quiet", *router]
    processes.start("slave", "slave_station.station", *common)
    processes.start("master", "master_station.station", *common)
    deadline = time.monotonic() + 30
    while True:  # the stations need a moment to start and meet through the router
        engaged = _estop("engage", pair, *router, "--timeout", "2")
        if engaged.returncode == 0 or time.monotonic() > deadline:
            break
    assert engaged.returncode == 0, engaged.stderr
    assert "acknowledged by master" in engaged.stderr and "and slave" in engaged.stderr, engaged.stderr


def test_emergency_stop_across_two_network_namespaces_reaches_both(processes) -> None:
    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    with two_hosts(214) as hosts:
        try:
            pair = "netns-estop"
            common = ["--config", str(PAPER), "--pair", pair, "--quiet"]
            slave_endpoint = f"tcp/{hosts.addr_a}:7447"
            processes.start("slave", "slave_station.station", *common, "-l", slave_endpoint,
                            prefix=hosts.prefix_a)
            processes.start("master", "master_station.station", *common, "-e", slave_endpoint,
                            prefix=hosts.prefix_b)
            deadline = time.monotonic() + 30
            while True:  # until both stations run and answer; from the master's host, through the slave
                engaged = _estop("engage", pair, "-e", slave_endpoint, "--timeout", "2",
                                 prefix=hosts.prefix_b)
                if engaged.returncode == 0 or time.monotonic() > deadline:
                    break
            assert engaged.returncode == 0, engaged.stderr
            assert "now estop) and slave" in engaged.stderr and "now estop) of pair" in engaged.stderr, \
                engaged.stderr
        finally:
            processes.stop_all()
