"""The slave's tick protocol: what it publishes at a tick boundary, and how it takes its newest input.

One object, pure (the runtime passes the time, the input and the stamps), driven the same way by the
offline runtime and the real-time station. At each boundary t_k the runtime calls
:meth:`SlaveProtocol.publish` (the feedback and the ground truth at t_k), then
:meth:`SlaveProtocol.advance` with the newest master state it has; the slave decides its state and runs
the tick. States (:mod:`common.safety`):

``waiting``
    no master state yet: the slave's scenario has not started (its core does not advance, as the master's
    does not before it meets the slave, so that both start the scenario's clock together); it publishes
    its rest state with its feedback flagged invalid.
``running``
    fresh master states: the control law tracks them.
``safe``
    no valid master state for ``safety.watchdog_ms``: the slave holds the position it had, with its force
    bounded by ``safety.hold_force_limit_N``, and flags its feedback invalid; it resumes by itself when the
    stream returns (a restarted master, under a new epoch, included).
``estop``
    the emergency stop is engaged: the same hold, until it is re-armed.

When the master's state of the run's last boundary (tick N) arrives, the run is over: the slave holds
(``safe``), and says that this is the shutdown.

A runtime in which both stations start together (the offline one: they meet at t = 0) starts the slave
``running``; until the first master state arrives it tracks the master's rest state (0, 0). A station
that has received nothing yet stays in the state it started in: its watchdog is armed by the first
input.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from common.config import Scenario
from common.messages import (
    SLAVE_FEEDBACK,
    SLAVE_TRUTH,
    ZERO_TIME,
    MasterState,
    SlaveFeedback,
    SlaveTruth,
    Stamper,
)
from common.safety import ESTOP, RUNNING, SAFE, SHUTDOWN, WAITING, SafetyState
from slave_station.core import SlaveCore


class Boundary(NamedTuple):
    """The slave's values at a tick boundary, as its feedback and ground truth report them."""

    #: The two messages' envelopes, stamped at the boundary: a state change the tick then decides is
    #: stamped later than the messages that precede it.
    feedback_stamp: dict[str, Any]
    truth_stamp: dict[str, Any]
    position_m: float
    velocity_m_per_s: float
    held_estimate_N: float
    phase: int
    cycle: int
    display_force_N: float
    environment_force_N: float
    instantaneous_estimate_N: float
    #: The master state the last tick tracked (None before the first).
    used: MasterState | None
    #: Whether the slave tracks the master (its feedback is then valid).
    running: bool


class SlaveProtocol:
    """The slave's tick: its core, its safety states, and the messages it builds.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    stamp : Stamper
        Gives each message its envelope (epoch, sequence number, clocks).
    start : str
        ``waiting`` (a real-time station, until it meets the master) or ``running``.
    last_tick : int, optional
        The master's tick whose state ends the run (default: the scenario's N; a station run for
        ``--duration-s`` takes that many ticks, as its master does).
    """

    def __init__(self, scenario: Scenario, stamp: Stamper, start: str = WAITING,
                 last_tick: int | None = None) -> None:
        self.core = SlaveCore(scenario)
        self._stamp = stamp
        self._watchdog_ns = round(scenario.safety.watchdog_ms * 1e6)
        self._silence = f"no master state for {scenario.safety.watchdog_ms:g} ms"
        self._last_tick = scenario.ticks if last_tick is None else last_tick
        self._finished = False
        self.safety = SafetyState(start)
        self._hold_m = 0.0
        #: The master state the last tick tracked, echoed in the feedback.
        self._used: MasterState | None = None

    @property
    def state(self) -> str:
        """The safety state."""
        return self.safety.state

    @property
    def operating(self) -> bool:
        """Whether the slave operates with the master (for a run of limited length)."""
        return self.safety.state == RUNNING

    @property
    def finished(self) -> bool:
        """Whether the master's last state of the run has come (the slave then holds, and stops)."""
        return self._finished

    def publish(self) -> tuple[SlaveFeedback, SlaveTruth]:
        """The messages of the current tick boundary.

        Returns
        -------
        (SlaveFeedback, SlaveTruth)
            The feedback for the master (the held estimate, the force to display, the master state it
            used), and the ground truth for the recording.
        """
        return self.messages(self.boundary())

    def boundary(self) -> Boundary:
        """What the current tick boundary's messages report, taken before the tick runs.

        A station that must use its input as soon as it can takes this (a few values and the messages'
        envelopes), runs the tick, and builds the messages (:meth:`messages`) after it.

        Returns
        -------
        Boundary
            The values at the boundary.
        """
        core = self.core
        x_s, v_s = core.state
        return Boundary(self._stamp(SLAVE_FEEDBACK), self._stamp(SLAVE_TRUTH), x_s, v_s, core.held_estimate_N,
                        core.phase, core.cycle, core.display_force_N, core.environment_force_N,
                        core.instantaneous_estimate_N, self._used, self.safety.state == RUNNING)

    def messages(self, at: Boundary) -> tuple[SlaveFeedback, SlaveTruth]:
        """The messages of a tick boundary, from what :meth:`boundary` took there.

        Parameters
        ----------
        at : Boundary
            The boundary's values.

        Returns
        -------
        (SlaveFeedback, SlaveTruth)
            As :meth:`publish`.
        """
        used = at.used
        feedback = SlaveFeedback(
            **at.feedback_stamp, held_estimate_N=at.held_estimate_N,
            display_force_N=at.display_force_N, phase=at.phase, cycle=at.cycle,
            slave_position_m=at.position_m, master_seq=used.seq if used else -1,
            master_mono=used.mono if used else ZERO_TIME, valid=at.running,
        )
        truth = SlaveTruth(
            **at.truth_stamp, environment_force_N=at.environment_force_N,
            slave_position_m=at.position_m, slave_velocity_m_per_s=at.velocity_m_per_s,
            instantaneous_estimate_N=at.instantaneous_estimate_N, held_estimate_N=at.held_estimate_N,
            phase=at.phase, estimate_error_N=at.held_estimate_N - at.environment_force_N,
            tracking_error_m=(used.position_m if used else 0.0) - at.position_m,
        )
        return feedback, truth

    def advance(self, master: MasterState | None, silent_ns: int | None, estop: bool = False) -> None:
        """Decide the state from the newest input, and run the tick.

        Parameters
        ----------
        master : MasterState or None
            The newest valid master state the station has (None before the first).
        silent_ns : int or None
            How long ago the newest accepted master state arrived (None before the first).
        estop : bool
            Whether the emergency stop is engaged.
        """
        self._decide(master, silent_ns, estop)
        state = self.safety.state
        if state == RUNNING:
            self._used = master
            if master is None:
                self.core.step(0.0, 0.0)
            else:
                self.core.step(master.position_m, master.velocity_m_per_s)
        elif state != WAITING:
            self.core.step(self._hold_m, 0.0, safe=True)

    def _decide(self, master: MasterState | None, silent_ns: int | None, estop: bool) -> None:
        fresh = master is not None and silent_ns is not None and silent_ns < self._watchdog_ns
        if estop:
            self._hold(ESTOP, "emergency stop engaged")
        elif master is not None and master.tick >= self._last_tick:
            self._hold(SAFE, f"{SHUTDOWN}: the master finished the run")
            self._finished = True
        elif fresh:
            self.safety.enter(RUNNING, "master state received" if self.safety.state == WAITING
                              else "master state stream is back")
        elif master is not None and self.safety.state != WAITING:
            self._hold(SAFE, self._silence)

    def _hold(self, state: str, why: str) -> None:
        position = self.core.state[0]
        if self.safety.enter(state, why):
            self._hold_m = position
