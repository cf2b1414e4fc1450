"""The recorder's speed: the rate it sustains with zero loss, and its CPU share, with both stations at 1 kHz.

1. A bare :class:`scenarios.recording.sink.McapSink` write loop in this process (the messages of an offline
   run of the paper example: master states, feedback, truth and link decisions): messages per second
   and microseconds per message, one ``write`` at a time and in batches of :data:`BATCH` through
   ``write_many`` (what the recorder's main thread does), the ceiling of what the recorder can write.
2. The recorder process (``python -m scenarios.recording.recorder``) with the two station processes at
   1 kHz on loopback (three 1 kHz streams plus status and clock pings, about 3 kHz): over ``--seconds`` of
   steady operation, the messages it recorded per second, the gaps in the sequence numbers of the
   three 1 kHz streams (the loss), and its CPU time (user + system, from ``/proc/<pid>/stat``) as a
   share of one core. Target: below 20 % of one core.
3. In the same window, two bare zenoh subscriber processes connected to the same stations, whose
   callbacks only read the key, the payload and the clock: the CPU share that receiving the same samples
   costs in Python before any decoding or writing. One receives as the recorder does (zenoh-python's
   callback thread, :data:`scenarios.recording.recorder.INDIRECT`), the floor under the recorder's figure; the
   other has zenoh's network thread call the callback directly, for comparison.

The stations publish their control streams with congestion control DROP, by design; on a loaded 2-vCPU
machine their zenoh threads are sometimes starved long enough for zenoh to drop a sample before it
leaves the station, which no recorder can see. By default the stations here block instead (a
``qos/publication`` override), so that a gap would be the recorder's; ``--drop`` keeps their QoS.

Run: ``.venv/bin/python -m benchmarks.bench_recorder [--seconds 10] [--drop]``. Figures vary with the
machine's load; compare within one run.
"""

from __future__ import annotations

import argparse
import itertools
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from common.messages import MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH
from common.scenario_file import load_scenario
from runtime.transport import free_loopback_port
from scenarios.offline import run_offline
from scenarios.recording.reader import RecordingScan
from scenarios.recording.recorder import INDIRECT
from scenarios.recording.sink import McapSink
from tests.stations import Processes, station_args

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
BLOCKING_QOS = '{qos: {publication: [{key_exprs: ["teleop/**"], config: {congestion_control: "block"}}]}}'
BARE_SUBSCRIBER = """
import signal, sys, threading, time, zenoh
c = zenoh.Config(); c.insert_json5("mode", '"peer"'); c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false"); c.insert_json5("listen/endpoints", '["tcp/127.0.0.1:%d"]')
stop = threading.Event(); signal.signal(signal.SIGTERM, lambda *a: stop.set())
count = [0]
def on_sample(sample):
    time.monotonic_ns(); str(sample.key_expr); sample.payload.to_bytes(); count[0] += 1
with zenoh.open(c) as session:
    session.declare_subscriber("teleop/%s/**", zenoh.handlers.Callback(on_sample, indirect=%s))
    print("ready", flush=True)
    while not stop.wait(0.01):
        pass
print(count[0], flush=True)
"""
#: The bare subscribers, by their callback's ``indirect``.
BARE_STYLES = {True: "on zenoh-python's callback thread", False: "called by zenoh's network thread"}
#: How long the stations run before the measured window opens.
WARM_UP_S = 1.0
#: About what the recorder takes from its queue at each drain (every 10 ms at 3 kHz).
BATCH = 30


class _Collect:
    def __init__(self) -> None:
        self.written: list = []

    def write(self, key: str, message: object, log_time_ns: int) -> None:
        self.written.append((key, message, log_time_ns))

    def close(self) -> None:
        pass


