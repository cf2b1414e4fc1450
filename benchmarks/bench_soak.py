"""Soak benchmark: a real-time scenario for a long time, and what it leaves behind.

Runs a scenario (the paper example by default) as ``teleop-scenario run --mode realtime`` would, for
``--minutes`` (default 10), and reports:

- the resident memory (VmRSS) of every process at the start (``--warmup-s`` into the run, once imports
  and buffers have settled) and near the end (the last sample before 99 % of the run: the master's exit
  loads code pages into every process, about 1 MiB, which is not growth), and the growth per minute as
  a least-squares slope over every sample between, for all of VmRSS and for its anonymous part
  (RssAnon: the heap; one-off jumps such as zstd enlarging its workspace show in the first-to-last
  figure far more than in the slope);
- each station's ticks and deadline misses (from its last Status of the run), per 10,000 ticks, and
  the floor the host set for them: the misses of two bare deadline loops (:mod:`benchmarks.floor`),
  ``--floor-s`` (default 60) before the run and as long after it;
- per link direction, the control messages sent, delivered and dropped by the emulator (dropped ones
  only by the scenario's own impairment: the paper example has none, so any drop is a loss);
- the recording's completeness: for every station stream and epoch, the sequence numbers from the
  first to the last recorded, and how many of them are missing (lost somewhere between the station and
  the file) or repeated, and how many the recorder took from the stations' journals because it had not
  received them.

Run: ``.venv/bin/python -m benchmarks.bench_soak [--minutes 10] [--scenario FILE] [--out DIR]
[--floor-s S]``. The figures depend on the machine's load: run it with nothing else running.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from benchmarks.floor import bare_loop_misses, describe_floor
from common.scenario_file import load_scenario
from scenarios.faults.evidence import STATIONS, gather
from scenarios.realtime import PHASE_LOCKED, run_realtime
from scenarios.recording.commands import recording_summary
from scenarios.recording.reader import read_recording

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper_example.toml"
#: How often the processes' memory is sampled.
SAMPLE_EVERY_S = 10.0


#: Memory is sampled until this fraction of the run (see the module docstring).
SAMPLE_UNTIL_FRACTION = 0.99


def rss_kib(pid: int) -> tuple[int, int] | None:
    """VmRSS and RssAnon of a process in KiB (None once it has exited)."""
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                      if ":" in line)
        return int(fields["VmRSS"].split()[0]), int(fields["RssAnon"].split()[0])
    except (OSError, ValueError, KeyError):
        return None


def slope_mib_per_min(samples: list[tuple[float, int, int]], column: int) -> float:
    """The least-squares growth of one column of the samples, in MiB per minute (NaN for fewer than 2)."""
    if len(samples) < 2:
        return float("nan")
    minutes = np.array([s[0] for s in samples]) / 60.0
    mib = np.array([s[column] for s in samples]) / 1024.0
    return float(np.polyfit(minutes, mib, 1)[0])


class MemorySampler:
    """Samples the run's processes (from ``logs/processes.json``) as the runner's progress callback."""

    def __init__(self, out: Path, duration_s: float, warmup_s: float) -> None:
        self._listing = out / "logs" / "processes.json"
        self._duration_s, self._warmup_s = duration_s, warmup_s
        self._next_s = warmup_s
        #: Per process: (seconds into the run, VmRSS KiB, RssAnon KiB).
        self.samples: dict[str, list[tuple[float, int, int]]] = {}
        self._start = time.monotonic()
        self._printed = 0.0

    def __call__(self, fraction: float) -> None:
        """Sample if due, and print the progress every minute."""
        elapsed = time.monotonic() - self._start
        if elapsed - self._printed >= 60.0:
            self._printed = elapsed
            print(f"  {elapsed / 60:.0f} min of {self._duration_s / 60:.0f} ({fraction:.0%})", flush=True)
        if elapsed < self._next_s or fraction >= SAMPLE_UNTIL_FRACTION:
            return
        self._next_s = elapsed + SAMPLE_EVERY_S
        try:
            pids = json.loads(self._listing.read_text())
        except (OSError, json.JSONDecodeError):
            return
        for name, pid in pids.items():
            kib = rss_kib(pid)
            if kib is not None:
                self.samples.setdefault(name, []).append((elapsed, *kib))


def main() -> None:
    """Run the soak and print its figures."""
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the run (default 10)")
    parser.add_argument("--scenario", type=Path, default=PAPER, help="the scenario (default: paper example)")
    parser.add_argument("--warmup-s", type=float, default=10.0,
                        help="when the first memory sample is taken (default 10 s)")
    parser.add_argument("--out", type=Path, default=Path("runs/soak"), help="output directory (runs/soak)")
    parser.add_argument("--phase-lock", action="store_true",
                        help="lock the slave's ticks to the master's arrivals (run --phase-lock)")
    parser.add_argument("--floor-s", type=float, default=60.0,
                        help="how long the bare loops run before and after the soak (default 60 s; 0: not)")
    args = parser.parse_args()
    if args.floor_s < 0:
        parser.error(f"--floor-s must be 0 or more, not {args.floor_s:g}")
    duration_s = args.minutes * 60.0
    overrides = [f"duration_s={duration_s:g}"]
    scenario = load_scenario(args.scenario, overrides)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"soak: {scenario.name} in real time for {args.minutes:g} min, into {args.out}", flush=True)
    floors = [describe_floor(bare_loop_misses(args.floor_s))] if args.floor_s else []
    sampler = MemorySampler(args.out, duration_s, args.warmup_s)
    started = time.monotonic()
    run = run_realtime(args.scenario, overrides, scenario, args.out, progress=sampler,
                       station_args=PHASE_LOCKED if args.phase_lock else None)
    wall_s = time.monotonic() - started
    print(f"ran {wall_s:.0f} s; {'failed: ' + run.failure if run.failure else 'no process failed'}")
    if args.floor_s:
        floors.append(describe_floor(bare_loop_misses(args.floor_s)))
    evidence = gather(run.recording)
    summary = recording_summary(read_recording(run.recording))

    print("\nmemory (VmRSS, and its anonymous part RssAnon), growth in MiB/min")
    print(f"  {'process':14} {'start MiB':>10} {'end MiB':>9} {'first-to-last':>14} {'slope':>7} "
          f"{'anon slope':>11}")
    for name, samples in sampler.samples.items():
        (t0, first, _), (t1, last, _) = samples[0], samples[-1]
        rate = (last - first) / 1024 / ((t1 - t0) / 60) if t1 > t0 else float("nan")
        print(f"  {name:14} {first / 1024:10.1f} {last / 1024:9.1f} {rate:14.3f} "
              f"{slope_mib_per_min(samples, 1):7.3f} {slope_mib_per_min(samples, 2):11.3f}")

    print("\nstations (their last Status)")
    for station in STATIONS:
        status = evidence.last_status.get(station)
        if status is None:
            print(f"  {station}: no Status recorded")
            continue
        per_10k = 1e4 * status.deadline_misses / max(status.ticks, 1)
        print(f"  {station:7} {status.ticks} ticks, {status.deadline_misses} deadline misses "
              f"({per_10k:.1f} per 10k), lateness p99 {status.lateness_p99_us:.0f} us (last second), "
              f"{sum(count for _, count in status.rejected.items())} rejected")
    for when, floor in zip(("before", "after"), floors, strict=False):
        print(f"  the host's floor {when} the run: {floor}")

    print("\nlink (control streams, the emulator's decisions)")
    for direction, figures in summary["link"].items():
        print(f"  {direction:16} sent {figures['sent']}, delivered {figures['delivered']}, "
              f"dropped {figures['dropped']}, latency p50 {figures['latency_ms']['p50']:.3f} ms, "
              f"p99 {figures['latency_ms']['p99']:.3f} ms")

    gaps = evidence.gaps(evidence.last_ns + 1)
    recorded = sum(len(seqs) for seqs, _ in evidence.received.values())
    print("\nrecording")
    print(f"  {evidence.messages} messages ({recorded} from the stations), "
          f"{gaps.missing} missing, {gaps.repeated} repeated: "
          f"{100.0 * recorded / max(recorded + gaps.missing, 1):.4f} % complete; "
          f"{gaps.sender_dropped} control messages never left their sender; "
          f"{evidence.recovered_from_journals} recovered from the stations' journals (the network or the "
          "recorder lost them)"
          + (" (cut off: " + evidence.problem + ")" if evidence.truncated else ""))
    for line in gaps.where:
        print(f"    {line}")
    print(f"\nsummary: stable {summary['stable']}, tracking RMSE {summary['tracking_rmse_m']:.4g} m, "
          f"estimate RMSE {summary['estimate_rmse_N']:.4g} N")


if __name__ == "__main__":
    main()
