"""Real-time figures of the two stations (issue: stations over Zenoh).

1. Loop lateness (p50, p99, max) and deadline misses of both stations over ``--seconds`` (default 60)
   while both run on loopback, once with SCHED_FIFO and once without.
2. One-way latency from master to slave: from the master's publish to the slave's arrival callback
   and to the tick that uses the sample (the slave's own measures, taken on its estimate of the master's
   clock, less that estimate's error: both stations read one clock here), against a raw zenoh-python
   ping-pong between two processes, measured in the same run with the same QoS (half the round trip).

3. The floor the machine sets, right before each run of the stations: two bare deadline loops at once
   (:mod:`benchmarks.floor`: the stations' own ticker, a 50 µs busy tick, no zenoh and no other thread),
   under SCHED_FIFO, for ``--seconds``; their misses are what this host's scheduling costs a loop that
   does nothing else, against which the stations' are judged.

4. The cost of the phase lock's aim, which one tick in :data:`runtime.phase_lock.UPDATE_TICKS` pays on
   top of its work, against the period (in this process, on a window of synthetic leads).

5. With ``--load N``, all of it beside N CPU-bound processes (started first, stopped at the end), so
   that a user can see what a busy host costs; each run also says how often the slave's watchdog
   tripped (the slave's safe entries other than the run's end, from its Status transitions).

Run: ``.venv/bin/python -m benchmarks.bench_stations [--seconds 60] [--load N]`` (as root for
SCHED_FIFO). The figures vary with the machine's load; compare within one run.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import zenoh

from benchmarks.floor import bare_loop_misses, describe_floor
from common.messages import MASTER_STATUS, SLAVE_FEEDBACK, SLAVE_STATUS, MasterState, Status
from runtime.phase_lock import UPDATE_TICKS, PhaseLock
from runtime.transport import StreamClass, declare_publisher
from runtime.transport import free_loopback_port as free_port
from tests.stations import Processes, collector, station_args

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
#: How long the slave may take to end after the master did, before it is stopped with SIGINT.
SLAVE_END_S = 5.0
FINAL = re.compile(
    r"stopped after (\d+) ticks .*?p50 (\d+) us, p99 (\d+) us, max (\d+) us; (\d+) deadline misses"
)
#: The station's count of its misses by cause (runtime.ticker.DeadlineTicker.miss_causes).
CAUSES = re.compile(r"misses by cause: ([^;]*)")
#: The runs of the stations, by name: (SCHED_FIFO, the slave phase-locked).
CONFIGURATIONS = {"fifo-locked": (True, True), "fifo": (True, False), "normal-locked": (False, True)}

PONG = """
import sys, time, zenoh
from common.messages import MasterState
from runtime.transport import StreamClass, declare_publisher
c = zenoh.Config(); c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%d"]')
with zenoh.open(c) as s:
    pub = declare_publisher(s, "bench/pong", StreamClass.CONTROL, MasterState)
    s.declare_subscriber("bench/ping", zenoh.handlers.Callback(lambda smp: pub.put(smp.payload.to_bytes()),
                                                               indirect=False))
    print("ready", flush=True)
    sys.stdin.read()
