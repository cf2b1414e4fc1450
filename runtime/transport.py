"""Zenoh sessions for the stations: command-line flags, configuration, and the QoS of each stream.

Flags follow zenoh's own examples: ``--mode``, ``-e/--connect``, ``-l/--listen``, ``-c/--zenoh-config``
(a JSON5 file, applied first, so that the flags override it; read by :mod:`runtime.zenoh_file`). They
are read into a :class:`ZenohOptions` at the edge, by :func:`zenoh_options`, and everything past it takes
that. Multicast scouting and gossip are off unless asked for: on a shared network they make unrelated
pairs find each other.

QoS, chosen per stream:

- control streams (``master/state``, ``slave/feedback``): priority ``REAL_TIME``, congestion control
  ``DROP``, ``express``. They are latest-value streams: a sample that cannot be sent now is worth less
  than the next one, a tick must never block on a full queue, and batching would add latency.
- the emergency stop: ``REAL_TIME``, ``BLOCK``, ``express``: it must not be dropped.
- clock pings and pongs: ``REAL_TIME``, ``DROP``, ``express``: queueing would bias the offset estimate.
- status and ground truth: ``DATA``, ``DROP``, batched: they must never delay the control streams.

Priorities need zenoh's QoS transport, which is on by default. ``--lowlatency`` switches to zenoh's
low-latency transport (15-25 % less latency on these machines) at the price of the priorities; both
ends of a link must then use it.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import random
import socket
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import Enum

import zenoh

from common.messages import Message, wire_encoding
from runtime.endpoint import connect_endpoint_problem
from runtime.zenoh_file import ZenohConfigError, check_file_endpoints, read_config_file, zenoh_reason


class StreamClass(Enum):
    """The QoS classes of the streams (see the module docstring)."""

    CONTROL = "control"
    SAFETY = "safety"
    CLOCK = "clock"
    BULK = "bulk"


@dataclass(frozen=True)
class _Qos:
    priority: zenoh.Priority
    congestion_control: zenoh.CongestionControl
    express: bool


_QOS = {
    StreamClass.CONTROL: _Qos(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True),
    StreamClass.SAFETY: _Qos(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.BLOCK, True),
    StreamClass.CLOCK: _Qos(zenoh.Priority.REAL_TIME, zenoh.CongestionControl.DROP, True),
    StreamClass.BULK: _Qos(zenoh.Priority.DATA, zenoh.CongestionControl.DROP, False),
}


#: The ports :func:`free_loopback_port` has handed out in this process.
_HANDED_OUT: set[int] = set()


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on at the moment of the call.

    Never the same port twice in one process: callers ask for several before binding any (the runner's
    three, a test's listeners), and the kernel may offer a probed port again as soon as the probe closes.

    The port is drawn below the kernel's range of ephemeral ports where there is room (Linux:
    ``ip_local_port_range``): a port from that range can be taken, between the probe and the listener's
    bind, as the local end of any process's outgoing connection, and zenoh's peers open many (a fault
    suite run on CI lost its link emulator to this).

    Returns
    -------
    int
        The port; another process could still take it before it is used, which the callers survive by
        failing with a clear "address in use" error.
    """
    low = _ephemeral_low()
    while True:
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", random.randrange(_LISTENER_LOW, low) if low > _LISTENER_LOW else 0))
            except OSError:
                continue  # taken: draw again
            port = probe.getsockname()[1]
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port


#: The lowest port drawn for listeners (below it: the registered ports of well-known services).
_LISTENER_LOW = 20000


