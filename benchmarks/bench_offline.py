"""Speed of the core logic and of the offline runtime (issue: core library).

Prints, for this machine and this run:
- the cost of one slave-core tick and one master-core tick, in microseconds (median of repeats);
- the cost of a tick that locates a mode change inside it (the paper example's master entering and
  leaving its operator's saturation; the force-limited slave of ``compare_force_limited.toml``), which a
  real-time tick must fit in its period, against the period;
- the wall time of the paper example offline (10 s at 1 kHz) and its ratio to real time;
- the offline sweep throughput: a grid of ``--sweep-runs`` runs of the paper example over K2 and the
  slave's mass through ``teleop-scenario sweep``'s own code on every core, in simulated seconds per
  wall-clock second (issue 4's target: 2000x on 2 cores), against the single run's rate times the cores;
- as a baseline measured in the same run, the cost of one bare 2x18 numpy matrix-vector product, so
  that figures from different machines can be compared.

Run: ``.venv/bin/python benchmarks/bench_offline.py [--repeats N]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from common.scenario_file import load_scenario
from master_station.core import MasterCore
from scenarios.offline import run_offline
from scenarios.sweeps import default_jobs, run_sweep
from slave_station.core import SlaveCore

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
FORCE_LIMITED = PAPER.with_name("compare_force_limited.toml")
#: A tick this many times the median tick is one that located a mode change.
EVENT_FACTOR = 10


def per_tick_us(step: callable, ticks: int) -> float:
    start = time.perf_counter()
    for _ in range(ticks):
        step()
    return (time.perf_counter() - start) / ticks * 1e6


def event_ticks_us(scenario_path: Path, station: str, ticks: int = 3000) -> np.ndarray:
    """The cost (us) of each tick that locates a mode change, in a closed loop of both cores."""
    scenario = load_scenario(scenario_path)
    master, slave = MasterCore(scenario), SlaveCore(scenario)
    costs = []
    for _ in range(min(ticks, scenario.ticks)):
        x_m, v_m, _ = master.state
        start = time.perf_counter()
        master.step(slave.display_force_N)
        between = time.perf_counter()
        slave.step(x_m, v_m)
        costs.append(between - start if station == "master" else time.perf_counter() - between)
    costs_us = np.array(costs) * 1e6
    return costs_us[costs_us > EVENT_FACTOR * np.median(costs_us)]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--repeats", type=int, default=5, help="repeats of each measurement (default 5)")
    parser.add_argument("--ticks", type=int, default=20000, help="ticks per core measurement (default 20000)")
    parser.add_argument("--sweep-runs", type=int, default=16,
                        help="runs of the sweep measurement (default 16)")
    args = parser.parse_args()
    scenario = load_scenario(PAPER)

    matrix, vector = np.random.default_rng(0).random((2, 18)), np.random.default_rng(1).random(18)
    baseline = statistics.median(
        per_tick_us(lambda: matrix @ vector, args.ticks) for _ in range(args.repeats)
    )

    slave_us, master_us = [], []
    for _ in range(args.repeats):
        slave = SlaveCore(scenario)
        slave_us.append(per_tick_us(lambda s=slave: s.step(0.1, 0.05), args.ticks))
        master = MasterCore(scenario)
        master_us.append(per_tick_us(lambda m=master: m.step(0.3), args.ticks))

    period_us = 1e6 / scenario.timing.rate_hz
    events = {label: event_ticks_us(path, station) for label, path, station in (
        ("master core, a tick locating a saturation (paper example)", PAPER, "master"),
        ("slave core, a tick locating a force limit (force-limited)", FORCE_LIMITED, "slave"))}

    walls = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        run_offline(scenario)
        walls.append(time.perf_counter() - start)
    wall = statistics.median(walls)

    print(f"baseline: numpy 2x18 matrix @ vector        {baseline:8.2f} us")
    print(f"slave core, one tick (paper example)        {statistics.median(slave_us):8.2f} us"
          f"   ({statistics.median(slave_us) / baseline:.1f}x baseline)")
    print(f"master core, one tick (paper example)       {statistics.median(master_us):8.2f} us"
          f"   ({statistics.median(master_us) / baseline:.1f}x baseline)")
    for label, costs in events.items():
        if costs.size:
            print(f"{label}: {costs.size} such ticks, median {np.median(costs):.0f} us, max "
                  f"{costs.max():.0f} us ({costs.max() / period_us:.2f} of the {period_us:g} us period)")
    print(f"offline paper example, {scenario.duration_s:g} s at {scenario.timing.rate_hz:g} Hz: "
          f"{wall:.3f} s wall, {scenario.duration_s / wall:.0f}x real time "
          f"({wall / scenario.ticks * 1e6:.1f} us per tick, both stations and messages)")

    jobs = default_jobs()
    masses = [f"{m:g}" for m in np.geomspace(0.2, 5.0, max(1, args.sweep_runs // 4))]
    sets = [f"controller.K2={','.join(['0.5', '1', '2', '4'][:min(4, args.sweep_runs)])}",
            f"plant.slave_mass_kg={','.join(masses)}"]
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        rows = run_sweep(PAPER, sets, Path(out), jobs)
        sweep_wall = time.perf_counter() - start
    simulated = len(rows) * scenario.duration_s
    print(f"offline sweep, {len(rows)} runs of {scenario.duration_s:g} s on {jobs} workers: "
          f"{sweep_wall:.2f} s wall, "
          f"{simulated / sweep_wall:.0f}x real time in aggregate (target 2000x; {jobs} x the single run: "
          f"{jobs * scenario.duration_s / wall:.0f}x)")


if __name__ == "__main__":
    main()
