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
    estop_relay_key,
)
from runtime.secure_profile.topology import Identity, Topology

#: What each role publishes and subscribes to, as stream names under ``teleop/<pair>/``. A station also
#: publishes its acknowledgements of emergency-stop commands (``<station>/estop``) for the recording.
PUBLISHES: dict[str, tuple[str, ...]] = {
    "master": (MASTER_STATE, MASTER_STATUS, clock_key("master", "*"), "master/estop"),
    "slave": (SLAVE_FEEDBACK, SLAVE_TRUTH, SLAVE_STATUS, clock_key("slave", "*"), "slave/estop"),
    "estop": (),
    "recorder": (),
}
SUBSCRIBES: dict[str, tuple[str, ...]] = {
    "master": (SLAVE_FEEDBACK, clock_key("slave", "*")),
    "slave": (MASTER_STATE, clock_key("master", "*")),
    "estop": (),
    # The recorder declares one subscriber on the whole pair.
    "recorder": ("**",),
}
#: The emergency stop is a query: who asks on which key, and who answers there. The e-stop operator asks
#: both stations; a station passes a command on to its peer's relay key (see runtime.emergency_stop). The
#: slave's relay to the master is allowed only where the master does not listen (:func:`queries`).
QUERIES: dict[str, tuple[str, ...]] = {
    "master": (estop_relay_key("slave"),),
    "slave": (estop_relay_key("master"),),
    "estop": (EMERGENCY_STOP,),
    "recorder": (),
}
ANSWERS: dict[str, tuple[str, ...]] = {
    "master": (EMERGENCY_STOP, estop_relay_key("master")),
    "slave": (EMERGENCY_STOP, estop_relay_key("slave")),
    "estop": (),
    "recorder": (),
}


def queries(role: str, topology: Topology) -> tuple[str, ...]:
    """The keys a role may query, in this topology.

    A listening master is reached by the e-stop operator directly, so it needs no relay from the slave;
    and on its listener it knows the slave by the slave's certificate alone (usrpwd is one-way, and the
    slave never connects to it), so a relay it accepted there could come from anyone holding that
    certificate and some role's password.

    Parameters
    ----------
    role : str
        The role.
    topology : Topology
        Who listens where.

    Returns
    -------
    tuple of str
        Stream names under ``teleop/<pair>/``.
    """
    if role == "slave" and topology.master_endpoint:
        return ()
    return QUERIES[role]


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
        it), and allow rules for the puts, subscriptions, queries and replies it needs, per flow.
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
    asked = {name: queries(name, topology) for name in QUERIES}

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
            rule(f"{remote}-may-ask-{role}", "query", "ingress", _readable_by(asked[remote], ANSWERS[role])),
            rule(f"{role}-asks-{remote}", "query", "egress", _readable_by(asked[role], ANSWERS[remote])),
            rule(f"{role}-answers-{remote}", "reply", "egress", _readable_by(ANSWERS[role], asked[remote])),
            rule(f"{remote}-answers-{role}", "reply", "ingress", _readable_by(ANSWERS[remote], asked[role])),
            rule(f"{remote}-may-answer-at-{role}", "declare_queryable", "ingress", ANSWERS[remote]),
            rule(f"{role}-answers-at-{remote}", "declare_queryable", "egress", ANSWERS[role]),
        ]
        if any(ids):
            policies.append({"id": f"{remote}-at-{role}", "subjects": [remote],
                             "rules": [i for i in ids if i is not None]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}

