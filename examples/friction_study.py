"""What friction does to each method's estimate, and what a nominal friction model 50 % off gives back.

The bundled ``scenarios/friction.toml`` (the paper example on a joint with 0.2 N Coulomb, 0.3 N stiction
and 1 N s/m viscous friction): the compensated methods with their model scaled from 0.5 to 1.5 times the
true friction, beside the plain methods and the frictionless switching estimate. Run from the
repository's root: ``.venv/bin/python examples/friction_study.py`` (prints a table, draws ``--out``).
"""

from __future__ import annotations

import argparse

import matplotlib.pyplot as plt

from scenarios import load_scenario, run

SCALES = (0.5, 0.75, 1.0, 1.25, 1.5)
FRICTIONLESS = {"plant.slave_coulomb_friction_N": 0.0, "plant.slave_static_friction_N": 0.0,
                "plant.slave_viscous_friction_Ns_per_m": 0.0}


def estimate_rmse_N(duration_s: float, method: str, overrides: dict[str, float] | None = None) -> float:
    """The estimate RMSE of one offline run of the friction scenario with a method and overrides."""
    keys = {"duration_s": duration_s, "controller.method": method, **(overrides or {})}
    scenario = load_scenario("scenarios/friction.toml", keys)
    return run(scenario).summary.estimate_rmse_N


def main() -> None:
    """Run the study, print its table and draw its figure."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=10.0, help="length of each run (default 10 s)")
    parser.add_argument("--out", default="runs/friction_study.png", help="the figure to write")
    args = parser.parse_args()
    seconds = args.duration_s
    plain = {method: estimate_rmse_N(seconds, method) for method in ("switching", "dob")}
    reference = estimate_rmse_N(seconds, "switching", FRICTIONLESS)
    compensated = {method: [estimate_rmse_N(seconds, method, {
        "controller.friction_model_coulomb_N": 0.2 * scale,
        "controller.friction_model_viscous_Ns_per_m": 1.0 * scale}) for scale in SCALES]
        for method in ("switching_fc", "dob_fc")}
    print(f"{'model / true':>13} " + " ".join(f"{m:>13}" for m in compensated))
    for i, scale in enumerate(SCALES):
        print(f"{scale:>13g} " + " ".join(f"{compensated[m][i]:>13.4f}" for m in compensated))
    print("estimate RMSE [N]; without compensation: " + ", ".join(f"{m} {v:.4f}" for m, v in plain.items())
          + f"; switching without friction {reference:.4f}")
    fig, ax = plt.subplots(figsize=(7, 4.2), constrained_layout=True)
    errors = [100 * (s - 1) for s in SCALES]
    for (method, values), colour in zip(compensated.items(), ("tab:cyan", "tab:olive"), strict=True):
        ax.plot(errors, values, "o-", color=colour, label=f"{method} (compensated)")
    for (method, value), colour in zip(plain.items(), ("tab:blue", "tab:green"), strict=True):
        ax.axhline(value, color=colour, ls="--", label=f"{method}, no compensation")
    ax.axhline(reference, color="black", ls=":", label="switching on a frictionless joint")
    ax.set_yscale("log")
    ax.set_xlabel("error of the nominal friction model [%]")
    ax.set_ylabel("estimate RMSE [N]")
    ax.set_title("paper example, 1 kg joint: 0.2 N Coulomb, 0.3 N stiction, 1 N s/m viscous", fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
