"""``teleop-estop``: engage or re-arm the emergency stop of a master-slave pair.

The command is published with the safety QoS (real-time priority, never dropped) several times over
half a second, so that it reaches stations that are just discovering the publisher.
"""

from __future__ import annotations

import argparse
import sys
import time

from common.messages import EMERGENCY_STOP, EmergencyStop, key
from common.scenario_file import ConfigError
from common.wire import encode
from runtime.bad_input import bad_input
from runtime.transport import StreamClass, add_zenoh_arguments, declare_publisher, open_session, zenoh_config

REPEATS, SPACING_S = 10, 0.05


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-estop``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 when the command was sent, 2 for bad input or a session that cannot be opened.
    """
    parser = argparse.ArgumentParser(prog="teleop-estop", description=__doc__.splitlines()[0])
    parser.add_argument("action", choices=("engage", "rearm"), help="engage the stop, or re-arm (release) it")
    parser.add_argument("--pair", default="default", metavar="ID", help="the pair (default: default)")
    parser.add_argument("--reason", default="", help="a note carried with the command and logged")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    try:
        session = open_session(zenoh_config(args))
    except (ConfigError, ConnectionError) as error:
        return bad_input("teleop-estop", str(error))
    with session:
        publisher = declare_publisher(session, key(args.pair, EMERGENCY_STOP), StreamClass.SAFETY)
        for seq in range(REPEATS):
            now = time.monotonic_ns()
            publisher.put(encode(EmergencyStop(seq=seq, mono_ns=now, wall_ns=time.time_ns(),
                                               engaged=args.action == "engage", reason=args.reason)))
            time.sleep(SPACING_S)
    print(f"teleop-estop: {args.action} sent to pair {args.pair}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
