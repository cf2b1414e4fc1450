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

from runtime.secure_profile.access_control import PUBLISHES, SUBSCRIBES, access_control, key_expr
from runtime.secure_profile.certificates import MAX_TEST_DAYS, endpoint_host, make_test_certificates
from runtime.secure_profile.command import PROG, main
from runtime.secure_profile.configuration import (
    CA_FILE,
    DICTIONARY_FILE,
    dictionary_lines,
    role_config,
    session_config,
)
from runtime.secure_profile.profile import load_identities, write_profile
from runtime.secure_profile.topology import LISTENING_ROLES, ROLES, Identity, ProfileError, Topology
from runtime.secure_profile.topology import check_pair as _check_pair  # the name the tests know

__all__ = [
    "CA_FILE", "DICTIONARY_FILE", "LISTENING_ROLES", "MAX_TEST_DAYS", "PROG", "PUBLISHES", "ROLES",
    "SUBSCRIBES", "Identity", "ProfileError", "Topology", "_check_pair", "access_control",
    "dictionary_lines", "endpoint_host", "key_expr", "load_identities", "main", "make_test_certificates",
    "role_config", "session_config", "write_profile",
]
