"""``teleop-estop``: engage or re-arm the emergency stop of a master-slave pair.

The command is published with the safety QoS (real-time priority, never dropped) several times over
half a second, so that it reaches stations that are just discovering the publisher. It is sent only
once the session is connected to at least one zenoh peer or router (waiting up to ``--timeout``): an
e-stop that reached no one must not say it was sent.
"""

from __future__ import annotations

import argparse
import sys
import time

import zenoh

from common.messages import EMERGENCY_STOP, EmergencyStop, key
from common.wire import encode
from runtime.bad_input import bad_input, help_from_docstring
from runtime.exit_codes import EXIT_FAILED, EXIT_OK
from runtime.pair import PAIR_HELP, pair_id
from runtime.transport import (
    StreamClass,
    ZenohConfigError,
    add_zenoh_arguments,
    declare_publisher,
    number_in,
    open_session,
    zenoh_config,
    zenoh_options,
)

REPEATS, SPACING_S = 10, 0.05
#: How long to wait for a peer or router by default, and at most.
DEFAULT_TIMEOUT_S, MAX_TIMEOUT_S = 2.0, 60.0
#: How often the session's connections are looked at while waiting.
POLL_S = 0.02


def wait_for_connection(session: zenoh.Session, timeout_s: float) -> int:
    """Wait until the session is connected to a zenoh peer or router.

    Parameters
    ----------
    session : zenoh.Session
        The open session.
    timeout_s : float
        The longest wait; 0 looks once.

    Returns
    -------
    int
        How many peers and routers it is connected to; 0 if none within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        connected = len(list(session.info.peers_zid())) + len(list(session.info.routers_zid()))
        if connected or time.monotonic() >= deadline:
            return connected
        time.sleep(POLL_S)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-estop``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 when the command was sent, 1 when no peer or router could be reached within --timeout (nothing
        was sent), 2 for bad input or a session that cannot be opened.
    """
    description, epilog = help_from_docstring(__doc__)
    parser = argparse.ArgumentParser(prog="teleop-estop", description=description, epilog=epilog)
    parser.add_argument("action", choices=("engage", "rearm"), help="engage the stop, or re-arm (release) it")
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    parser.add_argument("--reason", default="", help="a note carried with the command and logged")
    parser.add_argument("--timeout", type=number_in(0.0, MAX_TIMEOUT_S, "s"), default=DEFAULT_TIMEOUT_S,
                        metavar="S",
                        help=f"wait up to S seconds (0 to {MAX_TIMEOUT_S:g}) for a connection to a zenoh "
                             "peer or router; with none, nothing is sent and the exit code is 1 "
                             f"(default {DEFAULT_TIMEOUT_S:g})")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    options = zenoh_options(args)
    try:
        session = open_session(zenoh_config(options), options.config_file)
    except (ZenohConfigError, ConnectionError) as error:
        return bad_input("teleop-estop", str(error))
    with session:
        connected = wait_for_connection(session, args.timeout)
        if not connected:
            where = ", ".join(options.connect) or "the configured endpoints"
            print(f"teleop-estop: error: could not reach any zenoh peer or router ({where}) within "
                  f"{args.timeout:g} s: the {args.action} was NOT sent to pair {args.pair}", file=sys.stderr)
            return EXIT_FAILED
        publisher = declare_publisher(session, key(args.pair, EMERGENCY_STOP), StreamClass.SAFETY)
        for seq in range(REPEATS):
            now = time.monotonic_ns()
            publisher.put(encode(EmergencyStop(seq=seq, mono_ns=now, wall_ns=time.time_ns(),
                                               engaged=args.action == "engage", reason=args.reason)))
            time.sleep(SPACING_S)
    print(f"teleop-estop: {args.action} sent to pair {args.pair} ({connected} zenoh "
          f"{'peer or router' if connected == 1 else 'peers or routers'} connected)", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