"""


def raw_ping_pong_us(count: int = 5000, rate_hz: float = 1000.0) -> np.ndarray:
    port = free_port()
    pong = subprocess.Popen([sys.executable, "-c", PONG % port], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert pong.stdout is not None and pong.stdout.readline().strip() == "ready"
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/endpoints", f'["tcp/127.0.0.1:{port}"]')
        rtts: list[int] = []
        sent: dict[bytes, int] = {}
        with zenoh.open(config) as session:
            def on_pong(sample: zenoh.Sample) -> None:
                payload = sample.payload.to_bytes()
                if payload in sent:
                    rtts.append(time.monotonic_ns() - sent.pop(payload))

            session.declare_subscriber("bench/pong", zenoh.handlers.Callback(on_pong, indirect=False))
            # Declared as a station's control stream is, encoding included.
            publisher = declare_publisher(session, "bench/ping", StreamClass.CONTROL, MasterState)
            time.sleep(1.0)
            for i in range(count):
                payload = i.to_bytes(8, "big") * 8  # 64 bytes, like a control message
                sent[payload] = time.monotonic_ns()
                publisher.put(payload)
                time.sleep(1.0 / rate_hz)
            time.sleep(0.5)
        return np.array(rtts) / 2e3
    finally:
        pong.kill()
        pong.wait()


def _on_one_clock_ms(status: Status, field: str) -> float:
    """A Status figure (ms) taken on the peer's clock, less the station's error on that clock."""
    return getattr(status, field) - status.clock_offset_ns / 1e6


def run_pair(seconds: float, fifo: bool, lock: bool = True) -> dict:
    pair = f"bench-{int(time.time())}-{fifo}-{lock}"
    slave_port, master_port, sink_port = free_port(), free_port(), free_port()
    extra = ["--duration-s", str(seconds)] + ([] if fifo else ["--no-sched-fifo"])
    procs = Processes()
    try:
        with collector(pair, sink_port) as sink:
            procs.start("slave", "slave_station.station",
                        *station_args(PAPER, pair, slave_port, [sink_port], *extra,
                                      *(["--phase-lock"] if lock else [])))
            procs.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, sink_port], *extra))
            result = {"slave_signalled": False}
            for role in ("master", "slave"):
                if role == "slave":
                    try:
                        procs.procs["slave"].wait(timeout=SLAVE_END_S)
                    except subprocess.TimeoutExpired:
                        # The master's last state (which ends the slave's run) was lost: the slave holds
                        # safely, as it should, until it is stopped.
                        procs.procs["slave"].send_signal(signal.SIGINT)
                        result["slave_signalled"] = True
                code, err = procs.output(role, timeout_s=seconds + 120)
                match = FINAL.search(err)
                if code != 0 or not match:
                    raise RuntimeError(f"{role} failed ({code}): {err}")
                ticks, p50, p99, worst, misses = map(int, match.groups())
                result[role] = (ticks, p50, p99, worst, misses)
                causes = CAUSES.search(err)
                result[f"{role}_causes"] = causes.group(1) if causes else "not reported"
            time.sleep(0.3)
            feedback = sink.get(SLAVE_FEEDBACK)
            statuses = sink.get(SLAVE_STATUS)
            master_statuses = sink.get(MASTER_STATUS)
    finally:
        procs.stop_all()
    first_use: dict[int, int] = {}
    for f in feedback:
        if f.valid and f.master_seq >= 0 and f.master_seq not in first_use:
            first_use[f.master_seq] = f.mono_ns - f.master_mono_ns
    result["use_us"] = np.array(list(first_use.values())) / 1e3
    trips = {entry for s in statuses for entry in s.transitions if "-> safe: no master state" in entry}
    result["watchdog_trips"] = len(trips)
    # The slave takes its latencies on its estimate of the master's clock. Both read one host's monotonic
    # clock here, so the estimate's error (the estimated offset itself, the true one being 0) is taken
    # out of each Status's figures: the latencies are those of the one clock.
    synced = [s for s in statuses if s.round_trip_ns > 0]
    offsets = [s.clock_offset_ns / 1e6 for s in synced]
    result["offset_us"] = float(np.median(offsets)) * 1e3 if offsets else float("nan")
    arrival = [_on_one_clock_ms(s, "latency_p50_ms") for s in synced if math.isfinite(s.latency_p50_ms)]
    result["arrival_p50_us"] = float(np.median(arrival)) * 1e3 if arrival else float("nan")
    # Each Status gives its period's p50 and p99 (100 ticks): their medians, and the worst p99. The loop
    # delay is the master's, on its own clock.
    for name, source, field, read in (("use", synced, "use_latency", _on_one_clock_ms),
                                      ("loop", master_statuses, "loop_delay", getattr)):
        p50s = [read(s, f"{field}_p50_ms") for s in source if getattr(s, f"{field}_p50_ms") > 0]
        p99s = [read(s, f"{field}_p99_ms") for s in source if getattr(s, f"{field}_p99_ms") > 0]
        result[f"{name}_p50_us"] = float(np.median(p50s)) * 1e3 if p50s else float("nan")
        result[f"{name}_p99_us"] = float(np.median(p99s)) * 1e3 if p99s else float("nan")
        result[f"{name}_worst_p99_us"] = float(np.max(p99s)) * 1e3 if p99s else float("nan")
    return result


@contextlib.contextmanager
def cpu_load(processes: int) -> Iterator[None]:
    """Keep ``processes`` CPU-bound processes spinning for the duration of the block."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"], start_new_session=True)
                for _ in range(processes)]
    try:
        yield
    finally:
        for spinner in spinners:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(spinner.pid, signal.SIGKILL)
            spinner.wait()


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seconds", type=float, default=60.0, help="operating time per run (default 60)")
    parser.add_argument("--load", type=int, default=0, metavar="N",
                        help="CPU-bound processes running beside everything (default 0)")
    parser.add_argument("--only", choices=tuple(CONFIGURATIONS), action="append", default=[],
                        help="run only this configuration (repeatable; default: all three)")
    args = parser.parse_args()
    if args.load < 0:
        parser.error(f"--load must be 0 or more, not {args.load}")
    with cpu_load(args.load):
        if args.load:
            print(f"beside {args.load} CPU-bound process(es) on {os.cpu_count()} cores")
        measure(args.seconds, [CONFIGURATIONS[name] for name in args.only] or list(CONFIGURATIONS.values()))


