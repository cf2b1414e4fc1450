"""``teleop-scenario identify FILE``: the slave joint's friction and weight, from a short run of slow ramps.

The slave, free of its environment, tracks position ramps at a few constant speeds each way under a
stiff PD, as a drive's commissioning run would. Once a ramp is tracked the joint does not accelerate,
so the force the controller applies balances the friction and weight exactly:
``u = F_C sign v + c v + W``. A least-squares fit of that over the settled samples of every ramp gives
F_C, c and W, written as the ``controller.friction_model_*`` keys that ``switching_fc`` and ``dob_fc``
compensate with. Stiction is not identified: a joint that slides shows only its Coulomb friction, and
the compensation does not use it.

The run is simulated (the scenario's ``[plant]`` is the joint): on a real robot the same ramps run on
the drive, and the fit takes the drive's commanded force.
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from common.config import NoForce, Scenario
from common.plant import JointFriction, LinearControl
from common.scenario_file import ConfigError, load_scenario, toml_value
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_OK
from scenarios.prog import PROG
from slave_station.drive import ForceLaw, IdealDrive

#: Ramp speeds, each run forward then backward (m/s).
DEFAULT_SPEEDS_M_PER_S = (0.01, 0.02, 0.05, 0.1)
#: How long each ramp lasts; the fit takes its second half, when the PD has settled.
DEFAULT_RAMP_S = 1.0
#: The longest ramp (s).
MAX_RAMP_S = 600.0
#: The PD's natural frequency (rad/s), whatever the slave's mass: its stiffness is m w^2 and its damping
#: critical, so that each ramp settles in its first half at any mass (a ramp of 1 s: e^-22).
NATURAL_RAD_S = 45.0


@dataclass(frozen=True)
class Identification:
    """What :func:`identify_friction` found.

    Attributes
    ----------
    friction : JointFriction
        The Coulomb, viscous and gravity terms (no stiction).
    residual_rms_N : float
        The RMS of the fit's residuals: the part of the force that the model does not explain.
    samples : int
        The settled samples fitted.
    """

    friction: JointFriction
    residual_rms_N: float
    samples: int


def identify_friction(scenario: Scenario, speeds_m_per_s: Sequence[float] = DEFAULT_SPEEDS_M_PER_S,
                      ramp_s: float = DEFAULT_RAMP_S) -> Identification:
    """Run the slave joint through ramps at each speed, forward then backward, and fit its friction.

    Parameters
    ----------
    scenario : Scenario
        The scenario; its ``[plant]`` is the joint and its tick the sampling. The environment is left out.
    speeds_m_per_s : sequence of float
        The ramp speeds, each positive; at least two, to tell the viscous term from the Coulomb one.
    ramp_s : float
        Each ramp's duration.

    Returns
    -------
    Identification
        The fitted terms.

    Raises
    ------
    ValueError
        With fewer than two distinct speeds, a speed that is not positive, or ramps shorter than four ticks.
    """
    speeds = sorted({float(v) for v in speeds_m_per_s})
    if len(speeds) < 2 or speeds[0] <= 0.0 or not all(math.isfinite(v) for v in speeds):
        raise ValueError("--speeds: give at least two different positive speeds (m/s)")
    if not (math.isfinite(ramp_s) and 4 * scenario.tick_s <= ramp_s <= MAX_RAMP_S):
        raise ValueError(f"--ramp-s {ramp_s!r}: a ramp lasts from 4 ticks ({4 * scenario.tick_s!r} s) to "
                         f"{MAX_RAMP_S:g} s")
    ticks = round(ramp_s / scenario.tick_s)
    free = msgspec.structs.replace(scenario, environment=NoForce())  # the joint alone
    mass = scenario.plant.slave_mass_kg
    stiffness, damping = mass * NATURAL_RAD_S**2, 2.0 * mass * NATURAL_RAD_S
    pd = LinearControl(force_state=(-stiffness, -damping), force_input=(stiffness, damping, 0.0, 0.0))
    drive = IdealDrive(free, {0: ForceLaw(pd, None)})
    tick, start_m = 0, 0.0
    rows, forces = [], []
    for velocity in [*speeds, *(-v for v in speeds)]:
        for k in range(ticks):
            reference = start_m + velocity * k * scenario.tick_s
            drive.advance(tick, 0, reference, velocity)
            tick += 1
            if k >= ticks // 2:
                x, v = drive.state[0], drive.state[1]
                at = start_m + velocity * (k + 1) * scenario.tick_s
                forces.append(pd.force_N((x, v), (at, velocity, 0.0, 1.0)))
                rows.append((math.copysign(1.0, velocity), v, 1.0))
        start_m += velocity * ticks * scenario.tick_s
    design, measured = np.array(rows), np.array(forces)
    (coulomb, viscous, gravity), *_ = np.linalg.lstsq(design, measured, rcond=None)
    residual = measured - design @ np.array([coulomb, viscous, gravity])
    friction = JointFriction(coulomb_N=float(coulomb), viscous_Ns_per_m=float(viscous),
                             gravity_N=float(gravity))
    return Identification(friction, float(np.sqrt(np.mean(residual**2))), len(forces))


def model_keys(friction: JointFriction) -> dict[str, float]:
    """The ``controller.friction_model_*`` keys of an identified joint (negative terms clipped to 0).

    Parameters
    ----------
    friction : JointFriction
        The identified terms.

    Returns
    -------
    dict
        Dotted key to value.
    """
    return {"controller.friction_model_coulomb_N": max(0.0, friction.coulomb_N),
            "controller.friction_model_viscous_Ns_per_m": max(0.0, friction.viscous_Ns_per_m),
            "controller.friction_model_gravity_N": friction.gravity_N}


def command_identify(args: argparse.Namespace) -> int:
    """Run ``teleop-scenario identify``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when the fit explains the force (residuals under 1 % of the largest term, or 1 mN), 1 when it
        does not (the joint is not the model's: say so rather than write keys), 2 on bad input.
    """
    try:
        scenario = load_scenario(args.file, args.set)
    except ConfigError as error:
        return bad_input(PROG, str(error))
    try:
        speeds = [float(v) for v in args.speeds.split(",")]
        found = identify_friction(scenario, speeds, args.ramp_s)
    except ValueError as error:
        reason = str(error)
        return bad_input(PROG, reason if reason.startswith("--") else f"--speeds {args.speeds}: {reason}")
    keys = model_keys(found.friction)
    # Six significant digits: the fit's own precision is far finer than any joint's repeatability.
    lines = ["[controller]", *(f"{key.split('.', 1)[1]} = {toml_value(float(f'{value:.6g}'))}"
                               for key, value in keys.items())]
    text = "\n".join(lines) + "\n"
    scale = max([abs(v) for v in keys.values()] + [0.1])
    fits = found.residual_rms_N <= max(0.01 * scale, 1e-3)
    if args.out:
        try:
            Path(args.out).write_text(text, encoding="utf-8")
        except OSError as error:
            return bad_input(PROG, f"--out {args.out}: cannot write: {error.strerror or error}")
    if not args.quiet:
        print(f"identified the slave joint of {args.file} from {found.samples} settled samples of "
              f"{len(set(speeds))} ramp speeds each way (fit residual {found.residual_rms_N:.3g} N RMS):")
        print(text, end="")
        if args.out:
            print(f"  wrote {args.out}; use it with --set or paste it into the scenario")
    if not fits:
        print(f"{PROG}: identify: the fit leaves {found.residual_rms_N:.3g} N RMS unexplained: the joint's "
              "friction is not Coulomb + viscous + weight, or the ramps did not settle; try longer ramps "
              "(--ramp-s) or other speeds",
              file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def add_identify_parser(verbs: argparse._SubParsersAction) -> None:
    """Register the ``identify`` sub-command.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command set of ``teleop-scenario``'s parser.
    """
    parser = verbs.add_parser(
        "identify", help="estimate the slave joint's friction and weight from slow ramps",
        description="Run the slave joint of FILE, free of its environment, through position ramps at a few "
                    "speeds each way and fit u = F_C sign v + c v + W to the force that holds each ramp. "
                    "Prints (and with --out writes) the controller.friction_model_* keys of the "
                    "compensated methods. Exit 0 when the fit explains the force, 1 when it does not, "
                    "2 on bad input.")
    parser.add_argument("file", metavar="FILE", help="the scenario (TOML); its [plant] is the joint")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override a key of the file, as for run (repeatable)")
    parser.add_argument("--speeds", default=",".join(f"{v:g}" for v in DEFAULT_SPEEDS_M_PER_S),
                        metavar="V1,V2,...",
                        help="ramp speeds in m/s, each run forward then backward (default: %(default)s)")
    parser.add_argument("--ramp-s", type=float, default=DEFAULT_RAMP_S, metavar="S",
                        help="each ramp's duration in seconds; the fit takes its second half "
                             "(default: %(default)s)")
    parser.add_argument("--out", metavar="FILE", help="also write the keys to this TOML file")
    parser.add_argument("--quiet", action="store_true", help="print nothing but errors")
    parser.set_defaults(handler=command_identify)
