"""A sampled drive's arithmetic, compiled: the encoder, the velocity estimate and a mode's law, per sample.

Each step is written once here and used three ways: sample by sample by
:class:`slave_station.sampled_drive.SampledDrive` (through any :class:`slave_station.robot.Robot`), read on
unit vectors by the stability analysis (:mod:`scenarios.stability.slave_model`), and, in
:func:`run_tick`, over a whole tick on the simulated robot in one call. A tick of a 20 kHz drive is
twenty samples; sample by sample each costs a few microseconds of Python calls, in :func:`run_tick` a
few tens of nanoseconds.

:func:`run_tick` applies where the robot is the simulated one, its joint is linear in one mode (no wall,
no dry friction), no law's state reads F_E, and the tick holds no breakpoint of the environment's force.
Its one difference from the sample-by-sample path: the environment's time force over each sample is the
tick's cubic fit (through four values of the tick, as the ideal drive takes it) restricted to the sample,
where the other path fits a cubic to four values of each sample. Both are the exact integrator's input
model; for smooth forces they agree to about 1e-12 relative.

Compiled with numba (``cache=True``: the machine code is kept beside this file); only sampled drives
import the module.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from common.exact_flow import FIT

#: The joint's input channels (:data:`common.plant.SLAVE_INPUTS`): F_t and the constant one.
_FORCE_CHANNEL, _ONE_CHANNEL, _CHANNELS = 2, 3, 4
_JIT = {"cache": True, "nogil": True}


@numba.njit(**_JIT)
def encoder_reading(position_m, resolution_m):
    """An incremental encoder's reading of a position: ``q floor(x / q)``, or x for q = 0."""
    if resolution_m > 0.0:
        return resolution_m * math.floor(position_m / resolution_m)
    return position_m


@numba.njit(**_JIT)
def estimated_velocity(controller, reading_m, sample_s, filter_gain):
    """The velocity estimate at a sample: the backward difference, through the filter of gain g.

    ``controller`` is the controller's state before the sample, (y_prev, v_prev, u_prev, c).
    """
    previous = controller[1]
    return previous + filter_gain * ((reading_m - controller[0]) / sample_s - previous)


@numba.njit(**_JIT)
def control_sample(force_state, force_input, transition, inputs, limit_N, delayed, sample_s, filter_gain,
                   controller, reading_m, master_position_m, master_velocity_m_per_s, environment_N):
    """One sample of a mode's law: the force applied over it; ``controller`` is updated in place.

    The law's gains on (y, v, c) and on (x_M, v_M, 1), its states' one-sample map (``transition``, and
    ``inputs`` on (y, v, x_M, v_M, F_t = 0, 1, u, F_E)) and the actuator's limit are
    :class:`slave_station.sampled_drive.SampledLaw`'s.
    """
    velocity = estimated_velocity(controller, reading_m, sample_s, filter_gain)
    law_states = controller.shape[0] - 3
    force = force_state[0] * reading_m + force_state[1] * velocity
    for i in range(law_states):
        force += force_state[2 + i] * controller[3 + i]
    force += force_input[0] * master_position_m + force_input[1] * master_velocity_m_per_s + force_input[2]
    force = min(max(force, -limit_N), limit_N)
    applied = controller[2] if delayed else force
    if law_states:
        held = (reading_m, velocity, master_position_m, master_velocity_m_per_s, 0.0, 1.0, applied,
                environment_N)
        states = np.empty(law_states)
        for i in range(law_states):
            total = 0.0
            for m in range(law_states):
                total += transition[i, m] * controller[3 + m]
            for m in range(8):
                total += inputs[i, m] * held[m]
            states[i] = total
        controller[3:] = states
    controller[0], controller[1], controller[2] = reading_m, velocity, force
    return applied


@numba.njit(**_JIT)
def run_tick(joint, state, controller, force_nodes, fit, noise, readings, forces, resolution_m, sample_s,
             filter_gain, delayed, force_state, force_input, transition, inputs, limit_N, master_position_m,
             master_velocity_m_per_s):
    """The tick's samples on the simulated robot (see the module); the arrays are updated in place.

    ``joint`` is the joint's one-sample map in coefficient form, (2, 2 + 16); ``force_nodes`` F_t at the
    tick's four fitting nodes; ``noise`` the noise of readings 1 ... N (the last: the next boundary's);
    ``readings[0]`` the boundary's reading, and on return readings 1 ... N and the N applied forces.
    """
    samples = forces.shape[0]
    tick_coeffs = fit @ force_nodes
    length = 1.0 / samples
    step = sample_s * master_velocity_m_per_s
    reading = readings[0]
    for j in range(samples):
        if j > 0:
            reading = encoder_reading(state[0], resolution_m) + noise[j - 1]
            readings[j] = reading
        applied = control_sample(force_state, force_input, transition, inputs, limit_N, delayed, sample_s,
                                 filter_gain, controller, reading, master_position_m + j * step,
                                 master_velocity_m_per_s, 0.0)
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
    readings[samples] = encoder_reading(state[0], resolution_m) + noise[samples - 1]


#: The fit of a cubic through the nodes, for the compiled loop.
FIT_MATRIX = np.ascontiguousarray(FIT)
