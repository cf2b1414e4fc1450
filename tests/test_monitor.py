"""teleop-monitor's view of a pair, rendered from Status messages and liveliness."""

from __future__ import annotations

import math

from common.messages import Rejections, Status, Time, envelope
from common.wire import encode
from runtime.monitor import Monitor, StationView, render

S = 10**9


def _status(station: str, state: str, **changes: object) -> Status:
    fields: dict[str, object] = dict(
        station=station, state=state, sched_fifo=True, ticks=12_000, deadline_misses=3,
        lateness_p50_us=2.0, lateness_p99_us=18.0, lateness_max_us=1200.0, lateness_histogram=[],
        accepted=11_000, rejected=Rejections(stale=2, malformed=1), latency_p50_ms=0.21,
        latency_p99_ms=0.4, clock_offset=Time.from_ns(-12_345_678), round_trip=Time.from_ns(350_000),
        peer_epoch="1", transitions=["123 waiting -> running: valid feedback from the slave"])
    fields.update(changes)
    return Status(**envelope(1, 0, 0, "ab"), **fields)


def _row(text: str, station: str) -> list[str]:
    return next(line.split() for line in text.splitlines() if line.startswith(station + " "))


def test_each_station_s_row_shows_its_state_timing_latency_offset_and_rejections() -> None:
    views = {"master": StationView(True, _status("master", "running"), 10 * S),
             "slave": StationView(False, _status("slave", "safe", latency_p50_ms=math.nan), 10 * S)}
    text = render("lab1", views, 10 * S + S // 10)
    master = _row(text, "master")
    assert master[:5] == ["master", "up", "running", "12000", "3"]
    assert "2/18/1200" in master and "0.21/0.40" in master
    # The peer's clock 12.346 ms behind, known to half the 0.35 ms round trip.
    assert "-12.346" in master and "±0.175" in master
    assert "1 malformed, 2 stale" in " ".join(master)
    slave = _row(text, "slave")
    assert slave[:3] == ["slave", "gone", "safe"] and "-/0.40" in slave  # a NaN median shows as "-"
    assert "master: last change waiting -> running: valid feedback from the slave" in text


def test_a_station_never_heard_of_and_an_old_status_say_so() -> None:
    views = {"master": StationView(), "slave": StationView(True, _status("slave", "running"), 0)}
    text = render("lab1", views, 5 * S)
    assert _row(text, "master")[:3] == ["master", "?", "-"] and "no status yet" in text
    assert "running (5 s ago)" in text


def test_the_monitor_keeps_each_station_s_newest_status_and_its_presence() -> None:
    monitor = Monitor("lab1")
    assert not monitor.complete()
    monitor.on_presence("master", True)
    monitor.on_presence("slave", True)
    monitor.on_status(encode(_status("master", "running")))
    monitor.on_status(b"garbage")
    assert not monitor.complete()
    monitor.on_status(encode(_status("slave", "safe")))
    assert monitor.complete() and "slave    up  safe" in monitor.snapshot()
    monitor.on_presence("slave", False)
    assert not monitor.complete()
