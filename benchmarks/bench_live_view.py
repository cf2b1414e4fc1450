"""Live-view benchmark: whether a connected Foxglove client slows the stations, and what it receives.

Runs the paper example in real time (as ``teleop-scenario run --mode realtime``) for ``--seconds``
(default 10), alternately without the live view and with it (``--live``) and a client connected from the
start: a Foxglove WebSocket client written from the protocol's specification (``tests.live_client``),
in this process, subscribed to the control streams and the stations' statuses, as a layout would be.
For each run it prints both stations' deadline misses (their last Status) and, with the client, the
fraction of the recorded control messages (``master/state`` and ``slave/feedback``) the client received.

Run: ``.venv/bin/python -m benchmarks.bench_live_view [--seconds 10] [--repeat 2] [--out DIR]``. The
figures depend on the machine's load: run it with nothing else running.
"""

from __future__ import annotations

import argparse
import threading
from pathlib import Path

from common.messages import MASTER_STATE, MASTER_STATUS, SLAVE_FEEDBACK, SLAVE_STATUS, key
from common.scenario_file import load_scenario
from runtime.pair import pair_from_name
from runtime.transport import free_loopback_port
from scenarios.faults.evidence import STATIONS, gather
from scenarios.realtime import run_realtime
from tests.live_client import Received, listen, open_client

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
CONTROL = (MASTER_STATE, SLAVE_FEEDBACK)


def _client(port: int, received: Received, done: threading.Event, topics: set[str]) -> None:
    with open_client(port, timeout_s=60) as client:
        while not done.is_set():
            listen(client, 0.2, received, topics)


def one_run(seconds: float, out: Path, live: bool) -> dict[str, float]:
    """One run; the stations' deadline misses and, with the live view, the fraction the client got."""
    scenario = load_scenario(PAPER, [f"duration_s={seconds:g}"])
    pair = pair_from_name(scenario.name)
    received, done = Received(), threading.Event()
    port = free_loopback_port() if live else None
    client = None
    if port is not None:
        topics = {key(pair, name) for name in (*CONTROL, MASTER_STATUS, SLAVE_STATUS)}
        client = threading.Thread(target=_client, args=(port, received, done, topics), daemon=True)
        client.start()
    try:
        run = run_realtime(PAPER, [f"duration_s={seconds:g}"], scenario, out, live_port=port)
    finally:
        done.set()
        if client is not None:
            client.join(timeout=10)
    if run.failure:
        raise SystemExit(f"the run failed: {run.failure}")
    evidence = gather(run.recording)
    figures: dict[str, float] = {f"{s}_misses": evidence.deadline_misses.get(s, 0) for s in STATIONS}
    figures.update({f"{s}_ticks": evidence.ticks.get(s, 0) for s in STATIONS})
    if live:
        recorded = {name: sum(len(seqs) for (stream, _), (seqs, _) in evidence.received.items()
                              if stream == name) for name in CONTROL}
        got = {name: len(received.messages[key(pair, name)]) for name in CONTROL}
        figures["delivered"] = sum(got.values()) / max(1, sum(recorded.values()))
        figures.update({f"{name} delivered": got[name] / max(1, recorded[name]) for name in CONTROL})
    return figures


def main() -> None:
    """Run the benchmark and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="each run's duration_s (default 10)")
    parser.add_argument("--repeat", type=int, default=2, help="pairs of runs, alternating (default 2)")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_live_view"), help="where the runs go")
    args = parser.parse_args()
    print(f"{'run':<28} {'master misses':>14} {'slave misses':>13} {'control delivered':>18}")
    for i in range(args.repeat):
        for live in (False, True):
            name = f"{i + 1}: {'live view + client' if live else 'no live view'}"
            figures = one_run(args.seconds, args.out / f"{i}-{'live' if live else 'plain'}", live)
            delivered = f"{100 * figures['delivered']:.2f} %" if live else "-"
            print(f"{name:<28} {figures['master_misses']:>14.0f} {figures['slave_misses']:>13.0f} "
                  f"{delivered:>18}", flush=True)


if __name__ == "__main__":
    main()
