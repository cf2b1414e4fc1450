"""Speed of the sampled drive offline: the 10 s paper example on a 20 kHz drive against the ideal drive.

Prints, for this machine and this run, the wall time of the paper example offline without a recording
(``scenarios.offline.run_offline``, the single-run engine) with the ideal drive (the baseline, measured in
the same run) and with sampled drives of ``--rates`` Hz (K0 = 1000 N s/m, stable at 0.1 kg from 5 kHz),
its ratio to real time, the ratio to the ideal drive's time, and what a drive sample costs beyond the
ideal drive's tick. The target: at least 20x real time at 20 kHz.

Run: ``.venv/bin/python -m benchmarks.bench_sampled_drive [--repeats N]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from common.scenario_file import load_scenario
from scenarios.offline import run_offline

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"


def wall_s(overrides: list[str], repeats: int) -> float:
    """The best wall time of ``repeats`` offline runs of the paper example with the overrides."""
    scenario = load_scenario(PAPER, ["controller.K0=1000", *overrides])
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        run_offline(scenario)
        best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    """Measure and print."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="repeats of each run; the best is kept")
    parser.add_argument("--rates", default="5000,20000", help="drive rates in Hz, comma-separated")
    args = parser.parse_args()
    ideal = wall_s([], args.repeats)
    print(f"ideal drive: {ideal:.3f} s for 10 s = {10 / ideal:.0f}x real time (baseline)")
    for rate in (float(r) for r in args.rates.split(",")):
        sampled = wall_s(["drive.kind=sampled", f"drive.rate_hz={rate}"], args.repeats)
        extra_us = (sampled - ideal) / (10 * rate) * 1e6
        print(f"sampled drive at {rate / 1e3:g} kHz: {sampled:.3f} s = {10 / sampled:.1f}x real time, "
              f"{sampled / ideal:.1f}x the ideal drive's time, {extra_us:.2f} us a sample beyond it")


if __name__ == "__main__":
    main()
