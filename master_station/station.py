"""``teleop-master``: the master station process.

Runs the operator and the master robot (:class:`master_station.core.MasterCore`) in real time, publishes
``master/state`` every tick and displays the slave's feedback. States:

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
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from common.config import Scenario
from common.messages import MASTER_STATE, SLAVE_FEEDBACK, MasterState, SlaveFeedback
from master_station.core import MasterCore
from master_station.feedback import FeedbackFader
from runtime.station import Station, main_for
from runtime.transport import StreamClass


class MasterStation(Station):
    """The master's real-time loop around its core."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario, session: zenoh.Session) -> None:
        super().__init__("master", "slave", args, scenario, session)
        self.core = MasterCore(scenario)
        self.feedback = self.input_stream(SLAVE_FEEDBACK, SlaveFeedback)
        self._fader = FeedbackFader(round(scenario.safety.fade_ms * 1e6))
        self._applied_N = 0.0

    @property
    def operating(self) -> bool:
        """The master operates once it has met the slave, whatever the feedback does later."""
        return self.state != "waiting"

    def tick(self, lateness_ns: int) -> None:
        """One master tick: choose the displayed force, publish the state, advance the core.

        Parameters
        ----------
        lateness_ns : int
            How late the tick started (unused: the core's time is the tick count).
        """
        now = self.now_ns()
        latest: SlaveFeedback | None = self.feedback.latest
        silent = self.feedback.silent_for_ns(now)
        fresh = latest is not None and latest.valid and silent is not None and silent < self.watchdog_ns
        if self.estop_engaged:
            self.set_state("estop", "emergency stop engaged")
            applied = self._fader.stop()
        elif fresh:
            self.set_state("running", "valid feedback from the slave")
            applied = self._fader.fresh(latest.display_force_N)  # type: ignore[union-attr]
        elif self.state == "waiting":
            applied = 0.0
        else:
            why = "feedback flagged invalid" if latest is not None and latest.valid is False else (
                f"no feedback for {self.scenario.safety.watchdog_ms:g} ms")
            self.set_state("fading", why)
            applied = self._fader.lost(now)
        self._publish_state(applied)
        if self.state != "waiting":
            self.core.step(applied)

    def finish(self) -> None:
        """Publish the state at t_N = duration_s, the last sample of the run."""
        self._publish_state(self._applied_N)

    def _publish_state(self, applied_N: float) -> None:
        self._applied_N = applied_N
        x, v, _ = self.core.state
        self.publish(MASTER_STATE, MasterState, StreamClass.CONTROL, position_m=x, velocity_m_per_s=v,
                     operator_force_N=self.core.operator_force_N, feedback_force_N=applied_N,
                     reference_m=self.core.reference_m, tick=self.core.tick)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-master``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        The exit code: 0 after a clean stop, 2 for bad input or a session that cannot be opened.
    """
    return main_for(MasterStation, "teleop-master", "The master station: operator and master robot.", argv)


if __name__ == "__main__":
    sys.exit(main())
