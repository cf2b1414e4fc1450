"""``teleop-slave``: the slave station process.

Runs the slave's tick protocol (:class:`slave_station.protocol.SlaveProtocol`: the control law, the slave
robot and its environment, and the safety states ``waiting``, ``running``, ``safe`` and ``estop``) in real
time, tracking the newest master state, and streams the held estimate back every tick
(``slave/feedback``) with the ground truth for the recording (``slave/truth``).
"""

from __future__ import annotations

import sys

import zenoh

from common.config import Scenario
from common.messages import MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, MasterState
from runtime.station import Station, StationOptions, main_for
from runtime.transport import StreamClass
from slave_station.protocol import SlaveProtocol


class SlaveStation(Station):
    """The slave's real-time loop around its tick protocol."""

    protocol: SlaveProtocol
    locks_phase = True

    def __init__(self, options: StationOptions, scenario: Scenario, session: zenoh.Session) -> None:
        # The master's last state of the run ends the slave's: at --duration-s if given, as the master's.
        last_tick = round(options.duration_s * scenario.timing.rate_hz) if options.duration_s else None
        super().__init__("slave", "master", options, scenario, session,
                         lambda stamp: SlaveProtocol(scenario, stamp, last_tick=last_tick))
        self.master = self.input_stream(MASTER_STATE, MasterState)

    def tick(self) -> int:
        """One slave tick: track the newest master state, then publish the tick's feedback and truth."""
        # The boundary's values are taken before the step and its messages built after it, so that the
        # state is used sooner: the master takes the feedback at its own next deadline, which the step's
        # few tens of microseconds do not reach.
        boundary = self.protocol.boundary()
        master, now = self.master, self.now_ns()
        self.protocol.advance(master.latest, master.silent_for_ns(now), self.estop_engaged)
        feedback, truth = self.protocol.messages(boundary)
        self.send(SLAVE_FEEDBACK, feedback, StreamClass.CONTROL)
        self.send(SLAVE_TRUTH, truth, StreamClass.BULK)
        return now


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-slave``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        The exit code: 0 after a clean stop, 2 for bad input or a session that cannot be opened.
    """
    return main_for(SlaveStation, "teleop-slave",
                    "The slave station: switching controller, slave robot and environment.", argv)


if __name__ == "__main__":
    sys.exit(main())
