"""``teleop-estop``: engage or re-arm the emergency stop of a master-slave pair, and wait for both to confirm.

The command is a query on ``teleop/<pair>/estop``. Every station that receives it holds (or releases) its
safe state and answers with its role, epoch and state; a station passes the command on to its peer and
forwards the peer's answer, so that it reaches both stations even where the e-stop can reach only one
(the two-host setup of docs/commands.md, with the e-stop connected to the slave). The command is sent
only once the session is connected to a zenoh peer or router, and repeated until every station expected
(``--expect``, default both) has answered or ``--timeout`` has passed. Exit 0 only when every expected
station acknowledged; 1 otherwise, naming who did and who did not (a mistyped pair is a pair with no
station on it); 2 for bad input or a session that cannot be opened.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import zenoh

from common.messages import EMERGENCY_STOP, EmergencyStop, EmergencyStopAck, envelope, key
from common.wire import WireDecoder, encode
from runtime.bad_input import bad_input, help_from_docstring
from runtime.emergency_stop import COMMAND_ENCODING
from runtime.exit_codes import EXIT_FAILED, EXIT_OK
from runtime.pair import PAIR_HELP, pair_id
from runtime.transport import (
    ZenohConfigError,
    add_zenoh_arguments,
    number_in,
    open_session,
    zenoh_config,
    zenoh_options,
)

#: How long to wait for a peer or router and for the answers by default, and at most.
DEFAULT_TIMEOUT_S, MAX_TIMEOUT_S = 2.0, 60.0
#: How often the session's connections are looked at while waiting.
POLL_S = 0.02
#: How long one query waits for answers before the command is sent again to whoever has not answered.
QUERY_S = 0.5
STATIONS = ("master", "slave")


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


def stations(text: str) -> tuple[str, ...]:
    """Parse ``--expect``: a comma-separated subset of master and slave.

    Parameters
    ----------
    text : str
        E.g. ``"master,slave"``.

    Returns
    -------
    tuple of str
        The stations, in the order of :data:`STATIONS`.
    """
    names = [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in names if name not in STATIONS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"{text!r}: must name master, slave or both, comma-separated "
                                         f"(unknown: {', '.join(unknown) or 'none given'})")
    return tuple(name for name in STATIONS if name in names)


def command_acknowledgements(session: zenoh.Session, pair: str, command: EmergencyStop,
                             expected: tuple[str, ...], deadline: float) -> dict[str, EmergencyStopAck]:
    """Send the command until every expected station has answered it, or the deadline.

    Parameters
    ----------
    session : zenoh.Session
        A connected session.
    pair : str
        The pair.
    command : EmergencyStop
        The command; a station answers it once per query (engaging twice is engaging).
    expected : tuple of str
        The stations that must answer.
    deadline : float
        A ``time.monotonic()`` instant.

    Returns
    -------
    dict of str to EmergencyStopAck
        The answer of each station that answered, by role.
    """
    decoder = WireDecoder(EmergencyStopAck)
    acks: dict[str, EmergencyStopAck] = {}
    payload = encode(command)
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0 or all(name in acks for name in expected):
            return acks
        replies = session.get(key(pair, EMERGENCY_STOP), payload=payload, encoding=COMMAND_ENCODING,
                              target=zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=min(QUERY_S, remaining))
        for reply in replies:
            ack = decoder.decode(reply.ok.payload.to_bytes()) if reply.ok is not None else None
            if isinstance(ack, EmergencyStopAck) and (ack.command_epoch, ack.command_seq) == (
                    command.epoch, command.seq) and ack.station in STATIONS:
                acks[ack.station] = ack
        if not all(name in acks for name in expected):
            time.sleep(POLL_S)  # a station just discovered may not have declared its queryable to us yet


def _describe(ack: EmergencyStopAck) -> str:
    return f"{ack.station} (epoch {ack.epoch}, now {ack.state})"


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-estop``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 when every expected station acknowledged the command, 1 when one did not (or no peer or router
        could be reached: nothing was sent), 2 for bad input or a session that cannot be opened.
    """
    description, epilog = help_from_docstring(__doc__)
    parser = argparse.ArgumentParser(prog="teleop-estop", description=description, epilog=epilog)
    parser.add_argument("action", choices=("engage", "rearm"), help="engage the stop, or re-arm (release) it")
    parser.add_argument("--pair", type=pair_id, default="default", metavar="ID", help=PAIR_HELP)
    parser.add_argument("--reason", default="", help="a note carried with the command and logged")
    parser.add_argument("--expect", type=stations, default=STATIONS, metavar="STATIONS",
                        help="the stations that must acknowledge, comma-separated (default master,slave)")
    parser.add_argument("--timeout", type=number_in(0.0, MAX_TIMEOUT_S, "s"), default=DEFAULT_TIMEOUT_S,
                        metavar="S",
                        help=f"wait up to S seconds (0 to {MAX_TIMEOUT_S:g}) for a connection to a zenoh "
                             "peer or router and for the stations' acknowledgements; with no connection, "
                             f"nothing is sent (default {DEFAULT_TIMEOUT_S:g})")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    options = zenoh_options(args)
    try:
        session = open_session(zenoh_config(options), options.config_file)
    except (ZenohConfigError, ConnectionError) as error:
        return bad_input("teleop-estop", str(error))
    start = time.monotonic()
    with session:
        if not wait_for_connection(session, args.timeout):
            where = ", ".join(args.connect) or "the configured endpoints"
            print(f"teleop-estop: error: could not reach any zenoh peer or router ({where}) within "
                  f"{args.timeout:g} s: the {args.action} was NOT sent to pair {args.pair}", file=sys.stderr)
            return EXIT_FAILED
        command = EmergencyStop(**envelope(0, time.monotonic_ns(), time.time_ns(), os.urandom(8).hex()),
                                engaged=args.action == "engage", reason=args.reason)
        acks = command_acknowledgements(session, args.pair, command, args.expect, start + args.timeout)
    missing = [name for name in args.expect if name not in acks]
    answered = [_describe(acks[name]) for name in STATIONS if name in acks]
    if not missing:
        print(f"teleop-estop: {args.action} acknowledged by {' and '.join(answered)} of pair {args.pair}",
              file=sys.stderr)
        return EXIT_OK
    if not acks:
        print(f"teleop-estop: error: no station of pair {args.pair} acknowledged the {args.action} within "
              f"{args.timeout:g} s (expected {', '.join(args.expect)}): no station runs under that pair, or "
              "none can be reached from here", file=sys.stderr)
    else:
        print(f"teleop-estop: error: the {args.action} was acknowledged by {' and '.join(answered)} but "
              f"NOT by the {' and '.join(missing)} of pair {args.pair} within {args.timeout:g} s",
              file=sys.stderr)
    return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
