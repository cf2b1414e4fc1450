"""The access control of each role: default deny, and per remote role the streams it may exchange."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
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
from runtime.secure_profile.topology import Identity, Topology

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

