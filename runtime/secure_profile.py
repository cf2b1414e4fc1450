"""The ``secure`` profile: zenoh configuration files with mutual TLS, user/password and access control.

``teleop-secure-profile --pair ID --out DIR --slave-endpoint tls/HOST:PORT [...]`` writes one
directory per role (``master``, ``slave``, ``estop``, ``recorder``), each holding what that role's host
needs: its zenoh JSON5 configuration (run the role with ``-c FILE``), the CA certificate, the role's
certificate and private key, and, for a listening role, the user/password dictionary. With
``--make-test-certificates`` it first makes a throw-away CA and certificates (see docs/secure_profile.md
for real deployments).

Topology: the slave listens; the master connects to it and, when ``--master-endpoint`` is given, also
listens, so that the e-stop operator and the recorder (which connect to every station: zenoh peers do not
forward for each other) reach it too.

How zenoh enforces each layer (checked against eclipse-zenoh 1.10):

- TLS with ``enable_mtls``: a listener refuses a connection without a client certificate signed by
  ``root_ca_certificate``; a connector refuses a server certificate from another CA and, with
  ``verify_name_on_connect``, one whose subject alternative names do not contain the host it dialled.
  ``transport/link/protocols = ["tls"]`` keeps every other protocol out, in both directions.
- user/password (``transport/auth/usrpwd``) is one-way: the connecting side proves ``user``/``password``
  to the listening side, which looks them up in its ``dictionary_file``; a connector without
  credentials, or with a wrong password, gets no session. The listener proves nothing this way (its
  certificate is what authenticates it).
- access control is evaluated by each session on its own links, per remote: ``ingress`` filters what
  a remote sends to it, ``egress`` what it sends to a remote. A remote is matched against ``subjects``
  by what the local session learnt while authenticating it: on a listening side, the remote's username
  and its client certificate's common name; on a connecting side only the listener's certificate common
  name (a listener never presents a username). Lists inside a subject are alternatives; different lists
  must all match; an absent list matches anything. ``default_permission`` ``deny`` applies to every
  message no rule allows, in both flows, so a remote that matches no subject gets and gives nothing.
  Priority: explicit deny > explicit allow > default. Rules match a message whose key lies inside one of
  the rule's key expressions (a subscription to a superset of a rule's key does not match it).

The profile therefore enforces the ACL on both sides of every link, default deny: each session accepts
from a remote only the streams that remote's role may publish and that it subscribes to (ingress ``put``),
and sends a remote only the streams it publishes and that role may read (egress ``put``). The listening
slave's ingress rules are what protect the robot: they hold even against a remote that ignores the
subscription declarations it is (not) sent.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import re
import secrets
import shutil
import sys
import unicodedata
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.messages import (
    EMERGENCY_STOP,
    MASTER_STATE,
    MASTER_STATUS,
    SLAVE_FEEDBACK,
    SLAVE_STATUS,
    SLAVE_TRUTH,
    clock_key,
)
from runtime.bad_input import bad_input
from runtime.endpoint import parse_host_port
from runtime.exit_codes import EXIT_OK
from runtime.pair import PAIR_HELP, PairIdError, pair_id

ROLES = ("master", "slave", "estop", "recorder")
LISTENING_ROLES = ("slave", "master")

#: What each role publishes and subscribes to, as stream names under ``teleop/<pair>/``.
PUBLISHES: dict[str, tuple[str, ...]] = {
    "master": (MASTER_STATE, MASTER_STATUS, clock_key("master", "*"), EMERGENCY_STOP),
    "slave": (SLAVE_FEEDBACK, SLAVE_TRUTH, SLAVE_STATUS, clock_key("slave", "*")),
    "estop": (EMERGENCY_STOP,),
    "recorder": (),
}
SUBSCRIBES: dict[str, tuple[str, ...]] = {
    "master": (SLAVE_FEEDBACK, clock_key("slave", "*"), EMERGENCY_STOP),
    "slave": (MASTER_STATE, clock_key("master", "*"), EMERGENCY_STOP),
    "estop": (),
    # The recorder declares one subscriber on the whole pair.
    "recorder": ("**",),
}

DICTIONARY_FILE = "users.txt"
CA_FILE = "ca.pem"
_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOST_NAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*\.?")
_SECRET_MODE = 0o600
_PUBLIC_MODE = 0o644

PROG = "teleop-secure-profile"
#: Longest validity of test certificates: ten years, far beyond any trial (and X.509's year 9999).
MAX_TEST_DAYS = 3650.0


class ProfileError(ValueError):
    """A profile that cannot be generated (bad input, or certificates that would not work)."""


@dataclass(frozen=True)
class Identity:
    """One role's credentials.

    Parameters
    ----------
    role : str
        One of :data:`ROLES`.
    user : str
        Its zenoh user name.
    password : str
        Its password.
    certificate : Path
        Its certificate (PEM, on this machine), signed by the pair's CA.
    private_key : Path
        The certificate's private key (PEM, on this machine).
    common_name : str
        The certificate's subject common name, which the ACL matches.
    """

    role: str
    user: str
    password: str
    certificate: Path
    private_key: Path
    common_name: str


@dataclass(frozen=True)
class Topology:
    """Where the listening stations are reached and what they bind.

    Parameters
    ----------
    slave_endpoint : str
        How the others reach the slave, e.g. ``tls/192.0.2.10:7447``; its host must be in the slave
        certificate's subject alternative names.
    slave_listen : str
        What the slave binds, e.g. ``tls/0.0.0.0:7447``.
    master_endpoint : str or None
        How the e-stop operator and the recorder reach the master; None: the master does not listen.
    master_listen : str or None
        What the master binds.
    """

    slave_endpoint: str
    slave_listen: str
    master_endpoint: str | None = None
    master_listen: str | None = None

    def listen(self, role: str) -> list[str]:
        """The endpoints a role binds.

        Parameters
        ----------
        role : str
            The role.

        Returns
        -------
        list of str
            Empty for a role that only connects.
        """
        if role == "slave":
            return [self.slave_listen]
        if role == "master" and self.master_listen:
            return [self.master_listen]
        return []

    def endpoint(self, role: str) -> str | None:
        """How the others reach a role.

        Parameters
        ----------
        role : str
            The role.

        Returns
        -------
        str or None
            The endpoint they dial; None for a role that does not listen.
        """
        return {"slave": self.slave_endpoint, "master": self.master_endpoint}.get(role)

    def connections(self) -> list[tuple[str, str]]:
        """Every link of the pair.

        Returns
        -------
        list of tuple
            (connecting role, listening role) pairs.
        """
        links = [("master", "slave"), ("estop", "slave"), ("recorder", "slave")]
        if self.master_endpoint:
            links += [("estop", "master"), ("recorder", "master")]
        return links


def key_expr(pair: str, stream: str) -> str:
    """The key expression of a stream of a pair (``**`` for all of them).

    Parameters
    ----------
    pair : str
        The pair.
    stream : str
        A stream name under ``teleop/<pair>/``, possibly with wildcards.

    Returns
    -------
    str
        ``teleop/<pair>/<stream>``.
    """
    return f"teleop/{pair}/{stream}"


def _readable_by(published: Iterable[str], subscribed: Sequence[str]) -> list[str]:
    # Stream names are written the same way on both sides (clock/* included), so exact comparison is
    # enough; "**" reads everything.
    return list(published) if "**" in subscribed else [s for s in published if s in subscribed]


def access_control(
    pair: str, role: str, topology: Topology, identities: dict[str, Identity]
) -> dict[str, Any]:
    """The ``access_control`` section of one role's configuration.

    Parameters
    ----------
    pair : str
        The pair.
    role : str
        The local role.
    topology : Topology
        Who listens where.
    identities : dict
        Every role's identity.

    Returns
    -------
    dict
        Default deny, and for every remote role this one exchanges data with: a subject (its username
        and certificate common name when it connects to us, only the common name when we connect to
        it), and allow rules for the puts and subscriptions it needs, per flow.
    """
    remotes: dict[str, bool] = {}
    for connector, listener in topology.connections():
        if listener == role:
            remotes[connector] = True
        elif connector == role:
            remotes[listener] = False
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def rule(rule_id: str, message: str, flow: str, streams: Sequence[str]) -> str | None:
        if not streams:
            return None
        rules.append({"id": rule_id, "messages": [message], "flows": [flow], "permission": "allow",
                      "key_exprs": [key_expr(pair, s) for s in streams]})
        return rule_id

    for remote, connects_to_us in remotes.items():
        subject: dict[str, Any] = {"id": remote, "cert_common_names": [identities[remote].common_name],
                                   "link_protocols": ["tls"]}
        if connects_to_us:
            # Only a connecting remote authenticates with a user name (usrpwd is one-way).
            subject["usernames"] = [identities[remote].user]
        subjects.append(subject)
        ids = [
            rule(f"{remote}-may-publish-to-{role}", "put", "ingress",
                 _readable_by(PUBLISHES[remote], SUBSCRIBES[role])),
            rule(f"{role}-publishes-to-{remote}", "put", "egress",
                 _readable_by(PUBLISHES[role], SUBSCRIBES[remote])),
            rule(f"{remote}-may-subscribe-at-{role}", "declare_subscriber", "ingress", SUBSCRIBES[remote]),
            rule(f"{role}-subscribes-at-{remote}", "declare_subscriber", "egress", SUBSCRIBES[role]),
        ]
        if any(ids):
            policies.append({"id": f"{remote}-at-{role}", "subjects": [remote],
                             "rules": [i for i in ids if i is not None]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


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


# -- certificates ----------------------------------------------------------------------------------


def _crypto() -> Any:
    try:
        import cryptography  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the installation
        raise ProfileError("the 'cryptography' package is needed to read and make certificates "
                           "(pip install cryptography)") from None
    from cryptography import x509

    return x509


def endpoint_host(endpoint: str) -> str:
    """The host of a ``tls/HOST:PORT`` endpoint (brackets of an IPv6 address removed).

    Parameters
    ----------
    endpoint : str
        The endpoint.

    Returns
    -------
    str
        The host.

    Raises
    ------
    ProfileError
        When the endpoint is not a ``tls/`` endpoint with a port from 1 to 65535 and, as host, an IP
        address (IPv6 in brackets) or an ASCII host name.
    """
    parsed = parse_host_port(endpoint)
    if isinstance(parsed, str):
        raise ProfileError(f"{endpoint!r}: {parsed}")
    if parsed.protocol != "tls":
        raise ProfileError(f"{endpoint!r} is not a tls/HOST:PORT endpoint (the profile uses TLS only)")
    # The host goes into a certificate's subject alternative names, which hold ASCII host names only (a
    # Unicode name must be given in its xn-- form).
    if not parsed.literal and not _HOST_NAME.fullmatch(parsed.host):
        raise ProfileError(f"{endpoint!r}: {parsed.host!r} is neither an IP address nor a host name (ASCII "
                           "letters, digits and '-', in dot-separated labels)")
    return parsed.host


def _write(path: Path, data: bytes, mode: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # Create with the final mode, so that a secret is never readable by others, even briefly.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as handle:
        handle.write(data)
    os.chmod(path, mode)


def make_test_certificates(
    directory: Path, pair: str, hosts: dict[str, Sequence[str]], days: float = 7.0, ca_name: str | None = None
) -> Path:
    """A throw-away CA and one certificate per role (ECDSA P-256), for tests and trials only.

    Parameters
    ----------
    directory : Path
        Where to write ``ca.pem``, ``ca.key`` and ``<role>.pem``/``<role>.key``.
    pair : str
        The pair (part of the common names ``teleop-<pair>-<role>``).
    hosts : dict
        Per role, the host names or IP addresses its certificate is valid for (the listening roles need
        the host the others dial).
    days : float
        Validity.
    ca_name : str, optional
        The CA's common name.

    Returns
    -------
    Path
        ``directory``.

    Raises
    ------
    ProfileError
        For a pair id :func:`runtime.pair.pair_id` refuses, or a validity that is not more than 0 and at
        most :data:`MAX_TEST_DAYS` days.
    """
    _check_pair(pair)
    _check_days(days)
    x509 = _crypto()
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    def name(common_name: str) -> Any:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])

    def pem_key(key: Any) -> bytes:
        return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                 serialization.NoEncryption())

    now = datetime.datetime.now(datetime.UTC)
    # Backdated a little: the hosts' clocks need not agree to the second.
    start, end = now - datetime.timedelta(minutes=10), now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_subject = name(ca_name or f"teleop {pair} test CA {secrets.token_hex(4)}")
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_subject).issuer_name(ca_subject)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write(directory / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM), _PUBLIC_MODE)
    _write(directory / "ca.key", pem_key(ca_key), _SECRET_MODE)
    for role in ROLES:
        key = ec.generate_private_key(ec.SECP256R1())
        builder = (
            x509.CertificateBuilder().subject_name(name(f"teleop-{pair}-{role}")).issuer_name(ca_subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            # Every role may end up on either side of a TLS handshake.
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                           critical=False)
        )
        names = []
        for host in hosts.get(role, ()):
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(host)))
            except ValueError:
                names.append(x509.DNSName(host))
        if names:
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        certificate = builder.sign(ca_key, hashes.SHA256())
        _write(directory / f"{role}.pem", certificate.public_bytes(serialization.Encoding.PEM), _PUBLIC_MODE)
        _write(directory / f"{role}.key", pem_key(key), _SECRET_MODE)
    return directory


def _check_certificate(ca_path: Path, cert_path: Path, key_path: Path, dialled_host: str | None) -> str:
    """The common name of a certificate after checking it would work in the profile."""
    x509 = _crypto()
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives import serialization
    from cryptography.x509.oid import NameOID

    try:
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as error:
        raise ProfileError(f"cannot read {cert_path} / {key_path} / {ca_path}: {error}") from None
    try:
        cert.verify_directly_issued_by(ca)
    except (InvalidSignature, ValueError, TypeError) as error:
        raise ProfileError(f"{cert_path} is not signed by the CA {ca_path}: {error}") from None
    der, spki = serialization.Encoding.DER, serialization.PublicFormat.SubjectPublicKeyInfo
    if key.public_key().public_bytes(der, spki) != cert.public_key().public_bytes(der, spki):
        raise ProfileError(f"{key_path} is not the private key of {cert_path}")
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise ProfileError(f"{cert_path} has no subject common name, which the access control matches")
    if dialled_host is not None:
        try:
            sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        except x509.ExtensionNotFound:
            sans = x509.SubjectAlternativeName([])
        valid = {str(ip) for ip in sans.get_values_for_type(x509.IPAddress)}
        valid |= set(sans.get_values_for_type(x509.DNSName))
        try:
            dialled = str(ipaddress.ip_address(dialled_host))
        except ValueError:
            dialled = dialled_host
        if dialled not in valid:
            raise ProfileError(f"{cert_path} is not valid for {dialled_host!r}, the host the others dial "
                               f"(its names: {sorted(valid) or 'none'}), so verify_name_on_connect would "
                               "refuse it")
    return str(names[0].value)


# -- the profile ----------------------------------------------------------------------------------


def load_identities(
    certs: Path, topology: Topology, users: dict[str, str], passwords: dict[str, str]
) -> dict[str, Identity]:
    """Every role's identity, from ``certs/<role>.pem``/``.key`` (checked against ``certs/ca.pem``).

    Parameters
    ----------
    certs : Path
        The directory with ``ca.pem`` and each role's certificate and key.
    topology : Topology
        Who listens where (a listening role's certificate must name the host the others dial).
    users : dict
        User name per role.
    passwords : dict
        Password per role.

    Returns
    -------
    dict
        Identity per role.

    Raises
    ------
    ProfileError
        When a certificate does not chain to the CA, a key does not match, a listener's certificate does
        not name its host, or two roles share a common name or a user name.
    """
    identities: dict[str, Identity] = {}
    for role in ROLES:
        user, password = users[role], passwords[role]
        if not user or ":" in user or any(c in user + password for c in "\r\n") or not password:
            raise ProfileError(f"the {role}'s user name and password must be non-empty, on one line, and "
                               "the user name may not contain ':'")
        endpoint = topology.endpoint(role)
        cert, key = certs / f"{role}.pem", certs / f"{role}.key"
        dialled = endpoint_host(endpoint) if endpoint else None
        common_name = _check_certificate(certs / CA_FILE, cert, key, dialled)
        identities[role] = Identity(role, user, password, cert, key, common_name)
    for field in ("common_name", "user"):
        values = [getattr(i, field) for i in identities.values()]
        if len(set(values)) != len(values):
            raise ProfileError(f"every role needs its own {field.replace('_', ' ')} (the access control "
                               f"tells the roles apart by it): {values}")
    return identities


def _check_pair(pair: str) -> None:
    try:
        pair_id(pair)
    except PairIdError as error:
        raise ProfileError(str(error)) from None


def _check_days(days: float) -> None:
    # NaN fails both comparisons; a negative validity ends before it starts.
    if not 0.0 < days <= MAX_TEST_DAYS:
        raise ProfileError(f"--days {days:g}: the validity of the test certificates must be more than 0 and "
                           f"at most {MAX_TEST_DAYS:g} days")


def write_profile(
    out: Path, pair: str, topology: Topology, identities: dict[str, Identity], ca: Path,
    install_dir: Path | None = None,
) -> dict[str, Path]:
    """Write one bundle per role: ``out/<role>/`` with its configuration, CA, certificate, key, dictionary.

    Parameters
    ----------
    out : Path
        The output directory.
    pair : str
        The pair.
    topology : Topology
        Who listens where.
    identities : dict
        Every role's identity.
    ca : Path
        The CA certificate.
    install_dir : Path, optional
        Where every bundle will be on its host (default: where it is written, made absolute).

    Returns
    -------
    dict
        The configuration file of each role, in ``out``.
    """
    _check_pair(pair)
    written: dict[str, Path] = {}
    for role in ROLES:
        bundle = out / role
        bundle.mkdir(parents=True, exist_ok=True)
        os.chmod(bundle, 0o700)
        me = identities[role]
        shutil.copyfile(ca, bundle / CA_FILE)
        shutil.copyfile(me.certificate, bundle / f"{role}.pem")
        _write(bundle / f"{role}.key", me.private_key.read_bytes(), _SECRET_MODE)
        if topology.listen(role):
            text = "".join(f"{line}\n" for line in dictionary_lines(role, topology, identities))
            _write(bundle / DICTIONARY_FILE, text.encode(), _SECRET_MODE)
        config = role_config(pair, role, topology, identities, install_dir or bundle.resolve())
        header = (f"// zenoh configuration of the {role} of teleop pair {pair!r}: secure profile\n"
                  "// (generated by runtime.secure_profile; it holds a password: keep it private)\n")
        path = bundle / f"{role}.json5"
        _write(path, (header + json.dumps(config, indent=2) + "\n").encode(), _SECRET_MODE)
        written[role] = path
    return written


def _role_values(items: Sequence[str], option: str) -> dict[str, str]:
    values: dict[str, str] = {}
    for item in items:
        role, sep, value = item.partition("=")
        if not sep or role not in ROLES or not value:
            raise ProfileError(f"{option} {item!r}: expected ROLE=VALUE with ROLE one of {', '.join(ROLES)}")
        values[role] = value
    return values


def _read_password(role: str, file: str) -> str:
    """The first line of a --password-file, refused when it is not one line of text."""
    where = f"--password-file {role}={file}"
    try:
        data = Path(file).read_bytes()
    except OSError as error:
        raise ProfileError(f"{where}: {error.strerror}") from None
    try:
        lines = data.decode("utf-8").splitlines()
    except UnicodeDecodeError:
        raise ProfileError(f"{where}: not UTF-8 text (is it a binary file?)") from None
    password = lines[0] if lines else ""
    # Control characters are no password anyone types; they are the sign of a wrong file, and zenoh's
    # dictionary file is read line by line.
    if any(unicodedata.category(c) == "Cc" for c in password):
        raise ProfileError(f"{where}: the first line has control characters (is it a binary file?)")
    return password


def _make_out(out: Path) -> None:
    """Create --out (and its parents) before anything is generated, so that a bad path says so."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ProfileError(f"--out {out}: cannot create the directory: {error.strerror}"
                           + (f" ({error.filename})" if error.filename and str(error.filename) != str(out)
                              else "")) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ProfileError(f"--out {out}: the directory is not writable")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Write the zenoh configurations of the secure profile (mutual TLS, user/password, ACL).")
    parser.add_argument("--pair", type=pair_id, required=True, metavar="ID",
                        help=PAIR_HELP.replace(" (default: default)", ""))
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output directory (one subdirectory per role)")
    parser.add_argument("--slave-endpoint", required=True, metavar="tls/HOST:PORT",
                        help="how the others reach the slave (its certificate must name HOST)")
    parser.add_argument("--slave-listen", metavar="ENDPOINT",
                        help="what the slave binds (default: --slave-endpoint)")
    parser.add_argument("--master-endpoint", metavar="tls/HOST:PORT",
                        help="let the master listen too: the e-stop operator and the recorder reach it here")
    parser.add_argument("--master-listen", metavar="ENDPOINT",
                        help="what the master binds (default: --master-endpoint)")
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--certs", metavar="DIR",
                        help="a directory with ca.pem and <role>.pem / <role>.key for every role")
    source.add_argument("--make-test-certificates", action="store_true",
                        help="make a throw-away CA and certificates in OUT/pki (tests and trials only)")
    parser.add_argument("--days", type=float, default=7.0,
                        help=f"validity of test certificates, more than 0 and at most {MAX_TEST_DAYS:g} days "
                             "(default 7)")
    parser.add_argument("--user", action="append", default=[], metavar="ROLE=NAME",
                        help="a role's user name (default teleop-<pair>-<role>)")
    parser.add_argument("--password-file", action="append", default=[], metavar="ROLE=FILE",
                        help="read a role's password from the first line of FILE (default: a random one)")
    parser.add_argument("--install-dir", metavar="DIR",
                        help="where each role's bundle will be on its host (default: where it is written)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point: generate the profile's files.

    Parameters
    ----------
    argv : list of str, optional
        The arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 when the files were written, 2 for bad input (with the reason on standard error).
    """
    args = _parser().parse_args(argv)
    out = Path(args.out)
    try:
        if args.make_test_certificates:
            _check_days(args.days)
        if args.master_listen and not args.master_endpoint:
            raise ProfileError("--master-listen needs --master-endpoint (how the others reach the master)")
        topology = Topology(args.slave_endpoint, args.slave_listen or args.slave_endpoint,
                            args.master_endpoint, args.master_listen or args.master_endpoint)
        for endpoint in (*topology.listen("slave"), *topology.listen("master"), args.slave_endpoint,
                         args.master_endpoint):
            if endpoint:
                endpoint_host(endpoint)
        users = {role: f"teleop-{args.pair}-{role}" for role in ROLES} | _role_values(args.user, "--user")
        passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
        for role, file in _role_values(args.password_file, "--password-file").items():
            passwords[role] = _read_password(role, file)
        _make_out(out)
        if args.make_test_certificates:
            hosts = {role: [endpoint_host(e)] for role in LISTENING_ROLES if (e := topology.endpoint(role))}
            certs = make_test_certificates(out / "pki", args.pair, hosts, days=args.days)
        else:
            certs = Path(args.certs)
        identities = load_identities(certs, topology, users, passwords)
        files = write_profile(out, args.pair, topology, identities, certs / CA_FILE,
                              Path(args.install_dir) if args.install_dir else None)
    except ProfileError as error:
        return bad_input(PROG, str(error))
    except OSError as error:
        # The checks above made --out; what fails now is writing inside it (a full disk, a bundle
        # directory that exists as a file, ...).
        return bad_input(PROG, f"--out {out}: cannot write {error.filename}: {error.strerror}")
    where = Path(args.install_dir) if args.install_dir else None

    def on_host(role: str) -> Path:
        return (where or files[role].parent.resolve()) / files[role].name

    print(f"secure profile of pair {args.pair} written to {out}/ (one directory per host; keep them private)")
    if args.make_test_certificates:
        print(f"  test CA and certificates in {out / 'pki'}/ (throw-away; never deploy ca.key)")
    print(f"  slave host:   teleop-slave  --config SCENARIO --pair {args.pair} -c {on_host('slave')}")
    print(f"  master host:  teleop-master --config SCENARIO --pair {args.pair} -c {on_host('master')}")
    print(f"  e-stop:       teleop-estop engage --pair {args.pair} -c {on_host('estop')}")
    print(f"  recorder:     python -m scenarios.recording.recorder --pair {args.pair} --config SCENARIO "
          f"--out FILE.mcap -c {on_host('recorder')}")
    if not topology.master_endpoint:
        print("  (the master does not listen: the e-stop and the recorder reach the slave only)")
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
