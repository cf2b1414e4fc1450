"""``teleop-master``: the master station process.

Runs the master's tick protocol (:class:`master_station.protocol.MasterProtocol`: the operator and the
master robot, and the safety states ``waiting``, ``running``, ``fading`` and ``estop``) in real time,
publishes ``master/state`` every tick and displays the slave's feedback.
"""

from __future__ import annotations

import sys

import zenoh

from common.config import Scenario
from common.messages import MASTER_STATE, SLAVE_FEEDBACK, Message, SlaveFeedback
from master_station.protocol import MasterProtocol
from runtime.station import Station, StationOptions, main_for
from runtime.transport import StreamClass


class MasterStation(Station):
    """The master's real-time loop around its tick protocol."""

    protocol: MasterProtocol

    def __init__(self, options: StationOptions, scenario: Scenario, session: zenoh.Session) -> None:
        super().__init__("master", "slave", options, scenario, session,
                         lambda stamp: MasterProtocol(scenario, stamp))
        self.feedback = self.input_stream(SLAVE_FEEDBACK, SlaveFeedback)

    def tick(self) -> int:
        """One master tick: choose the force from the newest feedback, publish the state, advance."""
        now = self.now_ns()
        state = self.protocol.publish(now, self.feedback.latest, self.feedback.silent_for_ns(now),
                                      self.estop_engaged)
        self.send(MASTER_STATE, state, StreamClass.CONTROL)
        self.protocol.advance()
        return now

    def loop_delay_ns(self, used: Message, now_ns: int) -> int | None:
        """From the publish of the master state that a feedback echoes to this use of it, on this clock.

        Parameters
        ----------
        used : Message
            The feedback the tick used.
        now_ns : int
            When it used it.

        Returns
        -------
        int or None
            The loop delay; None when the feedback echoes no state (the slave not yet running).
        """
        if not isinstance(used, SlaveFeedback) or not used.valid or used.master_seq < 0:
            return None
        return now_ns - used.master_mono_ns

    def finish(self) -> None:
        """Publish the state at t_N = duration_s, the last sample of the run.

        It ends the slave's run too, so it is sent on the safety class (congestion control BLOCK): on a
        busy host a dropped last state left a hand-started slave holding safely until it was stopped.
        """
        self.send(MASTER_STATE, self.protocol.state_message(), StreamClass.SAFETY)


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
