"""The exact integrator agrees with scipy's Radau on 1 s of the paper example (issue: core, tests).

The reference (:mod:`tests.sampled_reference`) integrates the same sampled-data loop with Radau at
rtol 1e-10 and locates every mode switch (operator saturation, wall contact, actuator saturation) as an
event. Deviations are relative to each signal's largest magnitude over the run. The bounds are what the
measured agreement supports, with a margin of about five:

- every switch continuous in the forces (the operator's and the actuator's saturation clip a continuous
  law; an undamped wall's force is zero at contact): measured at most 6.1e-10 (paper example, 0.1 kg,
  continuous feedback: v_M), 1.1e-10 with an undamped wall, 1.5e-9 with a saturated actuator; bound 3e-9,
  1e-8 for the actuator;
- a damped wall: at contact its force jumps by c v, and the cores place a switch on the grid of
  tick / 2**16 (15 ns at 1 kHz), so the velocity takes an error of about c v x 15 ns / m at each contact
  (with 16 times finer location the deviation measured 30 times smaller, 1.9e-9 instead of 5.7e-8): the
  cores' documented resolution, not the reference's. Measured 5.7e-8 with held feedback and 1.7e-7 with
  continuous feedback (whose tick mean carries the slave's error to the master); bounds 3e-7 and 1e-6.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from master_station.core import MasterCore
from slave_station.core import SlaveCore
from tests.conftest import identical_masses, paper
from tests.sampled_reference import ReferenceRun, WallSpec, paper_reference_run

SIGNALS = ("x_M", "v_M", "x_S", "v_S", "held")
DURATION_S = 1.0
K0 = 1e5  # the paper example's observer gain
PERIOD_TICKS, ESTIMATION_TICKS = 10, 5

#: The bundled wall_contact.toml's wall: 1000 N/m and 5 N s/m at 0.2 m, which the 0.1 kg slave reaches
#: after about 0.3 s (continuous feedback) or 0.65 s (held).
DAMPED_WALL = WallSpec(0.2, 1000.0, 5.0)
DAMPED_WALL_TOML = 'environment={kind="wall", position_m=0.2, stiffness_N_per_m=1000, damping_Ns_per_m=5}'
#: An undamped wall at 3 cm beside the paper's sine: the 1 kg slave reaches it after about 0.5 s.
SPRING_WALL = WallSpec(0.03, 1000.0, 0.0)
SINE_AND_SPRING_WALL_TOML = ('environment={kind="sum", terms=['
                             '{kind="sine", amplitude_N=0.5, frequency_hz=1.0}, '
                             '{kind="wall", position_m=0.03, stiffness_N_per_m=1000}]}')
#: Above the PD force of phase 2 (K1 x 0.25 m = 50 N plus the K2 term), far below K0 v_S at the start
#: of a phase 1 (10^4 N at 0.1 m/s): the observer starts each phase 1 braking at the limit.
LIMIT_N = 100.0


@dataclass(frozen=True)
class Case:
    mass_kg: float
    feedback: str
    bound: float
    overrides: tuple[str, ...] = ()
    reference: dict[str, Any] = field(default_factory=dict)


CASES = {
    **{f"paper-{m:g}kg-{fb}": Case(m, fb, 3e-9) for m in (0.1, 1.0, 10.0) for fb in ("held", "continuous")},
    **{f"damped-wall-0.1kg-{fb}": Case(0.1, fb, bound, (DAMPED_WALL_TOML,),
                                       {"sine_amplitude_N": 0.0, "walls": (DAMPED_WALL,)})
       for fb, bound in (("held", 3e-7), ("continuous", 1e-6))},
    **{f"sine-and-wall-1kg-{fb}": Case(1.0, fb, 3e-9, (SINE_AND_SPRING_WALL_TOML,), {"walls": (SPRING_WALL,)})
       for fb in ("held", "continuous")},
    **{f"saturated-actuator-{m:g}kg-held": Case(m, "held", 1e-8, (f"plant.slave_force_limit_N={LIMIT_N}",),
                                                {"slave_force_limit_N": LIMIT_N})
       for m in (0.1, 1.0)},
}


def _cores_run(case: Case) -> dict[str, np.ndarray]:
    scenario = paper(*identical_masses(case.mass_kg), f"controller.feedback={case.feedback}",
                     f"duration_s={DURATION_S}", *case.overrides)
    master, slave = MasterCore(scenario), SlaveCore(scenario)
    out: dict[str, list[float]] = {k: [] for k in SIGNALS}
    for tick in range(scenario.ticks + 1):
        x_m, v_m, _ = master.state
        x_s, v_s = slave.state
        for name, value in zip(SIGNALS, (x_m, v_m, x_s, v_s, slave.held_estimate_N), strict=True):
            out[name].append(value)
        if tick == scenario.ticks:
            break
        master.step(slave.display_force_N)
        slave.step(x_m, v_m)
    return {k: np.array(v) for k, v in out.items()}


def _the_switches_happen(case: Case, reference: ReferenceRun, ours: dict[str, np.ndarray]) -> None:
    """The case exercises what it is about: the slave in the wall, the actuator at its limit."""
    kinds = {what for _, what, _ in reference.switches}
    walls = case.reference.get("walls", ())
    for i, wall in enumerate(walls):
        # The cores' slave goes into the wall, and the reference located the contact inside a tick.
        assert np.max(ours["x_S"]) > wall.position_m + 1e-4, "the slave never penetrated the wall"
        assert (f"wall{i}", 1) in {(what, new) for _, what, new in reference.switches}
        assert len(reference.contact_ticks) > 100
    limit = case.reference.get("slave_force_limit_N")
    if limit is not None:
        # u = -K0 v_S when a phase 1 starts: beyond the limit whenever the cores' slave arrives faster than
        # limit / K0. The reference saw those ticks saturated, and located the observer's return from the
        # limit inside a tick (the braking at the limit takes m v_S / limit, well under T0).
        phase_one_starts = np.arange(0, len(ours["v_S"]) - 1, PERIOD_TICKS)
        saturated_starts = int(np.sum(K0 * np.abs(ours["v_S"][phase_one_starts]) > limit))
        assert saturated_starts > 20, saturated_starts
        assert {int(k) for k in phase_one_starts[K0 * np.abs(ours["v_S"][phase_one_starts]) > limit]} \
            <= reference.saturated_ticks
        returns = sum(what == "actuator" and new == 0 for _, what, new in reference.switches)
        assert returns >= saturated_starts, (returns, saturated_starts)
    if not walls and limit is None:
        assert kinds == {"operator"}  # the paper example: only the operator's force saturates


@pytest.mark.parametrize("name", list(CASES))
def test_exact_integrator_matches_radau(name: str) -> None:
    case = CASES[name]
    reference = paper_reference_run(case.mass_kg, case.feedback, duration_s=DURATION_S, rtol=1e-10,
                                    period_ticks=PERIOD_TICKS, estimation_ticks=ESTIMATION_TICKS,
                                    K0=K0, **case.reference)
    ours = _cores_run(case)
    _the_switches_happen(case, reference, ours)
    deviations = {}
    for signal in SIGNALS:
        scale = np.max(np.abs(reference[signal]))
        assert scale > 0, signal
        deviations[signal] = np.max(np.abs(ours[signal] - reference[signal])) / scale
    worst = max(deviations, key=deviations.__getitem__)
    print(f"{name}: worst relative deviation {deviations[worst]:.2e} ({worst}); "
          + ", ".join(f"{s} {d:.1e}" for s, d in deviations.items()))
    assert deviations[worst] < case.bound, f"{worst}: relative deviation {deviations[worst]:.2e}"
