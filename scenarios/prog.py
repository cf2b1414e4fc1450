"""The name of ``teleop-scenario``, which its sub-commands' messages start with."""

PROG = "teleop-scenario"
#: ``certify`` names itself in its messages: ``teleop-scenario certify: error: ...``.
CERTIFY_PROG = f"{PROG} certify"
