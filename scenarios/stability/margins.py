"""Delay margins: the longest constant one-way delay, in whole ticks, that keeps the loop stable."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.config import Scenario
from scenarios.stability.blas import single_threaded_blas
from scenarios.stability.loop import LinearLoop

#: Default longest delay scanned, in ticks (100 ms at 1 kHz): ten of the paper's periods.
DEFAULT_MAX_DELAY_TICKS = 100


@dataclass(frozen=True)
class DelayMargin:
    """The largest constant one-way delay (whole ticks) that keeps the linearised loop stable.

    Attributes
    ----------
    feedback : str
        The variant.
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"`` (the other direction at zero delay).
    slave_mass_kg : float
        The mass analysed (the variant's worst mass).
    margin_ticks : int or None
        Every delay 0 ... margin_ticks is stable and margin_ticks + 1 is not; None when every delay up to
        ``checked_ticks`` is stable.
    checked_ticks : int
        Every delay from 0 to this was checked.
    tick_s : float
        The tick, to convert ticks to seconds.
    spectral_radii : tuple of float
        rho at delays 0 ... (margin + 1, or checked_ticks).
    derived_from : str or None
        ``"slave_to_master"`` when this direction's radii were taken from that scan by the time-shift
        equivalence (see :func:`delay_margins`) and only spot-checked at ``spot_checks``; else None.
    spot_checks : tuple of int
        The delays at which a derived scan was recomputed in this direction and agreed.
    """

    feedback: str
    direction: str
    slave_mass_kg: float
    margin_ticks: int | None
    checked_ticks: int
    tick_s: float
    spectral_radii: tuple[float, ...]
    derived_from: str | None = None
    spot_checks: tuple[int, ...] = ()

    @property
    def margin_s(self) -> float | None:
        """The margin in seconds (whole ticks: the runtimes deliver messages at tick boundaries)."""
        return None if self.margin_ticks is None else self.margin_ticks * self.tick_s


def delay_margin(
    scenario: Scenario,
    direction: str,
    *,
    feedback: str | None = None,
    slave_mass_kg: float | None = None,
    max_ticks: int = DEFAULT_MAX_DELAY_TICKS,
    deadline: float | None = None,
) -> DelayMargin:
    """Scan constant delays of 0, 1, 2, ... ticks in one direction until the loop is unstable.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its own link delays are ignored).
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    feedback : str, optional
        The variant; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    max_ticks : int
        The longest delay checked.
    deadline : float, optional
        A ``time.perf_counter()`` instant after which no further delay is started (the cost of a delay
        grows with its cube); the margin then covers the delays checked, ``checked_ticks``.

    Returns
    -------
    DelayMargin
        The margin. Every delay up to it is checked, not only the last: rho need not be monotone in the
        delay.
    """
    if direction not in ("master_to_slave", "slave_to_master"):
        raise ValueError(f"direction must be master_to_slave or slave_to_master, got {direction!r}")
    feedback = feedback or scenario.controller.feedback
    mass = float(scenario.plant.slave_mass_kg if slave_mass_kg is None else slave_mass_kg)
    with single_threaded_blas():
        base = LinearLoop(scenario, feedback=feedback, slave_mass_kg=mass, master_to_slave_ticks=0,
                          slave_to_master_ticks=0)
        radii = [base.spectral_radius]
        margin = None if base.spectral_radius < 1.0 else -1
        for d in range(1, max_ticks + 1):
            if margin is not None or (deadline is not None and time.perf_counter() > deadline):
                break
            delays = {"master_to_slave_ticks": d if direction == "master_to_slave" else 0,
                      "slave_to_master_ticks": d if direction == "slave_to_master" else 0}
            loop = LinearLoop(scenario, feedback=feedback, slave_mass_kg=mass, master_map=base.master_map,
                              slave=base.slave, **delays)
            radii.append(loop.spectral_radius)
            if not loop.spectral_radius < 1.0:
                margin = d - 1
    checked = len(radii) - 1
    return DelayMargin(
        feedback=feedback, direction=direction, slave_mass_kg=mass,
        margin_ticks=margin, checked_ticks=checked, tick_s=scenario.tick_s, spectral_radii=tuple(radii),
    )


#: Relative agreement required between a derived radius and its recomputation.
EQUIVALENCE_TOLERANCE = 1e-8


def delay_margins(
    scenario: Scenario,
    *,
    feedback: str | None = None,
    slave_mass_kg: float | None = None,
    max_ticks: int = DEFAULT_MAX_DELAY_TICKS,
    deadline: float | None = None,
) -> dict[str, DelayMargin]:
    """The delay margin in both directions, scanning one and spot-checking the other.

    The master's loop (operator and robot) is time invariant: shifting its clock by d ticks turns a
    slave-to-master delay of d into a master-to-slave delay of d without changing any trajectory, so the
    two directions have the same nonzero spectrum for every d. The slave-to-master realisation is the
    smaller one (one delayed scalar instead of two), so it is scanned at every delay; the other direction
    is recomputed at a few delays (0, the margin and one above, the end of the scan, and some between) and
    must agree, else it is scanned in full too. Past ``deadline`` the scans stop (see
    :func:`delay_margin`) and only the essential spot checks (the ends and the margin) are made.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its own link delays are ignored).
    feedback : str, optional
        The variant; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    max_ticks : int
        The longest delay checked.
    deadline : float, optional
        A ``time.perf_counter()`` instant after which no further delay or optional spot check is started.

    Returns
    -------
    dict
        ``{"master_to_slave": DelayMargin, "slave_to_master": DelayMargin}``.
    """
    scanned = delay_margin(scenario, "slave_to_master", feedback=feedback, slave_mass_kg=slave_mass_kg,
                           max_ticks=max_ticks, deadline=deadline)
    last = len(scanned.spectral_radii) - 1
    essential = {0, last}  # last is checked_ticks
    if scanned.margin_ticks is not None and scanned.margin_ticks >= 0:
        essential |= {scanned.margin_ticks, scanned.margin_ticks + 1}
    between = set(np.linspace(0, last, 5).round().astype(int).tolist()) - essential
    checked: list[int] = []
    with single_threaded_blas():
        base = LinearLoop(scenario, feedback=scanned.feedback, slave_mass_kg=scanned.slave_mass_kg,
                          master_to_slave_ticks=0, slave_to_master_ticks=0)
        agree = True
        for d in [*sorted(essential), *sorted(between)]:
            if d in between and deadline is not None and time.perf_counter() > deadline:
                break
            checked.append(d)
            rho = LinearLoop(scenario, feedback=scanned.feedback, slave_mass_kg=scanned.slave_mass_kg,
                             master_to_slave_ticks=d, slave_to_master_ticks=0, master_map=base.master_map,
                             slave=base.slave).spectral_radius
            reference = scanned.spectral_radii[d]
            agree = agree and abs(rho - reference) <= EQUIVALENCE_TOLERANCE * max(1.0, reference)
    if agree:
        derived = DelayMargin(
            feedback=scanned.feedback, direction="master_to_slave", slave_mass_kg=scanned.slave_mass_kg,
            margin_ticks=scanned.margin_ticks, checked_ticks=scanned.checked_ticks, tick_s=scanned.tick_s,
            spectral_radii=scanned.spectral_radii, derived_from="slave_to_master",
            spot_checks=tuple(sorted(checked)),
        )
    else:
        derived = delay_margin(scenario, "master_to_slave", feedback=scanned.feedback,
                               slave_mass_kg=scanned.slave_mass_kg, max_ticks=max_ticks, deadline=deadline)
    return {"master_to_slave": derived, "slave_to_master": scanned}
