"""The paper's example at four values of the tracking damping K2: x_S(t) and the displayed force for each.

Run from the repository's root: ``.venv/bin/python examples/k2_scan.py`` (writes ``k2_scan.png``).
"""

from __future__ import annotations

import argparse

import matplotlib

matplotlib.use("Agg")  # a file, not a window: the script also runs on a host without a display
import matplotlib.pyplot as plt

from scenarios import load_scenario, run


def main() -> None:
    """Run the scan and write the figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=10.0, help="length of each run (default 10 s)")
    parser.add_argument("--out", default="k2_scan.png", help="the figure (default k2_scan.png)")
    args = parser.parse_args()
    fig, (positions, forces) = plt.subplots(2, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    for k2_Ns_per_m in (0.0, 1.0, 5.0, 20.0):
        scenario = load_scenario("scenarios/paper_example.toml",
                                 {"controller.K2": k2_Ns_per_m, "duration_s": args.duration_s})
        result = run(scenario)
        trace, summary = result.trace, result.summary
        label = f"K2 = {k2_Ns_per_m:g} N·s/m"
        positions.plot(trace.time_s, trace.slave_position_m, label=label)
        forces.plot(trace.time_s, trace.displayed_force_N, label=label)
        print(f"{label}: tracking RMSE {summary.tracking_rmse_m:.4f} m, displayed force RMSE "
              f"{summary.displayed_rmse_N:.4f} N, stable {summary.stable}")
    forces.plot(trace.time_s, trace.environment_force_N, "k--", label="true F_E")
    positions.set_ylabel("x_S [m]")
    forces.set_ylabel("displayed force [N]")
    forces.set_xlabel("t [s]")
    positions.legend()
    forces.legend()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