def _ephemeral_low() -> int:
    """The first port of the kernel's ephemeral range (0 where it cannot be read: draw from the kernel's)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range", encoding="ascii") as ranges:
            return int(ranges.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


def add_zenoh_arguments(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    """Add zenoh's usual flags to a command's parser.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The command's parser.
    default_mode : str
        ``peer``, ``client`` or ``router``.
    """
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", choices=("peer", "client", "router"), default=default_mode,
                       help=f"zenoh session mode (default {default_mode})")
    group.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT",
                       help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("-c", "--zenoh-config", metavar="FILE",
                       help="a zenoh JSON5 configuration file, applied before the flags")
    scouting = group.add_mutually_exclusive_group()
    scouting.add_argument("--no-multicast-scouting", dest="multicast_scouting", action="store_false",
                          help="disable multicast scouting (the default; accepted as in zenoh's examples)")
    scouting.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_true",
                          help="enable multicast scouting and gossip (off by default)")
    group.add_argument("--lowlatency", action="store_true",
                       help="use zenoh's low-latency transport (no priorities; both ends must use it)")
    parser.set_defaults(multicast_scouting=False)


@dataclass(frozen=True)
class ZenohOptions:
    """How to configure a zenoh session: the flags of :func:`add_zenoh_arguments`, typed.

    Parameters
    ----------
    mode : str
        ``peer``, ``client`` or ``router``.
    connect, listen : tuple of str
        Endpoints to connect to and to listen on, e.g. ``tcp/127.0.0.1:7447``; empty: the file's.
    config_file : str or None
        A zenoh JSON5 configuration applied before the rest, or None.
    multicast_scouting : bool
        Multicast scouting and gossip on.
    lowlatency : bool
        zenoh's low-latency transport (no priorities; both ends must use it).
    """

    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    lowlatency: bool = False


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The zenoh options of a parsed command line.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed by a parser that :func:`add_zenoh_arguments` extended.

    Returns
    -------
    ZenohOptions
        The options.
    """
    return ZenohOptions(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                        config_file=args.zenoh_config or None,
                        multicast_scouting=bool(args.multicast_scouting), lowlatency=bool(args.lowlatency))


def number_in(low: float, high: float, unit: str) -> Callable[[str], float]:
    """An argparse ``type`` accepting a finite number from ``low`` to ``high`` (inclusive).

    ``float()`` alone lets ``nan`` and ``inf`` through, which the stations then turn into ticks or
    nanoseconds (a ValueError or an OverflowError long after the command line was read).

    Parameters
    ----------
    low, high : float
        The allowed range.
    unit : str
        The value's unit, for the message (e.g. ``"s"``).

    Returns
    -------
    callable
        Parses one argument; raises :class:`argparse.ArgumentTypeError` naming the value and the range,
        which argparse prints after the option's name with exit code 2.
    """
    def number(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        # NaN fails both comparisons, infinities one of them.
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text} is outside the allowed range {low:.15g} to {high:.15g} "
                                             f"{unit}")
        return value

    return number


def check_connect_endpoints(endpoints: Sequence[str]) -> None:
    """Refuse ``-e/--connect`` endpoints that zenoh could never connect to.

    Parameters
    ----------
    endpoints : sequence of str
        The ``--connect`` values.

    Raises
    ------
    ZenohConfigError
        For the first endpoint with a problem (see :func:`runtime.endpoint.connect_endpoint_problem`),
        naming the option, the endpoint and the reason.
    """
    for endpoint in endpoints:
        problem = connect_endpoint_problem(endpoint)
        if problem is not None:
            raise ZenohConfigError(f"--connect {endpoint}", "", problem)


#: Batches each transmission queue of a link holds (zenoh's default is 2). Express messages, as the
#: control streams are, take a batch each; when a loaded machine keeps zenoh's sending thread off the
#: CPU for more than two messages' time plus ``wait_before_drop`` (1 ms), a third is dropped before it
#: leaves the station. Sixteen ride through 16 ms of starvation, for 2 MiB of buffers per link at most
#: (16 batches of 64 KiB in each of the two queues, allocated lazily).
TX_QUEUE_BATCHES = 16
_TX_QUEUE_KEY = "transport/link/tx/queue/size"
#: The priorities the stations publish with (:data:`_QOS`).
_TX_QUEUES = ("real_time", "data")


def deepen_tx_queues(config: zenoh.Config) -> None:
    """Give the queues the stations publish through :data:`TX_QUEUE_BATCHES` batches.

    A size that a configuration file set to something other than zenoh's default is left alone.

    Parameters
    ----------
    config : zenoh.Config
        The configuration, changed in place.
    """
    default = json.loads(zenoh.Config().get_json(_TX_QUEUE_KEY))
    for queue in _TX_QUEUES:
        key = f"{_TX_QUEUE_KEY}/{queue}"
        if json.loads(config.get_json(key)) == default[queue]:
            config.insert_json5(key, str(TX_QUEUE_BATCHES))


def peer_config(listen: Sequence[str] = (), connect: Sequence[str] = ()) -> zenoh.Config:
    """A peer session on given endpoints, with no scouting.

    How the runner's own processes and the tests' observers and attackers meet the stations.

    Parameters
    ----------
    listen, connect : sequence of str
        Endpoints, e.g. ``tcp/127.0.0.1:7447``.

    Returns
    -------
    zenoh.Config
        Multicast scouting and gossip off, the transmission queues as the stations have them.
    """
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    if listen:
        config.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        config.insert_json5("connect/endpoints", json.dumps(list(connect)))
    deepen_tx_queues(config)
    return config


