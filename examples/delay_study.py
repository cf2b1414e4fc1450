"""How the link's delay costs transparency: the displayed-force error at each round trip, by slave mass.

Both directions take the same delay (one axis of the sweep). Run from the repository's root:
``.venv/bin/python examples/delay_study.py`` (prints a table; the sweep's files are in ``--out``).
"""

from __future__ import annotations

import argparse

from scenarios import load_scenario, sweep

DELAYS = "link.master_to_slave.delay_ms,link.slave_to_master.delay_ms"


def main() -> None:
    """Run the sweep and print its table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=10.0, help="length of each run (default 10 s)")
    parser.add_argument("--out", default="runs/delay_study", help="the sweep's folder")
    args = parser.parse_args()
    scenario = load_scenario("scenarios/paper_example.toml", {"duration_s": args.duration_s})
    result = sweep(scenario, {"plant.slave_mass_kg": [0.1, 1.0, 10.0], DELAYS: [0, 10, 50, 100]},
                   out=args.out)
    print(f"{'m_S [kg]':>9} {'delay [ms]':>11} {'displayed RMSE [N]':>19} {'stable':>7}")
    for row in result.rows:
        print(f"{row['plant.slave_mass_kg']:>9} {row['link.master_to_slave.delay_ms']:>11} "
              f"{row['displayed_rmse_N']:>19.4f} {row['stable']!s:>7}")
    print(f"wrote {result.out / 'sweep.csv'} and {result.out / 'sweep.png'}")


if __name__ == "__main__":
    main()
