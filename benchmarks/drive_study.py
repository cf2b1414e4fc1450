"""The paper example on a real drive: the best setting found per drive rate and encoder, over 0.1 to 10 kg.

For each drive rate and encoder resolution the study tries, on the paper example's sampled drive, two
methods:

``switching`` (the paper's estimate, ``K0 v`` at the end of phase 1):

- K0 at a half and a quarter of the largest K0 that the sampled loop's analysis finds stable over the mass
  range at that rate and filter (``certify``'s :func:`scenarios.stability.sampled.largest_stable_K0`): a
  sampled brake is stable only for about ``K0 h_d / m_min < 2``;
- phase 1 long enough for the heaviest load's estimate to converge, ``T0 = 5 m_max / K0`` (whole ticks),
  and T = 2 T0;
- the velocity filter off, at a tenth and at a fortieth of the drive rate.

``switching_fit`` (the force fitted to all of phase 1's samples, :mod:`common.phase_fit`): K0 at a half and
a quarter of the largest stable one without a filter, and (T0, T) of (5, 10), (8, 10), (20, 25) or (45, 50)
ms (the fit needs no convergence, so the period can stay near the paper's; a longer phase 1 averages a
coarse encoder's counts over more samples).

It runs each candidate at 0.1, 1 and 10 kg and keeps, per method, the one whose worst estimate RMSE is
lowest among those stable at every mass. Run from the repository's root: ``.venv/bin/python -m
benchmarks.drive_study`` (prints a Markdown table, draws ``--out``).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from itertools import product

import matplotlib.pyplot as plt

from scenarios import load_scenario, run
from scenarios.stability.sampled import largest_stable_K0

MASSES_KG = (0.1, 1.0, 10.0)
RATES_HZ = (1000.0, 4000.0, 10000.0, 20000.0)
ENCODERS_M = (1e-6, 1e-8)
K0_SHARES = (0.5, 0.25)
FILTER_SHARES = (0.0, 0.1, 0.025)
#: The tick of the paper example.
TICK_S = 1e-3


def drive_keys(rate_hz: float, encoder_m: float, filter_hz: float) -> dict[str, object]:
    """The ``[drive]`` overrides of one cell and filter."""
    return {"drive.kind": "sampled", "drive.rate_hz": rate_hz, "drive.encoder_resolution_m": encoder_m,
            "drive.velocity_filter_hz": filter_hz}


def phase_keys(k0: float) -> dict[str, object]:
    """K0, and T0 = 5 m_max / K0 in whole ticks with T = 2 T0."""
    ticks = max(1, math.ceil(5.0 * MASSES_KG[-1] / k0 / TICK_S))
    return {"controller.K0": k0, "controller.estimation_s": ticks * TICK_S,
            "controller.period_s": 2 * ticks * TICK_S}


def one_run(keys: dict[str, object]) -> tuple[bool, float, float]:
    """One offline run of the paper example: stable, estimate RMSE, tracking RMSE."""
    summary = run(load_scenario("scenarios/paper_example.toml", keys)).summary
    return summary.stable, summary.estimate_rmse_N, summary.tracking_rmse_m


#: switching_fit's phases, (T0, T) in seconds.
FIT_PHASES_S = ((0.005, 0.01), (0.008, 0.01), (0.02, 0.025), (0.045, 0.05))
METHODS = ("switching", "switching_fit")


def candidates(rate_hz: float, encoder_m: float, duration_s: float) -> list[dict[str, object]]:
    """The settings tried in one cell, both methods (see the module)."""
    found = []
    for share in FILTER_SHARES:
        filter_hz = share * rate_hz
        analysed = load_scenario("scenarios/paper_example.toml", drive_keys(rate_hz, encoder_m, filter_hz))
        k0_max = largest_stable_K0(analysed, list(MASSES_KG))
        if k0_max is None:
            continue
        common = {"duration_s": duration_s, **drive_keys(rate_hz, encoder_m, filter_hz)}
        found += [{**common, "controller.method": "switching", **phase_keys(k0_share * k0_max)}
                  for k0_share in K0_SHARES]
        if filter_hz == 0.0:
            found += [{**common, "controller.method": "switching_fit", "controller.K0": k0_share * k0_max,
                       "controller.estimation_s": t0, "controller.period_s": period}
                      for k0_share in K0_SHARES for t0, period in FIT_PHASES_S]
    return found


def main() -> None:
    """Run the study, print its table and draw its figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=10.0, help="length of each run (default 10 s)")
    parser.add_argument("--rates", default=",".join(f"{r:g}" for r in RATES_HZ),
                        help="drive rates in Hz, comma-separated")
    parser.add_argument("--encoders", default=",".join(f"{e:g}" for e in ENCODERS_M),
                        help="encoder resolutions in m, comma-separated")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1,
                        help="processes (default: all cores)")
    parser.add_argument("--out", default="runs/drive_study.png", help="the figure to write")
    args = parser.parse_args()
    rates = [float(r) for r in args.rates.split(",")]
    encoders = [float(e) for e in args.encoders.split(",")]
    started = time.perf_counter()
    cells = {(rate, q): candidates(rate, q, args.duration_s) for rate, q in product(rates, encoders)}
    jobs = [(cell, i, {**keys, "plant.slave_mass_kg": mass})
            for cell, tried in cells.items() for i, keys in enumerate(tried) for mass in MASSES_KG]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(one_run, [keys for _, _, keys in jobs]))
    by_candidate: dict[tuple, list[tuple[bool, float, float]]] = {}
    for (cell, i, _), result in zip(jobs, results, strict=True):
        by_candidate.setdefault((cell, i), []).append(result)
    print("| drive | encoder | method | K0 [N s/m] | T0 / T [ms] | filter [Hz] | estimate RMSE [N] at 0.1 / "
          "1 / 10 kg | tracking RMSE [mm] |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    best_rmse = {}
    for (rate, q), tried in cells.items():
        for method in METHODS:
            runs = {i: by_candidate[(rate, q), i] for i, keys in enumerate(tried)
                    if keys["controller.method"] == method}
            scored = [(max(r[1] for r in figures), i) for i, figures in runs.items()
                      if all(r[0] for r in figures)]
            head = f"| {rate / 1e3:g} kHz | {q * 1e9:g} nm | {method} |"
            if not scored:
                print(f"{head} - | - | - | none stable at every mass | - |")
                best_rmse[rate, q, method] = math.nan
                continue
            worst, i = min(scored)
            keys, figures = tried[i], by_candidate[(rate, q), i]
            best_rmse[rate, q, method] = worst
            print(f"{head} {keys['controller.K0']:.4g} | {keys['controller.estimation_s'] * 1e3:g} / "
                  f"{keys['controller.period_s'] * 1e3:g} | {keys['drive.velocity_filter_hz']:g} | "
                  + " / ".join(f"{r[1]:.3g}" for r in figures) + " | "
                  + " / ".join(f"{r[2] * 1e3:.3g}" for r in figures) + " |")
    print(f"\n{len(jobs)} runs of {args.duration_s:g} s in {time.perf_counter() - started:.0f} s")
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    for (q, method), style in zip(product(encoders, METHODS), ("o--", "o-", "s--", "s-"), strict=False):
        ax.plot([r / 1e3 for r in rates], [best_rmse[r, q, method] for r in rates], style,
                label=f"{method}, {q * 1e9:g} nm encoder")
    ax.axhline(0.05, color="black", ls=":", label="goal: 0.05 N")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("drive rate [kHz]")
    ax.set_ylabel("worst estimate RMSE, 0.1 / 1 / 10 kg [N]")
    ax.set_title("paper example on a sampled drive: the best setting found per cell", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(args.out, dpi=100)


if __name__ == "__main__":
    main()
