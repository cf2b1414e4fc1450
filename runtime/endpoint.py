"""The ``PROTOCOL/HOST:PORT`` form of a zenoh endpoint, parsed without zenoh, and whether it can be dialled.

Two commands read endpoints before any session exists: every station-like command refuses a connect
endpoint that could never be dialled (:func:`connect_endpoint_problem`), and the secure profile puts an
endpoint's host into a certificate (:func:`runtime.secure_profile.certificates.endpoint_host`). Both
need the same syntax: a port from 1 to 65535, an IPv6 address in brackets and only then, and a name of
digits and dots read as an IPv4 address (the C resolver would take ``1.2.3`` for 1.2.0.3, and zenoh's
parser would not resolve it at all). The secure profile runs without zenoh installed, hence this module.
"""

from __future__ import annotations

import ipaddress
import re
import socket
from dataclasses import dataclass


@dataclass(frozen=True)
class HostPort:
    """A parsed ``PROTOCOL/HOST:PORT`` endpoint; ``host`` is without the brackets of an IPv6 address."""

    protocol: str
    host: str
    port: int
    #: Whether the host is an IP address literal (no name to resolve).
    literal: bool


def parse_host_port(endpoint: str) -> HostPort | str:
    """The parts of a ``PROTOCOL/HOST:PORT`` endpoint (anything after ``?`` or ``#`` ignored), or why not.

    Parameters
    ----------
    endpoint : str
        E.g. ``tcp/192.0.2.10:7447``, ``tcp/[::1]:7447``, ``tls/slave.lab:7447?iface=eth0``.

    Returns
    -------
    HostPort or str
        The parts, or the reason the endpoint is not of this form, in words.
    """
    protocol, slash, rest = endpoint.partition("/")
    if not slash or not protocol:
        return "expected PROTOCOL/ADDRESS, e.g. tcp/192.0.2.10:7447"
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, colon, port = address.rpartition(":")
    if not colon or not re.fullmatch(r"[0-9]{1,5}", port) or not 1 <= int(port) <= 65535:
        return f"{address!r} needs a port from 1 to 65535, as in {protocol}/HOST:PORT"
    if not host:
        return f"{address!r} has no host"
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            return f"{host} is not an IPv6 address"
        return HostPort(protocol, host[1:-1], int(port), literal=True)
    if ":" in host:
        return f"an IPv6 address must be in brackets, as in {protocol}/[{host}]:{port}"
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return f"{host!r} is not an IPv4 address (four numbers from 0 to 255, without leading zeros)"
        return HostPort(protocol, host, int(port), literal=True)
    return HostPort(protocol, host, int(port), literal=False)


#: Protocols whose endpoint address is ``HOST:PORT`` (the others, e.g. ``unixsock-stream/PATH``, are
#: left to zenoh).
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})


def connect_endpoint_problem(endpoint: str) -> str | None:
    """Why zenoh could never connect to an endpoint, or None when it might.

    zenoh accepts an endpoint it cannot dial (``tcp/999.1.1.1:1``, a host that does not resolve, a port
    above 65535) and retries it forever, so that a station waits for its peer without saying why.

    Parameters
    ----------
    endpoint : str
        E.g. ``tcp/192.0.2.10:7447``, ``tcp/[::1]:7447``, ``tls/slave.lab:7447?iface=eth0``.

    Returns
    -------
    str or None
        The reason, in words; None for an address that parses and whose host resolves (or whose
        protocol zenoh alone understands).
    """
    protocol, slash, _ = endpoint.partition("/")
    if slash and protocol and protocol not in _HOST_PORT_PROTOCOLS:
        return None
    parsed = parse_host_port(endpoint)
    if isinstance(parsed, str):
        return parsed
    if parsed.literal:
        return None
    host = parsed.host
    try:
        socket.getaddrinfo(host, parsed.port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        if error.errno == socket.EAI_AGAIN:
            return None  # the resolver could not answer now: zenoh retries, as for a peer not yet up
        return f"host {host!r} does not resolve ({error.strerror or error})"
    except OSError as error:
        return f"host {host!r} does not resolve ({error.strerror or error})"
    except ValueError as error:  # a NUL in the name; idna's UnicodeError for a label over 63 characters
        return f"{host!r} is not a host name ({error})"
    return None
