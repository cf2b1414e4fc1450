"""``teleop-secure-profile``: the command line that writes a profile (see :mod:`runtime.secure_profile`)."""

from __future__ import annotations

import argparse
import os
import secrets
import unicodedata
from collections.abc import Sequence
from pathlib import Path

from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_OK
from runtime.pair import PAIR_HELP, pair_id
from runtime.secure_profile.certificates import (
    MAX_TEST_DAYS,
    check_days,
    endpoint_host,
    make_test_certificates,
)
from runtime.secure_profile.configuration import CA_FILE
from runtime.secure_profile.profile import load_identities, write_profile
from runtime.secure_profile.topology import LISTENING_ROLES, ROLES, ProfileError, Topology

PROG = "teleop-secure-profile"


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
            check_days(args.days)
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
    print(f"  recorder:     teleop-record --pair {args.pair} --config SCENARIO "
          f"--out FILE.mcap -c {on_host('recorder')}")
    if not topology.master_endpoint:
        print("  (the master does not listen: the e-stop and the recorder reach the slave only)")
    return EXIT_OK

