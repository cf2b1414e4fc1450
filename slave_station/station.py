"""``teleop-slave``: the slave station process.

Runs the switching controller, the slave robot and its environment (:class:`slave_station.core.SlaveCore`)
in real time, tracking the newest master state, and streams the held estimate back every tick
(``slave/feedback``) with the ground truth for the recording (``slave/truth``). States:

``waiting``
    no master state yet: the slave's scenario has not started (its core does not advance, as the
    master's does not before it meets the slave, so that both start the scenario's clock together); it
    publishes its rest state with its feedback flagged invalid.
``running``
    fresh master states: the switching controller tracks them.
``safe``
    no valid master state for ``safety.watchdog_ms``: the slave holds the position it had, with its
    force bounded by ``safety.hold_force_limit_N``, and flags its feedback invalid; it resumes by
    itself when the stream returns (a restarted master, under a new epoch, included).
``estop``
    the emergency stop is engaged: the same hold, until it is re-armed.
"""

from __future__ import annotations

import argparse
import sys

import zenoh

from common.config import Scenario
from common.messages import MASTER_STATE, SLAVE_FEEDBACK, SLAVE_TRUTH, MasterState, SlaveFeedback, SlaveTruth
from runtime.station import Station, main_for
from runtime.transport import StreamClass
from slave_station.core import SlaveCore


class SlaveStation(Station):
    """The slave's real-time loop around its core."""

    def __init__(self, args: argparse.Namespace, scenario: Scenario, session: zenoh.Session) -> None:
        super().__init__("slave", "master", args, scenario, session)
        self.core = SlaveCore(scenario)
        self.master = self.input_stream(MASTER_STATE, MasterState)
        self._hold_m = 0.0

    def tick(self, lateness_ns: int) -> None:
        """One slave tick: decide the state, publish feedback and truth, advance the core.

        Parameters
        ----------
        lateness_ns : int
            How late the tick started (unused: the core's time is the tick count).
        """
        now = self.now_ns()
        latest: MasterState | None = self.master.latest
        silent = self.master.silent_for_ns(now)
        fresh = latest is not None and silent is not None and silent < self.watchdog_ns
        x_s, v_s = self.core.state
        if self.estop_engaged:
            self._enter_hold("estop", "emergency stop engaged", x_s)
        elif fresh:
            why = "master state received" if self.state == "waiting" else "master state stream is back"
            self.set_state("running", why)
        elif self.state != "waiting":
            self._enter_hold("safe", f"no master state for {self.scenario.safety.watchdog_ms:g} ms", x_s)
        core = self.core
        held = core.held_estimate_N
        self.publish(SLAVE_FEEDBACK, SlaveFeedback, StreamClass.CONTROL, held_estimate_N=held,
                     display_force_N=core.display_force_N, phase=core.phase, cycle=core.cycle,
                     slave_position_m=x_s, master_seq=latest.seq if latest else -1,
                     master_mono_ns=latest.mono_ns if latest else -1, valid=self.state == "running")
        self.publish(SLAVE_TRUTH, SlaveTruth, StreamClass.BULK, environment_force_N=core.environment_force_N,
                     slave_position_m=x_s, slave_velocity_m_per_s=v_s,
                     instantaneous_estimate_N=core.instantaneous_estimate_N, held_estimate_N=held,
                     phase=core.phase)
        if self.state == "running" and latest is not None:
            core.step(latest.position_m, latest.velocity_m_per_s)
        elif self.state != "waiting":
            core.step(self._hold_m, 0.0, safe=True)

    def _enter_hold(self, state: str, why: str, position_m: float) -> None:
        if self.state != state:
            self._hold_m = position_m
        self.set_state(state, why)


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
