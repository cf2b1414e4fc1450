"""The roles of a secured pair, where the listening ones are reached, and each role's credentials."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from runtime.pair import PairIdError, pair_id

ROLES = ("master", "slave", "estop", "recorder")
LISTENING_ROLES = ("slave", "master")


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


def check_pair(pair: str) -> None:
    """Refuse a pair id that :func:`runtime.pair.pair_id` refuses.

    Parameters
    ----------
    pair : str
        The pair id.

    Raises
    ------
    ProfileError
        With the reason.
    """
    try:
        pair_id(pair)
    except PairIdError as error:
        raise ProfileError(str(error)) from None

