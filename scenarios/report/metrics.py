"""Metrics of a run, from sampled signals: error statistics, link latency quantiles, stability."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def error_statistics(errors: np.ndarray) -> tuple[float, float]:
    """Root-mean-square and largest absolute value of an error signal.

    Parameters
    ----------
    errors : ndarray
        Errors sampled on the tick grid.

    Returns
    -------
    (float, float)
        ``(rmse, max_abs)``; NaN for an empty signal, infinite if any sample is not finite.
    """
    if errors.size == 0:
        return math.nan, math.nan
    if not np.all(np.isfinite(errors)):
        return math.inf, math.inf
    return float(np.sqrt(np.mean(np.square(errors)))), float(np.max(np.abs(errors)))


def latency_quantiles_ms(latencies_ns: np.ndarray) -> dict[str, float]:
    """The p50, p99 and max of one-way latencies.

    Parameters
    ----------
    latencies_ns : ndarray
        Latencies of delivered messages in nanoseconds.

    Returns
    -------
    dict
        ``{"p50": ..., "p99": ..., "max": ...}`` in milliseconds; NaN when nothing was delivered.
    """
    if latencies_ns.size == 0:
        return {"p50": math.nan, "p99": math.nan, "max": math.nan}
    ms = latencies_ns.astype(float) / 1e6
    p50, p99 = np.percentile(ms, (50, 99))
    return {"p50": float(p50), "p99": float(p99), "max": float(ms.max())}


def first_unstable_index(
    bound_m: float, positions: Sequence[np.ndarray], others: Sequence[np.ndarray] = ()
) -> int | None:
    """The first sample at which the run is unstable: a state not finite, or a position out of bounds.

    Parameters
    ----------
    bound_m : float
        Positions must stay strictly inside (-bound_m, bound_m).
    positions : sequence of ndarray
        Position signals: each must be finite and inside the bound.
    others : sequence of ndarray
        Other states (velocities, forces): each must be finite.

    Returns
    -------
    int or None
        The first offending sample index, or None when every sample is fine.
    """
    signals = [*positions, *others]
    if not signals or signals[0].size == 0:
        return None
    bad = np.zeros(signals[0].shape, dtype=bool)
    for position in positions:
        bad |= ~(np.abs(position) < bound_m)  # NaN compares False, so it counts as out of bounds
    for other in others:
        bad |= ~np.isfinite(other)
    offending = np.flatnonzero(bad)
    return int(offending[0]) if offending.size else None