def lock_aim_us(ticks: int = 20_000) -> np.ndarray:
    """The cost (us) of each of the phase lock's aims over ``ticks`` ticks of jittered arrivals."""
    period_ns = 1_000_000
    lock, rng, costs = PhaseLock(period_ns), np.random.default_rng(0), []
    for k in range(ticks):
        deadline = 10**9 + k * period_ns
        lock.arrived(deadline - 60_000 + int(rng.normal(0, 20_000)), deadline)
        start = time.perf_counter_ns()
        lock.shift_ns()
        if (k + 1) % UPDATE_TICKS == 0:
            costs.append(time.perf_counter_ns() - start)
    return np.array(costs) / 1e3


def measure(seconds: float, configurations: list[tuple[bool, bool]]) -> None:
    """Print every figure of the module docstring, each run of the stations ``seconds`` long."""
    aims = lock_aim_us()
    print(f"the phase lock's aim (one tick in {UPDATE_TICKS}): median {np.median(aims):.0f} us, max "
          f"{aims.max():.0f} us, of a 1000 us period")
    raw = raw_ping_pong_us()
    print(f"raw zenoh ping-pong, half round trip: p50 {np.percentile(raw, 50):.0f} us, "
          f"p99 {np.percentile(raw, 99):.0f} us ({raw.size} exchanges)")
    half = np.percentile(raw, 50)
    for fifo, lock in configurations:
        label = ("SCHED_FIFO" if fifo else "normal") + (", phase lock" if lock else "")
        # Right before the run it judges: the host's scheduling changes within minutes.
        print(f"{label:16s} the host's floor: {describe_floor(bare_loop_misses(seconds))}")
        result = run_pair(seconds, fifo, lock)
        for role in ("master", "slave"):
            ticks, p50, p99, worst, misses = result[role]
            print(f"{label:16s} {role:6s}: {ticks} ticks, lateness p50 {p50} us, p99 {p99} us, "
                  f"max {worst} us, {misses} deadline misses ({misses / ticks * 1e4:.1f} per 10,000; "
                  f"by cause: {result[role + '_causes']})")
        use = result["use_us"]
        print(f"{label:16s} master->slave one-way: arrival p50 {result['arrival_p50_us']:.0f} us "
              f"({result['arrival_p50_us'] / half:.2f}x raw); publish-to-use (the slave's Status, "
              f"medians of its periods') p50 {result['use_p50_us']:.0f} us "
              f"({result['use_p50_us'] / half:.2f}x raw; "
              f"{result['use_p50_us'] - result['arrival_p50_us']:.0f} us of it in the slave, from arrival "
              f"to use), p99 {result['use_p99_us']:.0f} us (worst period "
              f"{result['use_worst_p99_us']:.0f} us); loop delay (the master's Status) p50 "
              f"{result['loop_p50_us']:.0f} us, p99 {result['loop_p99_us']:.0f} us; publish to the feedback "
              f"that echoes it p50 {np.percentile(use, 50):.0f} us; the slave's estimate of the master's "
              f"clock off by {result['offset_us']:+.0f} us (taken out of the figures above); slave "
              f"watchdog trips: "
              f"{result['watchdog_trips']}"
              + ("; the master's last state never reached the slave, which was stopped with SIGINT"
                 if result["slave_signalled"] else ""))


if __name__ == "__main__":
    main()
