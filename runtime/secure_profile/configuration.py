"""The zenoh configuration file of each role: mutual TLS, user/password, and its access control."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.secure_profile.access_control import access_control
from runtime.secure_profile.topology import Identity, Topology

DICTIONARY_FILE = "users.txt"
CA_FILE = "ca.pem"


def session_config(
    listen: Sequence[str],
    connect: Sequence[str],
    ca: Path,
    certificate: Path | None,
    private_key: Path | None,
    user: str | None = None,
    password: str | None = None,
    dictionary: Path | None = None,
    acl: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """A zenoh peer configuration over mutual TLS (the building block of every role's file).

    Parameters
    ----------
    listen, connect : sequence of str
        ``tls/`` endpoints to bind and to dial.
    ca : Path
        The CA that signs every legitimate certificate.
    certificate, private_key : Path or None
        This session's certificate and key (None: none, as an unauthenticated peer would).
    user, password : str, optional
        Credentials presented to listeners.
    dictionary : Path, optional
        The ``user:password`` file a listener checks connectors against.
    acl : dict, optional
        The ``access_control`` section (None: no access control).

    Returns
    -------
    dict
        The configuration, ready for ``json.dumps``.
    """
    tls: dict[str, Any] = {"root_ca_certificate": str(ca), "enable_mtls": True,
                           "verify_name_on_connect": True, "close_link_on_expiration": True}
    if certificate is not None and private_key is not None:
        if listen:
            tls |= {"listen_certificate": str(certificate), "listen_private_key": str(private_key)}
        if connect:
            tls |= {"connect_certificate": str(certificate), "connect_private_key": str(private_key)}
    usrpwd: dict[str, Any] = {}
    if user is not None and password is not None:
        usrpwd |= {"user": user, "password": password}
    if dictionary is not None:
        usrpwd["dictionary_file"] = str(dictionary)
    return {
        "mode": "peer",
        # An empty list matters: a peer otherwise listens on tcp/[::]:0, which "protocols" refuses.
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "adminspace": {"enabled": False},
        "transport": {"link": {"protocols": ["tls"], "tls": tls}, "auth": {"usrpwd": usrpwd}},
        "access_control": acl if acl is not None else {"enabled": False},
    }


def role_config(
    pair: str, role: str, topology: Topology, identities: dict[str, Identity], install_dir: Path
) -> dict[str, Any]:
    """One role's complete configuration, with the file paths it will have on its host.

    Parameters
    ----------
    pair : str
        The pair.
    role : str
        The role.
    topology : Topology
        Who listens where.
    identities : dict
        Every role's identity.
    install_dir : Path
        Where the role's files are on its host.

    Returns
    -------
    dict
        The configuration.
    """
    listen = topology.listen(role)
    connect = [topology.endpoint(listener) for connector, listener in topology.connections()
               if connector == role]
    me = identities[role]
    return session_config(
        listen, [e for e in connect if e], install_dir / CA_FILE, install_dir / f"{role}.pem",
        install_dir / f"{role}.key",
        user=me.user if connect else None, password=me.password if connect else None,
        dictionary=install_dir / DICTIONARY_FILE if listen else None,
        acl=access_control(pair, role, topology, identities),
    )


def dictionary_lines(role: str, topology: Topology, identities: dict[str, Identity]) -> list[str]:
    """The ``user:password`` lines of a listening role's dictionary: only the roles that connect to it.

    Parameters
    ----------
    role : str
        The listening role.
    topology : Topology
        Who listens where.
    identities : dict
        Every role's identity.

    Returns
    -------
    list of str
        One line per admitted user.
    """
    return [f"{identities[c].user}:{identities[c].password}" for c, listener in topology.connections()
            if listener == role]

