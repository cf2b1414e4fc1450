"""Speed of the batch engine against the single-run engine, measured in the same run.

Prints, for this machine and this run (on a shared machine only the ratios mean much), with the load
average at the start and before the sweep's line:
- a baseline, one numpy 2x18 matrix-vector product, for comparing machines;
- the single-run engine (:func:`scenarios.offline.run_offline`) on the paper example: us per tick;
- the batch engine on the same run alone, without a recording: events located by each run's own
  scalar flow (as ``run --mode offline`` does, the single run to the bit) and by the compiled
  bisection (as sweeps do), in times real time and against the single-run engine;
- the cost per run-tick of the batch engine (simulation and summary) for 1, 16, 256 and 4096 runs;
- ``teleop-scenario run scenarios/paper_example.toml --mode offline`` as a command, with and without its
  report, beside the interpreter's floor (starting Python and importing what the command needs);
- ``teleop-scenario sweep`` of 256 runs of 10 s (8 masses x 8 values of K2 x 4 seeds of 10 % loss), the
  whole command, in aggregate times real time.

Run: ``.venv/bin/python benchmarks/bench_batch.py [--scaling-duration-s S] [--sizes 1,16,256,4096]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.scenario_file import load_scenario
from scenarios.batch.engine import run_many, simulate, summary_of
from scenarios.offline import run_offline
from scenarios.report.summary import summarize

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper_example.toml"
LOSS = ROOT / "scenarios" / "loss_10pct.toml"
SCENARIO_COMMAND = str(Path(sys.executable).with_name("teleop-scenario"))


def timed(function: callable, repeats: int) -> float:
    """The median wall time of ``function()`` over ``repeats`` calls."""
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        walls.append(time.perf_counter() - start)
    return statistics.median(walls)


#: The commands run as a user's installation runs them: Python caches the modules' bytecode (its
#: default), whatever this shell says. With PYTHONDONTWRITEBYTECODE set, as on some CI machines, every
#: start compiles the project's ~90 modules again, about 0.1 s.
COMMAND_ENV = {name: value for name, value in os.environ.items() if name != "PYTHONDONTWRITEBYTECODE"}


def command(*args: str) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, children included) of the second of two runs of a command.

    The first run also writes the bytecode caches a fresh checkout lacks; the second is a user's every
    other run.
    """
    subprocess.run(args, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, env=COMMAND_ENV)
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(args, check=True, cwd=ROOT, stdout=subprocess.DEVNULL, env=COMMAND_ENV)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each in-process measurement")
    parser.add_argument("--sizes", default="1,16,256,4096", help="batch sizes of the scaling table")
    parser.add_argument("--scaling-duration-s", type=float, default=1.0,
                        help="length of each run of the scaling table (default 1 s)")
    args = parser.parse_args()
    paper = load_scenario(PAPER)
    seconds, ticks = paper.duration_s, paper.ticks

    # On a shared machine the other jobs' load is what the figures vary with most: it is printed with them.
    print(f"load average (1, 5, 15 min): {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    matrix, vector = np.random.default_rng(0).random((2, 18)), np.random.default_rng(1).random(18)
    start = time.perf_counter()
    for _ in range(20000):
        matrix @ vector
    baseline_us = (time.perf_counter() - start) / 20000 * 1e6
    print(f"baseline: numpy 2x18 matrix @ vector                      {baseline_us:8.2f} us")

    single = timed(lambda: summarize(run_offline(paper).trace, paper, "offline"), 1)
    print(f"single-run engine, paper example {seconds:g} s:               {single:8.3f} s wall, "
          f"{seconds / single:6.0f}x real time, {single / ticks * 1e6:.2f} us a tick")
    simulate([paper])  # the compiled loops are loaded from their cache once per process
    simulate([paper], events="compiled")
    for events in ("scalar", "compiled"):
        wall = timed(lambda events=events: summary_of(simulate([paper], events=events)[0]), args.repeats)
        print(f"batch engine, the same run alone, {events:8s} events:     {wall:8.3f} s wall, "
              f"{seconds / wall:6.0f}x real time, {single / wall:5.1f}x the single-run engine")

    print(f"batch engine, cost per run-tick (simulation and summary, runs of {args.scaling_duration_s:g} s "
          "of the 10 % loss scenario over seeds, compiled events, 2 threads):")
    per_tick_single = single / ticks
    for size in [int(s) for s in args.sizes.split(",")]:
        # Seeds: one model for all the runs, so that the table shows the stepping, not the model building.
        runs = [load_scenario(LOSS, [f"duration_s={args.scaling_duration_s}", f"seed={seed}"])
                for seed in range(size)]
        run_ticks = sum(r.ticks + 1 for r in runs)
        start = time.perf_counter()
        run_many(runs, threads=2, events="compiled")
        wall = time.perf_counter() - start
        print(f"  {size:5d} runs: {wall / run_ticks * 1e9:8.0f} ns a run-tick ({wall:7.2f} s wall), "
              f"{per_tick_single / (wall / run_ticks):6.1f}x the single-run engine's cost a tick, "
              f"{size * args.scaling_duration_s / wall:7.0f}x real time in aggregate")

    floor = command(sys.executable, "-c",
                    "import numba, scipy.linalg, scenarios.batch.fast, scenarios.run_command")
    print(f"interpreter floor (python, numpy, scipy, numba, the command's modules): "
          f"{floor[0]:.2f} s wall, {floor[1]:.2f} s cpu")
    with tempfile.TemporaryDirectory() as out:
        for extra in ([], ["--no-report"]):
            wall, cpu = command(SCENARIO_COMMAND, "run", str(PAPER), "--mode", "offline", "--out", out,
                                "--quiet", *extra)
            label = "without report.png" if extra else "with recording and report.png"
            print(f"teleop-scenario run paper_example --mode offline, {label}: {wall:.2f} s wall, "
                  f"{cpu:.2f} s cpu (target: under 1.5 s of wall time with the report)")
        wall, cpu = command(SCENARIO_COMMAND, "sweep", str(LOSS), "--set",
                            "plant.slave_mass_kg=0.1,0.2,0.5,1,2,3,5,10", "--set",
                            "controller.K2=0,0.5,1,1.5,2,3,4,5", "--set", "seed=0,1,2,3", "--out", out,
                            "--quiet")
    simulated = 256 * 10.0
    print(f"load average (1, 5, 15 min): {', '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print(f"teleop-scenario sweep, 256 runs of 10 s: {wall:.2f} s wall, {cpu:.2f} s cpu, "
          f"{simulated / wall:.0f}x real time in aggregate (target 2000x; the single-run engine on "
          f"{os.cpu_count()} cores: {os.cpu_count() * seconds / single:.0f}x)")


if __name__ == "__main__":
    main()
