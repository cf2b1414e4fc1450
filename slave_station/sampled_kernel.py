"""A sampled drive's tick on its simulated robot, compiled: the samples of one tick in one call.

:class:`slave_station.sampled_drive.SampledDrive` steps its controller and its robot one sample at a
time, through the :class:`slave_station.robot.Robot` interface. A tick of a 20 kHz drive is then twenty
rounds of Python calls, about 4 µs a sample. Where the robot is the simulated one and its joint is linear
in one mode (no wall, no dry friction) and the tick holds no breakpoint of the environment's force, the
drive runs the tick here instead: the same steps (:meth:`SampledController.sample`, the encoder's
reading, the joint's exact one-sample map) in one compiled loop.

What differs from the sample-by-sample path: the environment's time force over each sample is the tick's
cubic fit (through four values of the tick, as the ideal drive takes it) restricted to the sample, where
the other path fits a cubic to four values of each sample. Both are the exact integrator's input model;
for smooth forces they agree to about 1e-12 relative. A law whose states read F_E (a force sensor's) takes
the other path.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from common.exact_flow import FIT

#: The joint's input channels (:data:`common.plant.SLAVE_INPUTS`): F_t and the constant one.
_FORCE_CHANNEL, _ONE_CHANNEL, _CHANNELS = 2, 3, 4


@numba.njit(cache=True, nogil=True)
def run_tick(joint, state, controller, force_nodes, fit, noise, readings, forces, resolution_m, sample_s,
             filter_gain, delayed, force_state, force_input, transition, inputs, limit_N, master_position_m,
             master_velocity_m_per_s):
    """The tick's samples (see the module); ``state``, ``controller``, ``readings``, ``forces`` are updated.

    ``joint`` is the joint's one-sample map in coefficient form, (2, 2 + 16); ``force_nodes`` F_t at the
    tick's four fitting nodes; ``noise`` the noise of readings 1 ... N (the last: the next boundary's);
    ``readings[0]`` the boundary's reading, and on return readings 1 ... N and the N applied forces.
    """
    samples = forces.shape[0]
    law_states = controller.shape[0] - 3
    tick_coeffs = fit @ force_nodes
    length = 1.0 / samples
    step = sample_s * master_velocity_m_per_s
    held = np.zeros(8)
    new_states = np.zeros(law_states)
    reading = readings[0]
    for j in range(samples):
        if j > 0:
            reading = _read(state[0], resolution_m) + noise[j - 1]
            readings[j] = reading
        previous = controller[1]
        velocity = previous + filter_gain * ((reading - controller[0]) / sample_s - previous)
        master = master_position_m + j * step
        force = force_state[0] * reading + force_state[1] * velocity
        for i in range(law_states):
            force += force_state[2 + i] * controller[3 + i]
        force += force_input[0] * master + force_input[1] * master_velocity_m_per_s + force_input[2]
        force = min(max(force, -limit_N), limit_N)
        applied = controller[2] if delayed else force
        if law_states:
            held[0], held[1], held[2], held[3] = reading, velocity, master, master_velocity_m_per_s
            held[4], held[5], held[6], held[7] = 0.0, 1.0, applied, 0.0
            for i in range(law_states):
                total = 0.0
                for m in range(law_states):
                    total += transition[i, m] * controller[3 + m]
                for m in range(8):
                    total += inputs[i, m] * held[m]
                new_states[i] = total
            for i in range(law_states):
                controller[3 + i] = new_states[i]
        controller[0], controller[1], controller[2] = reading, velocity, force
        forces[j] = applied
        # F_t over the sample: the tick's cubic p(s) at s = a + length sigma, with the held force added.
        a = j * length
        c0, c1, c2, c3 = tick_coeffs[0], tick_coeffs[1], tick_coeffs[2], tick_coeffs[3]
        q0 = c0 + a * (c1 + a * (c2 + a * c3)) + applied
        q1 = length * (c1 + a * (2.0 * c2 + 3.0 * a * c3))
        q2 = length * length * (c2 + 3.0 * a * c3)
        q3 = length * length * length * c3
        x, v = state[0], state[1]
        for row in range(2):
            state[row] = (joint[row, 0] * x + joint[row, 1] * v
                          + joint[row, 2 + _FORCE_CHANNEL] * q0
                          + joint[row, 2 + _CHANNELS + _FORCE_CHANNEL] * q1
                          + joint[row, 2 + 2 * _CHANNELS + _FORCE_CHANNEL] * q2
                          + joint[row, 2 + 3 * _CHANNELS + _FORCE_CHANNEL] * q3
                          + joint[row, 2 + _ONE_CHANNEL])
    readings[samples] = _read(state[0], resolution_m) + noise[samples - 1]


@numba.njit(cache=True, nogil=True)
def _read(position_m, resolution_m):
    """The encoder's quantisation, as :meth:`SimulatedRobot.read_position_m` has it."""
    if resolution_m > 0.0:
        return resolution_m * math.floor(position_m / resolution_m)
    return position_m


#: The fit of a cubic through the nodes, for the compiled loop.
FIT_MATRIX = np.ascontiguousarray(FIT)
