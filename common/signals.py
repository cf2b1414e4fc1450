"""Time signals: the operator's reference x_ref(t) and the time-dependent part of F_E(t).

A signal is a function of time that is smooth between its ``breakpoints`` and may jump or kink at them.
The exact integrator fits each signal with a cubic between consecutive breakpoints, so it needs to know
where they are and, at a breakpoint, the value approached from the left (:meth:`Signal.left_value`).
:meth:`Signal.values` and :meth:`Signal.left_values` give the same numbers, bit for bit, at many times at
once (the batch engine's tables): the same IEEE operations in the same order, elementwise.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from common.config import (
    ConstantForce,
    Environment,
    EnvironmentTerm,
    NoForce,
    RampReference,
    Reference,
    SineForce,
    SineReference,
    StepForce,
    StepReference,
    Wall,
    WaypointsReference,
    environment_terms,
)

#: A float, or an array of floats: what Total adds.
T = TypeVar("T", float, np.ndarray)


class Signal:
    """A scalar function of time with declared breakpoints."""

    breakpoints: tuple[float, ...] = ()

    def value(self, t_s: float) -> float:
        """Value at ``t_s``; right-continuous at breakpoints.

        Parameters
        ----------
        t_s : float
            Time in seconds.

        Returns
        -------
        float
            The signal's value.
        """
        raise NotImplementedError

    def left_value(self, t_s: float) -> float:
        """Limit from the left at ``t_s``: differs from :meth:`value` only at a jump.

        Parameters
        ----------
        t_s : float
            Time in seconds.

        Returns
        -------
        float
            The left limit.
        """
        return self.value(t_s)

    def values(self, t_s: np.ndarray) -> np.ndarray:
        """:meth:`value` at each of many times, bit for bit.

        Parameters
        ----------
        t_s : numpy.ndarray
            Times in seconds (one dimension).

        Returns
        -------
        numpy.ndarray
            The signal's values.
        """
        return np.fromiter(map(self.value, t_s.tolist()), np.float64, t_s.size)

    def left_values(self, t_s: np.ndarray) -> np.ndarray:
        """The limits from the left (:meth:`left_value`) at many times, bit for bit; see :meth:`values`."""
        return self.values(t_s)


@dataclass(frozen=True)
class Constant(Signal):
    """A constant value."""

    level: float

    def value(self, t_s: float) -> float:  # noqa: D102 - documented on the base class
        return self.level

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.full(t_s.size, self.level)


@dataclass(frozen=True)
class Jump(Signal):
    """``before`` until ``at_s``, ``after`` from then on."""

    before: float
    after: float
    at_s: float

    @property
    def breakpoints(self) -> tuple[float, ...]:  # type: ignore[override]
        """Where the signal may jump or kink."""
        return (self.at_s,)

    def value(self, t_s: float) -> float:  # noqa: D102
        return self.after if t_s >= self.at_s else self.before

    def left_value(self, t_s: float) -> float:  # noqa: D102
        return self.after if t_s > self.at_s else self.before

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.where(t_s >= self.at_s, self.after, self.before)

    def left_values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        return np.where(t_s > self.at_s, self.after, self.before)


@dataclass(frozen=True)
class Ramp(Signal):
    """Linear from ``initial`` at ``start_s`` to ``final`` at ``start_s + duration_s``, flat outside."""

    initial: float
    final: float
    start_s: float
    duration_s: float

    @property
    def breakpoints(self) -> tuple[float, ...]:  # type: ignore[override]
        """Where the signal may jump or kink."""
        return (self.start_s, self.start_s + self.duration_s)

    def value(self, t_s: float) -> float:  # noqa: D102
        s = min(max((t_s - self.start_s) / self.duration_s, 0.0), 1.0)
        return self.initial + (self.final - self.initial) * s

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        # As max() and min() choose (the first argument unless the second is strictly beyond it), which
        # keeps a -0.0 that numpy's maximum would make 0.0.
        s = (t_s - self.start_s) / self.duration_s
        s = np.where(s < 0.0, 0.0, s)
        s = np.where(s > 1.0, 1.0, s)
        return self.initial + (self.final - self.initial) * s


@dataclass(frozen=True)
class Sine(Signal):
    """``offset + amplitude sin(2 pi frequency_hz t + phase_rad)``."""

    amplitude: float
    frequency_hz: float
    offset: float = 0.0
    phase_rad: float = 0.0

    def value(self, t_s: float) -> float:  # noqa: D102
        angle = 2.0 * math.pi * self.frequency_hz * t_s + self.phase_rad
        return self.offset + self.amplitude * math.sin(angle)

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        angle = 2.0 * math.pi * self.frequency_hz * t_s + self.phase_rad
        # math.sin, not numpy's: numpy's may be a vectorised one that differs from libm's in the last bit.
        sine = np.fromiter(map(math.sin, angle.tolist()), np.float64, angle.size)
        return self.offset + self.amplitude * sine


@dataclass(frozen=True)
class MinimumJerkPath(Signal):
    """Rest-to-rest minimum-jerk segments through ``points`` = ((time_s, value), ...)."""

    points: tuple[tuple[float, float], ...]

    @property
    def breakpoints(self) -> tuple[float, ...]:  # type: ignore[override]
        """Where the signal may jump or kink."""
        return tuple(t for t, _ in self.points)

    def value(self, t_s: float) -> float:  # noqa: D102
        times = self.breakpoints
        if t_s <= times[0]:
            return self.points[0][1]
        if t_s >= times[-1]:
            return self.points[-1][1]
        i = bisect.bisect_right(times, t_s) - 1
        (t0, x0), (t1, x1) = self.points[i], self.points[i + 1]
        s = (t_s - t0) / (t1 - t0)
        return x0 + (x1 - x0) * s * s * s * (10.0 + s * (-15.0 + 6.0 * s))

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        times = np.array(self.breakpoints)
        heights = np.array([x for _, x in self.points])
        if times.size == 1:
            return np.full(t_s.size, heights[0])
        i = np.clip(np.searchsorted(times, t_s, side="right") - 1, 0, times.size - 2)
        t0, t1, x0, x1 = times[i], times[i + 1], heights[i], heights[i + 1]
        with np.errstate(invalid="ignore", divide="ignore"):  # the flat ends, replaced below
            s = (t_s - t0) / (t1 - t0)
            inside = x0 + (x1 - x0) * s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
        return np.where(t_s <= times[0], heights[0], np.where(t_s >= times[-1], heights[-1], inside))


@dataclass(frozen=True)
class Total(Signal):
    """The sum of several signals."""

    parts: tuple[Signal, ...]

    @property
    def breakpoints(self) -> tuple[float, ...]:  # type: ignore[override]
        """Where the signal may jump or kink."""
        return tuple(sorted({b for p in self.parts for b in p.breakpoints}))

    def value(self, t_s: float) -> float:  # noqa: D102
        return _added(0.0, (p.value(t_s) for p in self.parts))

    def left_value(self, t_s: float) -> float:  # noqa: D102
        return _added(0.0, (p.left_value(t_s) for p in self.parts))

    def values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        return _added(np.zeros(t_s.size), (p.values(t_s) for p in self.parts))

    def left_values(self, t_s: np.ndarray) -> np.ndarray:  # noqa: D102
        return _added(np.zeros(t_s.size), (p.left_values(t_s) for p in self.parts))


def _added(total: T, terms: Iterable[T]) -> T:
    """``total`` plus the terms, left to right: not sum(), which compensates its rounding from Python 3.12."""
    for term in terms:
        total = total + term  # type: ignore[operator]
    return total


def reference_signal(reference: Reference) -> Signal:
    """Build x_ref(t) from the operator's reference settings.

    Parameters
    ----------
    reference : Reference
        One of the reference kinds of the scenario file.

    Returns
    -------
    Signal
        x_ref(t) in metres.
    """
    if isinstance(reference, StepReference):
        return Jump(reference.initial_m, reference.final_m, reference.at_s)
    if isinstance(reference, RampReference):
        return Ramp(reference.initial_m, reference.final_m, reference.start_s, reference.duration_s)
    if isinstance(reference, SineReference):
        return Sine(reference.amplitude_m, reference.frequency_hz, reference.offset_m, reference.phase_rad)
    if isinstance(reference, WaypointsReference):
        return MinimumJerkPath(tuple((float(t), float(x)) for t, x in reference.points))
    raise TypeError(f"unknown reference kind {reference!r}")


def _term_signal(term: EnvironmentTerm) -> Signal | None:
    if isinstance(term, NoForce | Wall):
        return None
    if isinstance(term, ConstantForce):
        return Constant(term.force_N)
    if isinstance(term, StepForce):
        return Jump(term.initial_N, term.force_N, term.at_s)
    if isinstance(term, SineForce):
        return Sine(term.amplitude_N, term.frequency_hz, term.offset_N, term.phase_rad)
    raise TypeError(f"unknown environment kind {term!r}")


def environment_time_signal(environment: Environment) -> Signal:
    """The part of F_E(t) that depends on time only (every term but the walls).

    Parameters
    ----------
    environment : Environment
        The scenario's environment.

    Returns
    -------
    Signal
        The time-dependent force in newtons (zero when there is none).
    """
    parts = [s for s in map(_term_signal, environment_terms(environment)) if s is not None]
    if not parts:
        return Constant(0.0)
    return parts[0] if len(parts) == 1 else Total(tuple(parts))


def environment_walls(environment: Environment) -> Sequence[Wall]:
    """The walls among the environment's terms.

    Parameters
    ----------
    environment : Environment
        The scenario's environment.

    Returns
    -------
    sequence of Wall
        The state-dependent terms of F_E.
    """
    return [t for t in environment_terms(environment) if isinstance(t, Wall)]
