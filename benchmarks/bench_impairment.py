"""Per-message cost of the link-impairment model, for a 1 kHz real-time emulator.

Prints, for this machine and this run, the cost of one ``send`` plus one ``deliver`` (messages 1 ms apart,
delivered as they fall due) for:
- no impairment (all defaults: the fast path);
- delay and jitter (20 ms, normal 5 ms), in order (the default) and with keep_order = false;
- full impairment: delay, pareto jitter, loss, Gilbert-Elliott, duplication, reordering, a schedule and
  outages;
against a baseline measured in the same run: a bare deque append and popleft per message, the least a
delaying link can do. Also the slowest single send + deliver of the full case, which includes drawing a
block of random numbers.

Run: ``.venv/bin/python benchmarks/bench_impairment.py [--messages N] [--repeats N]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import deque

from common.config import GilbertElliott, LinkChange, LinkDirection
from common.messages import MasterState, envelope
from scenarios.link.impairment import ImpairedLink

PERIOD_NS = 1_000_000

CASES = {
    "no impairment": LinkDirection(),
    "delay + jitter, in order": LinkDirection(delay_ms=20.0, jitter_ms=5.0, jitter_distribution="normal"),
    "delay + jitter, reordering": LinkDirection(delay_ms=20.0, jitter_ms=5.0, jitter_distribution="normal",
                                                keep_order=False),
    "full impairment": LinkDirection(
        delay_ms=20.0, jitter_ms=5.0, jitter_distribution="pareto", loss=0.05,
        gilbert_elliott=GilbertElliott(p=0.01, r=0.25), duplicate=0.02, reorder=0.02, reorder_gap=5,
        outages=[(3.0, 0.2), (7.0, 0.5)], schedule=[LinkChange(at_s=5.0, delay_ms=40.0, loss=0.1)],
    ),
}


def baseline_us(message: MasterState, messages: int) -> float:
    in_flight: deque[tuple[int, MasterState]] = deque()
    start = time.perf_counter()
    for tick in range(messages):
        now_ns = tick * PERIOD_NS
        in_flight.append((now_ns + 20 * PERIOD_NS, message))
        while in_flight and in_flight[0][0] <= now_ns:
            in_flight.popleft()
    return (time.perf_counter() - start) / messages * 1e6


def model_us(settings: LinkDirection, message: MasterState, messages: int) -> float:
    link = ImpairedLink("master_to_slave", settings, seed=0)
    send, deliver = link.send, link.deliver
    start = time.perf_counter()
    for tick in range(messages):
        now_ns = tick * PERIOD_NS
        send(message, now_ns)
        deliver(now_ns)
    return (time.perf_counter() - start) / messages * 1e6


def slowest_us(settings: LinkDirection, message: MasterState, messages: int) -> tuple[float, float]:
    link = ImpairedLink("master_to_slave", settings, seed=0)
    costs = []
    for tick in range(messages):
        now_ns = tick * PERIOD_NS
        start = time.perf_counter_ns()
        link.send(message, now_ns)
        link.deliver(now_ns)
        costs.append(time.perf_counter_ns() - start)
    costs.sort()
    return costs[int(0.999 * len(costs))] / 1e3, costs[-1] / 1e3


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--messages", type=int, default=10_000,
                        help="messages per measurement, 1 ms apart (default 10000)")
    parser.add_argument("--repeats", type=int, default=5, help="repeats of each measurement (default 5)")
    args = parser.parse_args()
    message = MasterState(**envelope(0, 0, 0), position_m=0.0, velocity_m_per_s=0.0,
                          operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0)

    baseline = statistics.median(baseline_us(message, args.messages) for _ in range(args.repeats))
    print(f"baseline: deque append + popleft             {baseline:7.2f} us per message")
    for name, settings in CASES.items():
        cost = statistics.median(model_us(settings, message, args.messages) for _ in range(args.repeats))
        label = f"{name}: send + deliver"
        print(f"{label:45s}{cost:7.2f} us per message   ({cost / baseline:.1f}x baseline)")
    p999, worst = slowest_us(CASES["full impairment"], message, args.messages)
    print(f"full impairment, one send + deliver: p99.9 {p999:.1f} us, max {worst:.1f} us")


if __name__ == "__main__":
    main()
