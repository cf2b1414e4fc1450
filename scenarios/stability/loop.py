"""The linearised loop of both stations over one period, exactly as the offline runtime runs it.

The paper's certificate (:mod:`scenarios.stability.paper`) analyses an idealised tracking-error model;
this module builds the sampled-data loop that the offline runtime (:mod:`scenarios.offline`) actually
runs: operator and master, slave, control law with its registers, and constant link delays of whole ticks.
Every tick map is assembled from the same matrices the station cores integrate (:mod:`common.plant`, its
exact maps from :func:`common.exact_flow.augmented_map`, and the law's own register updates), so the
analysis covers the code that runs. It is linearised: the operator's force is taken unsaturated, the
slave's actuator unsaturated and out of contact with any wall, and the exogenous inputs (x_ref, F_E) are
zero.

The tick protocol, at each boundary t_k, with link delays of d_ms ticks (master to slave) and d_sm ticks
(slave to master):

- the slave displays D_k, read from the law's registers
  (:meth:`common.controller.ControlLaw.display_force_N`);
- the master applies D_{k - d_sm} over tick k (zero before the first arrival);
- the slave tracks the master sample of boundary k - d_ms, as ``x_M + v_M (t - t_k)`` with v_M held (the
  master's rest state before the first arrival);
- both advance one tick, and the law updates its registers from the slave's state at both ends of it.

The state at a tick boundary is (x_M, v_M, z), the slave loop's (x_S, v_S and the law's own states), the
law's registers (for the switching controller F_bar and, for ``continuous``, the tick mean), then the
slave-to-master delay line (D_{k-1} ... D_{k-d_sm}) and the master-to-slave delay line ((x_M, v_M)_{k-1}
... (x_M, v_M)_{k-d_ms}). The period map is the product of the P tick maps from tick 0, the first tick of
the law's cycle; the loop is P-periodic, so its spectral radius decides linear stability.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import msgspec
import numpy as np

from common.config import FRICTION_KEYS, Scenario
from common.control_law import SENSED, linear_map
from common.controller import control_law
from common.exact_flow import augmented_map, coefficient_column
from common.plant import MASTER_INPUTS, MASTER_STATE, OperatorModel, Saturation, master_loop
from scenarios.stability.slave_model import SlaveModel, slave_model


def nonlinear_setting(scenario: Scenario) -> str | None:
    """Why the analysis does not apply to a scenario: a setting that its linear loop does not have.

    Parameters
    ----------
    scenario : Scenario
        The scenario.

    Returns
    -------
    str or None
        The key, its value and why; None when the loop is the linear one the analysis is about.
    """
    plant = scenario.plant
    for joint in ("slave", "master"):
        for name in FRICTION_KEYS:
            value = getattr(plant, f"{joint}_{name}")
            if value:
                return (f"plant.{joint}_{name} = {value!r}: certify analyses the frictionless loop, which is "
                        "linear in each phase; with dry friction the loop switches between sliding forward, "
                        "sliding backward and stuck with the state, and viscous friction and weight are not "
                        "in the analysis's matrices. Its certificate without the friction keys says nothing "
                        "about this joint; run the scenario (teleop-scenario run, sweep, compare) to see "
                        "what the friction does")
    law = control_law(scenario)
    if not law.linear:
        return f"controller.method = {scenario.controller.method!r}: {law.nonlinearity}"
    return None


#: The master loop's feedback force is input channel 1 (held over the tick: c_0 only).
_MASTER_FEEDBACK_COLUMN = coefficient_column(len(MASTER_STATE), len(MASTER_INPUTS), 1, 0)


def with_changes(
    scenario: Scenario,
    *,
    slave_mass_kg: float | None = None,
    master_mass_kg: float | None = None,
    **controller: float | str,
) -> Scenario:
    """A copy of the scenario with other masses or controller settings (the gain search uses it).

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    slave_mass_kg, master_mass_kg : float, optional
        New masses; the slave's need not lie in ``mass_range_kg`` (the analysis sweeps it).
    **controller : float or str
        ``[controller]`` fields to replace, e.g. ``K2=5.0`` or ``feedback="continuous"``.

    Returns
    -------
    Scenario
        The modified copy (not re-validated).
    """
    plant = scenario.plant
    if slave_mass_kg is not None:
        plant = msgspec.structs.replace(plant, slave_mass_kg=float(slave_mass_kg))
    if master_mass_kg is not None:
        plant = msgspec.structs.replace(plant, master_mass_kg=float(master_mass_kg))
    ctrl = msgspec.structs.replace(scenario.controller, **controller) if controller else scenario.controller
    return msgspec.structs.replace(scenario, plant=plant, controller=ctrl)


def delay_ticks(delay_ms: float, rate_hz: float) -> int:
    """The whole ticks a message waits on a link of fixed delay ``delay_ms``.

    A message sent at boundary t_k is due at t_k + delay and used from the first tick boundary at or after
    that (the runtimes deliver at tick boundaries, with times in integer nanoseconds).

    Parameters
    ----------
    delay_ms : float
        The one-way delay.
    rate_hz : float
        The tick rate.

    Returns
    -------
    int
        d, such that the sample of boundary k is used at boundary k + d.
    """
    delay_ns = round(delay_ms * 1e6)
    if delay_ns <= 0:
        return 0
    d = max(1, math.floor(delay_ns * rate_hz / 1e9))
    while round(d * 1e9 / rate_hz) < delay_ns:
        d += 1
    while d > 1 and round((d - 1) * 1e9 / rate_hz) >= delay_ns:
        d -= 1
    return d


def spectral_radius(matrix: np.ndarray) -> float:
    """The largest eigenvalue modulus.

    Parameters
    ----------
    matrix : ndarray, shape (n, n)
        A square matrix.

    Returns
    -------
    float
        ``max |eig(matrix)|``.
    """
    return float(np.max(np.abs(np.linalg.eigvals(matrix))))


def master_tick_map(scenario: Scenario) -> np.ndarray:
    """The master's exact one-tick map in coefficient form, the operator's force unsaturated.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.

    Returns
    -------
    ndarray, shape (3, 15)
        The map the master core propagates its linear mode with.
    """
    operator = OperatorModel.from_config(scenario.operator)
    a, b = master_loop(scenario.plant.master_mass_kg, operator, Saturation.LINEAR)
    return augmented_map(a, b, scenario.tick_s)


#: Tick structures by what they depend on (see :func:`_shared_ticks`); a scan builds a few dozen.
_TICKS: dict[bytes, list[_Tick]] = {}
#: The most structures kept: the oldest goes first.
TICK_CACHE_ENTRIES = 256


def _shared_ticks(loop: LinearLoop) -> list[_Tick]:
    """The loop's tick structures, built once for all the loops that differ only in the slave's mass.

    A structure T = C + U S V holds everything of a tick but the slave's block S: the master's map, the
    law's register updates and displayed force, the delay lines. None of them depends on the slave's
    mass (the controller does not know it), so the loops of a grid or a delay scan over masses share
    them; each loop keeps its own blocks S.
    """
    key = msgspec.json.encode((with_changes(loop.scenario, slave_mass_kg=1.0), loop.master_to_slave_ticks,
                               loop.slave_to_master_ticks), enc_hook=_plain) + loop.master_map.tobytes()
    ticks = _TICKS.get(key)
    if ticks is None:
        ticks = [loop._tick(k) for k in range(loop.period_ticks)]
        if len(_TICKS) >= TICK_CACHE_ENTRIES:
            _TICKS.pop(next(iter(_TICKS)))
        _TICKS[key] = ticks
    return ticks


def _plain(value: object) -> object:
    """A numpy scalar (a gain search's candidate) as the Python number it is, for a key."""
    if isinstance(value, np.generic):
        return value.item()
    raise NotImplementedError(f"no key for {type(value).__name__}")


@dataclass(frozen=True)
class _Tick:
    """One tick map in the form T = C + U S V, S the slave's block for the tick's mode."""

    mode: int
    constant: np.ndarray  # C, (size, size)
    output: np.ndarray  # U, (size, n): where the slave's new X goes (its own rows and the registers)
    gather: np.ndarray  # V, (n + 3, size): the slave's X, x_M, v_M and h v_M from the state


class LinearLoop:
    """The linearised loop of the two cores over one period, with constant link delays.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario: tick, gains, masses, operator and control law are read from it; its link
        delays give the default delays (whole ticks, see :func:`delay_ticks`).
    feedback : str, optional
        ``"held"`` or ``"continuous"``; default the scenario's.
    slave_mass_kg : float, optional
        The slave's mass; default the scenario's.
    master_to_slave_ticks, slave_to_master_ticks : int, optional
        Constant one-way delays in ticks; default from ``link.*.delay_ms``.
    master_map : ndarray, optional
        The master's tick map, when the caller already has it (it does not depend on the slave's mass).
    slave : SlaveModel, optional
        The slave's model, when the caller already has it for this mass (delay scans); default the one
        of the scenario's drive (:func:`scenarios.stability.slave_model.slave_model`).
    """

    def __init__(
        self,
        scenario: Scenario,
        *,
        feedback: str | None = None,
        slave_mass_kg: float | None = None,
        master_to_slave_ticks: int | None = None,
        slave_to_master_ticks: int | None = None,
        master_map: np.ndarray | None = None,
        slave: SlaveModel | None = None,
    ) -> None:
        rate = scenario.timing.rate_hz
        self.feedback = feedback or scenario.controller.feedback
        if self.feedback not in ("held", "continuous"):
            raise ValueError(f"feedback must be 'held' or 'continuous', got {self.feedback!r}")
        mass = scenario.plant.slave_mass_kg if slave_mass_kg is None else slave_mass_kg
        self.slave_mass_kg = float(mass)
        self.master_to_slave_ticks = int(
            delay_ticks(scenario.link.master_to_slave.delay_ms, rate)
            if master_to_slave_ticks is None else master_to_slave_ticks
        )
        self.slave_to_master_ticks = int(
            delay_ticks(scenario.link.slave_to_master.delay_ms, rate)
            if slave_to_master_ticks is None else slave_to_master_ticks
        )
        if self.master_to_slave_ticks < 0 or self.slave_to_master_ticks < 0:
            raise ValueError("delays must be non-negative numbers of ticks")
        self.scenario = with_changes(scenario, slave_mass_kg=self.slave_mass_kg, feedback=self.feedback)
        self.tick_s = scenario.tick_s
        self.law = control_law(self.scenario)
        self.period_ticks = self.law.period_ticks
        self.master_map = master_tick_map(self.scenario) if master_map is None else master_map
        #: The slave's model: its blocks per mode, what the law reads of its state.
        self.slave = slave_model(self.scenario, self.law) if slave is None else slave
        self.slave_blocks = self.slave.blocks
        self.slave_size = len(self.slave.names)
        self.names = self._layout()
        self.index = {name: i for i, name in enumerate(self.names)}
        self.ticks = _shared_ticks(self)

    # -- layout ---------------------------------------------------------------------------------------

    def _layout(self) -> tuple[str, ...]:
        names = [*MASTER_STATE, *self.slave.names, *self.law.registers]
        names += [f"display[k-{j + 1}]" for j in range(self.slave_to_master_ticks)]
        for j in range(self.master_to_slave_ticks):
            names += [f"x_M[k-{j + 1}]", f"v_M[k-{j + 1}]"]
        return tuple(names)

    @property
    def size(self) -> int:
        """Dimension of the augmented state."""
        return len(self.names)

    @cached_property
    def _slave_slice(self) -> slice:
        start = len(MASTER_STATE)
        return slice(start, start + self.slave_size)

    @cached_property
    def _register_slice(self) -> slice:
        start = self._slave_slice.stop
        return slice(start, start + len(self.law.registers))

    def _unit(self, name: str) -> np.ndarray:
        row = np.zeros(self.size)
        row[self.index[name]] = 1.0
        return row

    def display_row(self, tick: int) -> np.ndarray:
        """The row that gives D_k, the force the slave displays at boundary ``tick``.

        Parameters
        ----------
        tick : int
            The boundary index k.

        Returns
        -------
        ndarray, shape (n,)
            D_k = row @ state_k.
        """
        row = np.zeros(self.size)
        law, registers = self.law, len(self.law.registers)
        row[self._register_slice] = linear_map(lambda r: law.display_force_N(tick, r), registers)[0]
        return row

    @cached_property
    def display_source(self) -> str:
        """The register a displayed-force delay line takes its scale from: the last one the display reads.

        The law lists its registers slowest first (a memory, then a tick mean), so this is the fastest of
        those the master is shown.
        """
        read = np.zeros(len(self.law.registers), dtype=bool)
        for k in range(self.period_ticks):
            read |= self.display_row(k)[self._register_slice] != 0.0
        return self.law.registers[int(np.flatnonzero(read)[-1])]

    def applied_row(self, tick: int) -> np.ndarray:
        """The row that gives the force the master applies over tick ``tick``: D_{k - d_sm}.

        Parameters
        ----------
        tick : int
            The boundary index k.

        Returns
        -------
        ndarray, shape (n,)
            The applied force = row @ state_k.
        """
        if self.slave_to_master_ticks == 0:
            return self.display_row(tick)
        return self._unit(f"display[k-{self.slave_to_master_ticks}]")

    def _sample_rows(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.master_to_slave_ticks
        if d == 0:
            return self._unit("x_M"), self._unit("v_M")
        return self._unit(f"x_M[k-{d}]"), self._unit(f"v_M[k-{d}]")

    def _tick(self, tick: int) -> _Tick:
        size, h, n = self.size, self.tick_s, self.slave_size
        mode = self.law.mode(tick)
        c = np.zeros((size, size))
        u = np.zeros((size, n))
        v = np.zeros((n + 3, size))
        ix = self.index
        slave, registers = self._slave_slice, self._register_slice
        # Master: (x_M, v_M, z)' = Phi_M (x_M, v_M, z) + g_fb * applied force (held over the tick).
        c[0:3, 0:3] = self.master_map[:, : len(MASTER_STATE)]
        c[0:3] += np.outer(self.master_map[:, _MASTER_FEEDBACK_COLUMN], self.applied_row(tick))
        # Slave: X' = S (X, x_M, v_M, h v_M) with the delayed master sample.
        x_m, v_m = self._sample_rows()
        v[:n, slave] = np.eye(n)
        v[n] = x_m
        v[n + 1] = v_m
        v[n + 2] = h * v_m
        u[slave] = np.eye(n)
        # The law's registers: new = R_before X_k + R_after X_{k+1} + R_registers r_k + R_sensed s_k, where
        # s_k is the master sample the tick tracked; F_E and a sensor's noise are exogenous and zero.
        # The law reads the slave's state through the drive's view of it.
        law, count, view = self.law, len(self.law.registers), self.slave.view
        seen = view.shape[0]
        update = linear_map(lambda b, a, r, s: law.update(tick, b, a, r, s), seen, seen, count, len(SENSED))
        c[registers, slave] = update[:, :seen] @ view
        u[registers] = update[:, seen : 2 * seen] @ view
        c[registers, registers] = update[:, 2 * seen : 2 * seen + count]
        sensed = update[:, 2 * seen + count :]
        c[registers] += np.outer(sensed[:, 0], x_m) + np.outer(sensed[:, 1], v_m)
        # Delay lines shift by one tick.
        d_sm, d_ms = self.slave_to_master_ticks, self.master_to_slave_ticks
        for j in range(d_sm):
            c[ix[f"display[k-{j + 1}]"]] = self.display_row(tick) if j == 0 else self._unit(f"display[k-{j}]")
        for j in range(d_ms):
            src_x, src_v = ("x_M", "v_M") if j == 0 else (f"x_M[k-{j}]", f"v_M[k-{j}]")
            c[ix[f"x_M[k-{j + 1}]"], ix[src_x]] = 1.0
            c[ix[f"v_M[k-{j + 1}]"], ix[src_v]] = 1.0
        return _Tick(mode, c, u, v)

    # -- maps ------------------------------------------------------------------------------------------

    def tick_map(self, tick: int) -> np.ndarray:
        """The exact linear map from the state at boundary ``tick`` to the state at ``tick + 1``.

        Parameters
        ----------
        tick : int
            The boundary index k (taken modulo the period).

        Returns
        -------
        ndarray, shape (n, n)
            T_k.
        """
        t = self.ticks[tick % self.period_ticks]
        return t.constant + t.output @ self.slave_blocks[t.mode] @ t.gather

    def disturbance_map(self, tick: int) -> np.ndarray:
        """How the errors of a sampled drive's readings in tick ``tick`` enter the state at ``tick + 1``.

        Parameters
        ----------
        tick : int
            The boundary index k (taken modulo the period).

        Returns
        -------
        ndarray, shape (n, N)
            E_k: the state at k + 1 gains ``E_k d`` from the errors of readings 1 ... N - 1 of the tick and
            of boundary k + 1's reading.

        Raises
        ------
        ValueError
            For the ideal drive, which reads nothing.
        """
        if self.slave.disturbances is None:
            raise ValueError("the ideal drive has no readings")
        t = self.ticks[tick % self.period_ticks]
        return t.output @ self.slave.disturbances[t.mode]

    @cached_property
    def period_map(self) -> np.ndarray:
        """The map over one period from boundary 0 (the first tick of the law's cycle): T_{P-1} ... T_0."""
        m = np.eye(self.size)
        for k in range(self.period_ticks):
            m = self.tick_map(k) @ m
        return m

    @cached_property
    def spectral_radius(self) -> float:
        """Spectral radius of the period map: below one means linearly (exponentially) stable."""
        return spectral_radius(self.period_map)

    def initial_state(
        self,
        master: Sequence[float] = (0.0, 0.0, 0.0),
        slave: Sequence[float] = (0.0, 0.0),
        held_estimate_N: float = 0.0,
    ) -> np.ndarray:
        """An augmented state with the given master, slave and memory values and empty registers.

        Parameters
        ----------
        master : sequence of float
            (x_M, v_M, z).
        slave : sequence of float
            (x_S, v_S).
        held_estimate_N : float
            The first register (the switching controller's memory F_bar).

        Returns
        -------
        ndarray, shape (n,)
            The state; the other registers and both delay lines are zero (the runtimes' "nothing
            arrived yet").
        """
        x = np.zeros(self.size)
        x[0:3] = master
        x[self._slave_slice.start : self._slave_slice.start + len(slave)] = slave
        x[self._register_slice.start] = held_estimate_N
        return x

    def propagate(self, state: np.ndarray, ticks: int) -> np.ndarray:
        """States at boundaries 0 ... ``ticks`` from ``state`` at boundary 0.

        Parameters
        ----------
        state : ndarray, shape (n,)
            The state at boundary 0.
        ticks : int
            Number of ticks.

        Returns
        -------
        ndarray, shape (ticks + 1, n)
            The trajectory.
        """
        out = np.empty((ticks + 1, self.size))
        out[0] = state
        maps = [self.tick_map(k) for k in range(self.period_ticks)]
        for k in range(ticks):
            out[k + 1] = maps[k % len(maps)] @ out[k]
        return out
