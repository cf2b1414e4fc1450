"""Certificates: a throw-away CA and role certificates for trials, and the checks a real one must pass."""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
import secrets
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.endpoint import parse_host_port
from runtime.secure_profile.configuration import CA_FILE
from runtime.secure_profile.topology import ROLES, ProfileError, check_pair

_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_HOST_NAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*\.?")
#: The modes of a file that holds a secret (a key, a password) and of one that does not.
SECRET_MODE = 0o600
PUBLIC_MODE = 0o644
#: Longest validity of test certificates: ten years, far beyond any trial (and X.509's year 9999).
MAX_TEST_DAYS = 3650.0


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


def write_file(path: Path, data: bytes, mode: int) -> None:
    """Write a file, creating its directory, with ``mode`` from the moment it exists (:data:`SECRET_MODE`).

    Parameters
    ----------
    path : Path
        The file.
    data : bytes
        Its content.
    mode : int
        Its permissions.
    """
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
    check_pair(pair)
    check_days(days)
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
    write_file(directory / CA_FILE, ca_cert.public_bytes(serialization.Encoding.PEM), PUBLIC_MODE)
    write_file(directory / "ca.key", pem_key(ca_key), SECRET_MODE)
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
        write_file(directory / f"{role}.pem", certificate.public_bytes(serialization.Encoding.PEM),
                   PUBLIC_MODE)
        write_file(directory / f"{role}.key", pem_key(key), SECRET_MODE)
    return directory


def check_certificate(ca_path: Path, cert_path: Path, key_path: Path,
                      dialled_host: str | None) -> str:
    """The common name of a certificate, after checking that it would work in the profile.

    Parameters
    ----------
    ca_path, cert_path, key_path : Path
        The CA certificate, the certificate and its private key (PEM).
    dialled_host : str or None
        The host the others dial to reach this role (None: a role that only connects); the certificate
        must name it, or ``verify_name_on_connect`` would refuse it.

    Returns
    -------
    str
        The certificate's subject common name, which the access control matches.

    Raises
    ------
    ProfileError
        When a file cannot be read, the certificate is not signed by the CA, the key is not its key, it
        has no common name, or it does not name ``dialled_host``.
    """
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


def check_days(days: float) -> None:
    """Refuse a validity of test certificates that is not more than 0 and at most :data:`MAX_TEST_DAYS`.

    Parameters
    ----------
    days : float
        The validity (``--days``).

    Raises
    ------
    ProfileError
        Naming ``--days`` and the range.
    """
    # NaN fails both comparisons; a negative validity ends before it starts.
    if not 0.0 < days <= MAX_TEST_DAYS:
        raise ProfileError(f"--days {days:g}: the validity of the test certificates must be more than 0 and "
                           f"at most {MAX_TEST_DAYS:g} days")