def _insert(config: zenoh.Config, key: str, value: object, source: str) -> None:
    try:
        config.insert_json5(key, json.dumps(value))
    except zenoh.ZError as error:
        raise ZenohConfigError(source, key, zenoh_reason(error)) from None


def zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """Build the session configuration from the options.

    Parameters
    ----------
    options : ZenohOptions
        From :func:`zenoh_options`.

    Returns
    -------
    zenoh.Config
        The configuration.

    Raises
    ------
    ZenohConfigError
        When the configuration file cannot be read or a value is refused (naming the file and key), or a
        ``--connect`` endpoint, or without ``--connect`` one of the file's, could never be dialled
        (:func:`runtime.endpoint.connect_endpoint_problem`: zenoh would accept it and retry it for ever
        while the process waits for its peer).
    """
    check_connect_endpoints(options.connect)
    if options.config_file:
        config = read_config_file(options.config_file)
        if not options.connect:  # the flags replace the file's endpoints
            check_file_endpoints(config, options.config_file)
    else:
        config = zenoh.Config()
    _insert(config, "mode", options.mode, "--mode")
    if options.connect:
        _insert(config, "connect/endpoints", list(options.connect), "--connect")
    if options.listen:
        _insert(config, "listen/endpoints", list(options.listen), "--listen")
    _insert(config, "scouting/multicast/enabled", options.multicast_scouting, "--multicast-scouting")
    _insert(config, "scouting/gossip/enabled", options.multicast_scouting, "--multicast-scouting")
    if options.lowlatency:
        _insert(config, "transport/unicast/lowlatency", True, "--lowlatency")
        _insert(config, "transport/unicast/qos/enabled", False, "--lowlatency")
    deepen_tx_queues(config)
    return config


def open_session(config: zenoh.Config, config_file: str | None = None) -> zenoh.Session:
    """Open a session, turning zenoh's errors into a readable reason.

    Parameters
    ----------
    config : zenoh.Config
        The configuration.
    config_file : str, optional
        The file the configuration was read from (:attr:`ZenohOptions.config_file`), for the reason.

    Returns
    -------
    zenoh.Session
        The open session; use it as a context manager so that it is closed (an unclosed session keeps
        the process from exiting).

    Raises
    ------
    ConnectionError
        When zenoh cannot open the session (a busy port, no router for a client, a bad endpoint); the
        reason names the configuration file when there is one.
    """
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        reason = zenoh_reason(error)
        if config_file is not None:
            reason += f" (configuration from {config_file} and the command line)"
        raise ConnectionError(reason) from None


#: How long a command waits for zenoh to close its session before it exits without it.
CLOSE_TIMEOUT_S = 5.0


def close_session(session: zenoh.Session, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
    """Close a session, waiting at most ``timeout_s`` for zenoh to do it.

    Zenoh's close waits for its links to say goodbye, and has been seen to hang (a peer stalled, a lossy
    link). A command that has already saved what it holds should not hang with it: given False, it exits
    at once with :func:`os._exit`, since a session that is still open keeps the interpreter from exiting.

    Parameters
    ----------
    session : zenoh.Session
        The session.
    timeout_s : float
        The longest wait, in seconds.

    Returns
    -------
    bool
        Whether the session closed within ``timeout_s`` (a close that failed has ended too: True).
    """
    closer = threading.Thread(target=_close_quietly, args=(session,), name="zenoh-close", daemon=True)
    closer.start()
    closer.join(timeout_s)
    return not closer.is_alive()


def _close_quietly(session: zenoh.Session) -> None:
    """Close the session; an error in the close of a session already done with changes nothing."""
    with contextlib.suppress(zenoh.ZError):
        session.close()


def declare_publisher(session: zenoh.Session, key: str, stream: StreamClass,
                      kind: type[Message]) -> zenoh.Publisher:
    """A publisher with the QoS of its stream class, whose samples declare their encoding.

    Parameters
    ----------
    session : zenoh.Session
        The session.
    key : str
        The key expression.
    stream : StreamClass
        The stream's class.
    kind : type
        The message struct it carries: every sample declares MessagePack with its name
        (:func:`common.messages.wire_encoding`), so that any zenoh tool can tell what it holds.

    Returns
    -------
    zenoh.Publisher
        The publisher.
    """
    qos = _QOS[stream]
    return session.declare_publisher(
        key, encoding=zenoh.Encoding(wire_encoding(kind)), priority=qos.priority,
        congestion_control=qos.congestion_control, express=qos.express,
    )
