"""The master's tick protocol: which force it displays, what it publishes, and how it runs the tick.

One object, pure (the runtime passes the time, the input and the stamps), driven the same way by the
offline runtime and the real-time station. At each boundary t_k the runtime calls
:meth:`MasterProtocol.publish` with the newest slave feedback it has: the master decides its state and
the force it applies over the tick, and returns its state at t_k with that force; then
:meth:`MasterProtocol.advance` runs the tick. States (:mod:`common.safety`):

``waiting``
    no valid feedback yet: the operator waits (the core does not advance) and the master publishes its
    rest state, so that the slave can find it.
``running``
    valid, fresh feedback: its display force is applied.
``fading``
    no valid feedback for ``safety.watchdog_ms``: the displayed force fades to zero over ``fade_ms``;
    running resumes when feedback returns.
``estop``
    the emergency stop is engaged: no force is displayed until it is re-armed.

A runtime in which both stations start together (the offline one: they meet at t = 0) starts the master
``running``; until the first feedback arrives it applies no force. A station that has received nothing
yet stays in the state it started in: its watchdog is armed by the first input.
"""

from __future__ import annotations

from common.config import Scenario
from common.messages import MASTER_STATE, MasterState, SlaveFeedback, Stamper
from common.safety import ESTOP, FADING, RUNNING, WAITING, SafetyState
from master_station.core import MasterCore
from master_station.feedback import FeedbackFader


class MasterProtocol:
    """The master's tick: its core, its safety states, and the state message it builds.

    Parameters
    ----------
    scenario : Scenario
        The validated scenario.
    stamp : Stamper
        Gives each message its envelope (epoch, sequence number, clocks).
    start : str
        ``waiting`` (a real-time station, until it meets the slave) or ``running``.
    """

    def __init__(self, scenario: Scenario, stamp: Stamper, start: str = WAITING) -> None:
        self.core = MasterCore(scenario)
        self._stamp = stamp
        self._watchdog_ns = round(scenario.safety.watchdog_ms * 1e6)
        self._silence = f"no feedback for {scenario.safety.watchdog_ms:g} ms"
        self._fader = FeedbackFader(round(scenario.safety.fade_ms * 1e6))
        self.safety = SafetyState(start)
        #: The force applied over the current tick.
        self.applied_N = 0.0

    @property
    def state(self) -> str:
        """The safety state."""
        return self.safety.state

    @property
    def operating(self) -> bool:
        """The master operates once it has met the slave, whatever the feedback does later."""
        return self.safety.state != WAITING

    @property
    def finished(self) -> bool:
        """The master ends the run itself (at --duration-s): the slave never ends it."""
        return False

    def publish(self, now_ns: int, feedback: SlaveFeedback | None, silent_ns: int | None,
                estop: bool = False) -> MasterState:
        """Decide the state and the force applied over the coming tick; the state at this boundary.

        Parameters
        ----------
        now_ns : int
            The time (the fade runs on it).
        feedback : SlaveFeedback or None
            The newest feedback the station has (None before the first).
        silent_ns : int or None
            How long ago the newest accepted feedback arrived (None before the first).
        estop : bool
            Whether the emergency stop is engaged.

        Returns
        -------
        MasterState
            The master at this boundary, with the force it applies over the tick.
        """
        self.applied_N = self._decide(now_ns, feedback, silent_ns, estop)
        return self.state_message()

    def advance(self) -> None:
        """Run the tick with the force decided at its boundary (not while waiting for the slave)."""
        if self.safety.state != WAITING:
            self.core.step(self.applied_N)

    def state_message(self) -> MasterState:
        """The state at the current boundary with the force last decided (at t_N: the last sample of a run).

        Returns
        -------
        MasterState
            The message.
        """
        core = self.core
        x, v, _ = core.state
        return MasterState(
            **self._stamp(MASTER_STATE), position_m=x, velocity_m_per_s=v,
            operator_force_N=core.operator_force_N, feedback_force_N=self.applied_N,
            reference_m=core.reference_m, tick=core.tick,
        )

    def _decide(self, now_ns: int, feedback: SlaveFeedback | None, silent_ns: int | None,
                estop: bool) -> float:
        fresh = (feedback is not None and feedback.valid and silent_ns is not None
                 and silent_ns < self._watchdog_ns)
        if estop:
            self.safety.enter(ESTOP, "emergency stop engaged")
            return self._fader.stop()
        if fresh:
            self.safety.enter(RUNNING, "valid feedback from the slave")
            return self._fader.fresh(feedback.display_force_N)  # type: ignore[union-attr]
        if feedback is None or self.safety.state == WAITING:
            return 0.0
        why = "feedback flagged invalid" if feedback is not None and not feedback.valid else self._silence
        self.safety.enter(FADING, why)
        return self._fader.lost(now_ns)