def bare_sink_rates(folder: Path) -> tuple[float, float, int]:
    """Messages per second of a bare McapSink loop, one write at a time and in batches; how many."""
    scenario = load_scenario(PAPER, ["duration_s=5"])
    collected = _Collect()
    run_offline(scenario, sinks=[collected])
    written = collected.written
    sink = McapSink(folder / "bare.mcap", scenario, mode="offline")
    start = time.perf_counter()
    for key, message, log_time_ns in written:
        sink.write(key, message, log_time_ns)
    sink.close()
    single = len(written) / (time.perf_counter() - start)
    sink = McapSink(folder / "batched.mcap", scenario, mode="offline")
    start = time.perf_counter()
    for first in range(0, len(written), BATCH):
        sink.write_many(written[first:first + BATCH])
    sink.close()
    return single, len(written) / (time.perf_counter() - start), len(written)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    # After the command name: state is field 3 of stat(5), utime 14 and stime 15.
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def recorder_run(folder: Path, seconds: float, drop: bool) -> dict[str, float]:
    """Run the recorder with both stations; its rate, loss and CPU share over the steady window."""
    pair = f"bench-{os.getpid()}"
    record_port, slave_port, master_port = (free_loopback_port() for _ in range(3))
    bare_ports = {indirect: free_loopback_port() for indirect in BARE_STYLES}
    recording = folder / "recording.mcap"
    zenoh_file = folder / "stations.json5"
    zenoh_file.write_text(BLOCKING_QOS)
    extra = () if drop else ("-c", str(zenoh_file))
    processes = Processes()
    try:
        recorder = processes.start("recorder", "scenarios.recording.recorder", "--pair", pair,
                                   "--out", str(recording), "--config", str(PAPER),
                                   "-l", f"tcp/127.0.0.1:{record_port}")
        bares = {indirect: subprocess.Popen([sys.executable, "-c", BARE_SUBSCRIBER % (port, pair, indirect)],
                                            stdout=subprocess.PIPE, text=True)
                 for indirect, port in bare_ports.items()}
        processes.procs.update({f"bare {BARE_STYLES[indirect]}": proc for indirect, proc in bares.items()})
        for name, proc in (("recorder", recorder), *((f"bare subscriber ({BARE_STYLES[i]})", p)
                                                      for i, p in bares.items())):
            readable, _, _ = select.select([proc.stdout], [], [], 30)
            if not readable or proc.stdout.readline().strip() != "ready":
                raise RuntimeError(f"the {name} did not start")
        listeners = [record_port, *bare_ports.values()]
        processes.start("slave", "slave_station.station",
                        *station_args(PAPER, pair, slave_port, listeners, *extra))
        processes.start("master", "master_station.station",
                        *station_args(PAPER, pair, master_port, [slave_port, *listeners], *extra))
        deadline = time.monotonic() + 30
        while recording.stat().st_size < 50_000:  # the stations take a second or two to start
            if time.monotonic() > deadline:
                raise RuntimeError("no messages reached the recorder")
            time.sleep(0.05)
        time.sleep(WARM_UP_S)
        start_ns = time.monotonic_ns()
        measured = {"cpu": recorder, **{f"bare_cpu {indirect}": proc for indirect, proc in bares.items()}}
        cpu_start = {name: cpu_seconds(proc.pid) for name, proc in measured.items()}
        time.sleep(seconds)
        end_ns = time.monotonic_ns()
        cpu = {name: cpu_seconds(proc.pid) - cpu_start[name] for name, proc in measured.items()}
        for proc in measured.values():
            proc.send_signal(signal.SIGTERM)
            proc.communicate(timeout=30)
    finally:
        processes.stop_all()
    seqs: dict[str, list[int]] = defaultdict(list)
    in_window = 0
    for recorded in RecordingScan(recording):
        seqs[recorded.key.split("/", 2)[2]].append(recorded.message.seq)
        in_window += start_ns <= recorded.log_time_ns < end_ns
    gaps = {name: sum(b - a - 1 for a, b in itertools.pairwise(seqs[name]) if b > a)
            for name in (MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH)}
    window_s = (end_ns - start_ns) / 1e9
    return {"rate": in_window / window_s, "window_s": window_s,
            **{name: seconds / window_s for name, seconds in cpu.items()},
            **{f"lost {name}": float(count) for name, count in gaps.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured window (default 10)")
    parser.add_argument("--drop", action="store_true", help="keep the stations' DROP congestion control")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        rate, batched, count = bare_sink_rates(Path(folder))
        print(f"bare McapSink write loop: {rate:,.0f} messages/s ({1e6 / rate:.1f} us/message, "
              f"{count} messages of an offline run); in batches of {BATCH}: {batched:,.0f} messages/s "
              f"({1e6 / batched:.1f} us/message)")
        figures = recorder_run(Path(folder), args.seconds, args.drop)
    lost = {k.removeprefix("lost "): int(v) for k, v in figures.items() if k.startswith("lost ")}
    verdict = "zero loss" if not any(lost.values()) else f"LOSS: {lost}"
    print(f"recorder with both stations at 1 kHz ({figures['window_s']:.1f} s window"
          f"{', stations with DROP QoS' if args.drop else ''}): {figures['rate']:,.0f} messages/s, "
          f"{verdict}; CPU {100 * figures['cpu']:.1f} % of one core (target < 20 %), "
          f"i.e. {1e6 * figures['cpu'] / figures['rate']:.0f} us of CPU per message; "
          f"that rate is {100 * figures['rate'] / rate:.1f} % of the bare write loop's")
    floor = figures[f"bare_cpu {INDIRECT}"]
    print(f"bare zenoh subscriber on the same stations, same window, receiving as the recorder does: CPU "
          f"{100 * floor:.1f} % of one core (receiving alone); the recorder's own work: "
          f"{100 * (figures['cpu'] - floor):.1f} % "
          f"({1e6 * (figures['cpu'] - floor) / figures['rate']:.0f} us per message)")
    direct = figures[f"bare_cpu {not INDIRECT}"]
    print(f"bare zenoh subscriber, {BARE_STYLES[not INDIRECT]}: CPU {100 * direct:.1f} % of one core "
          f"({direct / floor:.2f} x the recorder's way)")


if __name__ == "__main__":
    main()
