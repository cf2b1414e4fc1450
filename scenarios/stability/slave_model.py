"""The slave's part of the linearised loop, one tick at a time: the ideal drive's or a sampled drive's.

The loop (:class:`scenarios.stability.loop.LinearLoop`) takes from here, per mode of the law, the block
S that maps the slave's state at a tick boundary and the master sample it tracks to its state at the
next, ``X' = S (X, x_M, v_M, h v_M)``, and the matrix through which the law reads X for its register
updates (:attr:`SlaveModel.view`).

**Ideal drive.** X = (x_S, v_S, c) and S is the exact tick map of the continuous loop
(:func:`common.plant.slave_loop`); the law reads X itself.

**Sampled drive** (:mod:`slave_station.sampled_drive`). X = (x_S, v_S, y_prev, v_hat, u_prev, c, d_0):
the joint, the controller's state between samples, and d_0, the error of the boundary's reading (which
is the next tick's first sample as well). S is the product of the tick's samples, each the exact
zero-order-hold map of the joint under the held force, composed with the controller's own step, read off
:meth:`slave_station.sampled_drive.SampledController.sample` on unit vectors: the equations are the ones
the drive runs. The law reads ``(x + d_0, v_hat, c)`` of the boundary sample. Besides S the model gives
E, the effect of each reading's error in the tick (samples 1 ... N-1 and the next boundary's), so that
quantisation and noise can be carried through the loop as disturbances
(:mod:`scenarios.stability.sampled`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Scenario
from common.control_law import ControlLaw, linear_map
from common.exact_flow import augmented_map, coefficient_column
from common.plant import SLAVE_INPUTS, SLAVE_STATE, LinearControl, Saturation, slave_loop
from slave_station.drive import ForceLaw
from slave_station.sampled_drive import CONTROLLER_STATE, SampledController


@dataclass(frozen=True)
class SlaveModel:
    """The slave's tick blocks per mode, its state's names, and what the law reads of it.

    Attributes
    ----------
    blocks : dict of int to ndarray
        ``{mode: S}``, S of shape (n, n + 3) on (X, x_M, v_M, h v_M).
    names : tuple of str
        The names of X's entries.
    view : ndarray, shape (law's size, n)
        The law's X (x_S, v_S, c) as it sees it, from the model's X.
    disturbances : dict of int to ndarray, or None
        ``{mode: E}``, E of shape (n, N): X' gains ``E d`` from the errors d of the tick's readings 1 ...
        N - 1 and of the next boundary's; None for the ideal drive, which reads nothing.
    """

    blocks: dict[int, np.ndarray]
    names: tuple[str, ...]
    view: np.ndarray
    disturbances: dict[int, np.ndarray] | None = None


def _law_names(law_states: int) -> list[str]:
    """The names of the law's own states."""
    return [f"c{i}" for i in range(law_states)]


def slave_model(scenario: Scenario, law: ControlLaw) -> SlaveModel:
    """The slave's model for the scenario's drive, linear, unsaturated and out of contact.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario (its slave mass and ``[drive]``).
    law : ControlLaw
        The law.

    Returns
    -------
    SlaveModel
        The blocks and how the law reads them.
    """
    if scenario.drive.kind == "sampled":
        return _sampled_model(scenario, law)
    blocks = {}
    for mode in law.modes:
        control = law.control(mode)
        a, b = slave_loop(scenario.plant.slave_mass_kg, (), 0, control, Saturation.LINEAR, None)
        blocks[mode] = augmented_map(a, b, scenario.tick_s)[:, slave_columns(control.size)]
    size = law.control(law.modes[0]).size
    return SlaveModel(blocks, (*SLAVE_STATE, *_law_names(size - 2)), np.eye(size))


def slave_columns(state_size: int) -> tuple[int, ...]:
    """The columns of the ideal slave's map that the homogeneous loop uses, in the order of the gather vector.

    The loop's state X, then the master position (affine over the tick: c_0 = x_M, c_1 = h v_M) and
    velocity (constant: c_0 = v_M); F_t and the constant channel are exogenous and zero.

    Parameters
    ----------
    state_size : int
        The size of X.

    Returns
    -------
    tuple of int
        ``(X..., c_0 of x_M, c_0 of v_M, c_1 of x_M)``.
    """
    p = len(SLAVE_INPUTS)
    return (*range(state_size), coefficient_column(state_size, p, 0, 0),
            coefficient_column(state_size, p, 1, 0), coefficient_column(state_size, p, 0, 1))


#: The joint's matrices without a law: the held force enters as F_t does.
_NO_CONTROL = LinearControl(force_state=(0.0, 0.0), force_input=(0.0, 0.0, 0.0, 0.0))


def _controller(scenario: Scenario, law: ControlLaw) -> SampledController:
    """The drive's controller as the analysis takes it: the actuator unsaturated."""
    return SampledController(scenario, {mode: ForceLaw(law.control(mode), None) for mode in law.modes})


def sample_maps(scenario: Scenario, law: ControlLaw, mass_kg: float) -> dict[int, list[np.ndarray]]:
    """Each mode's maps of the samples of a tick, ``z' = M_j (z, x_M, v_M, h v_M, d_j)``, for one mass.

    Parameters
    ----------
    scenario : Scenario
        The scenario (a sampled drive).
    law : ControlLaw
        The law.
    mass_kg : float
        The slave's mass (``math.inf`` for 1 / m = 0: the maps are affine in 1 / m).

    Returns
    -------
    dict of int to list of ndarray
        Per mode, the N maps of shape (n, n + 4) on the model's X, the master sample and the sample's
        reading error (sample 0 reads the boundary, whose error X holds as d_0).
    """
    samples = scenario.samples_per_tick
    controller = _controller(scenario, law)
    n = 2 + len(CONTROLLER_STATE) + controller.law_states + 1
    a, b = slave_loop(mass_kg, (), 0, _NO_CONTROL, Saturation.LINEAR, None)
    joint_map = augmented_map(a, b, scenario.drive.sample_s)
    joint = joint_map[:, :2]
    held = joint_map[:, coefficient_column(2, len(SLAVE_INPUTS), 2, 0)]

    def sample(mode: int, j: int, z: list[float], w: list[float], d: list[float]) -> tuple[float, ...]:
        # Sample 0 reads the boundary, whose error d_0 the state holds; the others their own input.
        reading = z[0] + (z[-1] if j == 0 else d[0])
        applied, after = controller.sample(mode, z[2:-1], reading, w[0] + j / samples * w[2], w[1], 0.0)
        x, v = joint @ np.array(z[:2]) + held * applied
        return (float(x), float(v), *after, z[-1])

    maps = {}
    for mode in law.modes:
        # Only the extrapolated master position depends on j, linearly: three samples give every map.
        first, second, third = (linear_map(lambda z, w, d, j=j, mode=mode: sample(mode, j, z, w, d), n, 3, 1)
                                for j in range(3))
        maps[mode] = [first if j == 0 else second + (j - 1) * (third - second) for j in range(samples)]
    return maps


def tick_square(step: np.ndarray) -> np.ndarray:
    """A sample's map as a square map on (X, x_M, v_M, h v_M), the master sample held, no reading error.

    Parameters
    ----------
    step : ndarray, shape (n, n + 4)
        A map of :func:`sample_maps`.

    Returns
    -------
    ndarray, shape (n + 3, n + 3)
        The square map.
    """
    n = step.shape[0]
    square = np.eye(n + 3)
    square[:n] = step[:, : n + 3]
    return square


def tick_block(square: np.ndarray, n: int) -> np.ndarray:
    """The block of a tick's product of :func:`tick_square` maps: X's rows, the boundary's error an input.

    Parameters
    ----------
    square : ndarray, shape (n + 3, n + 3)
        The product.
    n : int
        The size of X.

    Returns
    -------
    ndarray, shape (n, n + 3)
        The block; d_0's row is zero, as the next boundary's reading error replaces it.
    """
    block = square[:n].copy()
    block[-1] = 0.0
    return block


def _sampled_model(scenario: Scenario, law: ControlLaw) -> SlaveModel:
    """The sampled drive's model (see the module)."""
    samples = scenario.samples_per_tick
    maps = sample_maps(scenario, law, scenario.plant.slave_mass_kg)
    n = next(iter(maps.values()))[0].shape[0]
    blocks, disturbances = {}, {}
    for mode, steps in maps.items():
        tick = np.eye(n + 3)  # the tick so far, on (X, x_M, v_M, h v_M)
        columns = np.zeros((n, samples))  # each reading's effect on X so far; the last is the boundary's
        for j, step in enumerate(steps):
            if j:
                columns[:, : j - 1] = step[:, :n] @ columns[:, : j - 1]
                columns[:, j - 1] = step[:, n + 3]
            tick = tick_square(step) @ tick
        # The next boundary's reading: its error becomes d_0.
        columns[-1, -1] = 1.0
        blocks[mode] = tick_block(tick, n)
        disturbances[mode] = columns
    controller = _controller(scenario, law)
    names = (*SLAVE_STATE, *CONTROLLER_STATE, *_law_names(controller.law_states), "d_0")

    def seen(z: list[float]) -> tuple[float, ...]:
        reading = z[0] + z[-1]
        return (reading, controller.velocity(z[2:-1], reading), *z[5:-1])

    return SlaveModel(blocks, names, linear_map(seen, n), disturbances)
