"""Read a recording (a run's, or one that teleop-record made of stations on two hosts): figures and plot.

Run from the repository's root: ``.venv/bin/python examples/read_recording.py RECORDING.mcap``; it prints
the summary's main figures and the stations' state changes, and writes the report's figure beside it.
A recording of a hand-started pair comes from ``teleop-record --pair ID -e ENDPOINT --out FILE.mcap``
(docs/commands.md).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # a file, not a window: the script also runs on a host without a display

from scenarios import plot_report, read_recording
from scenarios.report.summary import summarize


def main() -> None:
    """Read the recording, print its figures, write its report's figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("recording", type=Path, help="an MCAP recording")
    args = parser.parse_args()
    recording = read_recording(args.recording)
    if recording.truncated:
        print(f"{args.recording} was cut off ({recording.problem}): reading its complete chunks")
    summary = summarize(recording.trace, recording.scenario, recording.mode)
    print(f"{recording.scenario.name}, {recording.mode}, pair {recording.pair}: "
          f"{len(recording.trace)} samples, stable {summary['stable']}")
    print(f"  tracking RMSE {summary['tracking_rmse_m']:.4g} m, "
          f"estimate RMSE {summary['estimate_rmse_N']:.4g} N, "
          f"displayed RMSE {summary['displayed_rmse_N']:.4g} N")
    for station, record in recording.trace.stations.items():
        for at_s, change in record.changes:
            print(f"  {station} at {at_s:.3f} s: {change}")
    figure = args.recording.with_suffix(".png")
    plot_report(recording).savefig(figure, dpi=90)
    print(f"wrote {figure}")


if __name__ == "__main__":
    main()
