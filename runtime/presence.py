"""Which stations of a pair are up: their liveliness tokens.

Every station declares the token :func:`common.messages.liveliness_key` for as long as its session is
open; zenoh withdraws it when the process ends, however it ends (its peers see the session close, or
time it out). :func:`watch_presence` calls back for every token present when it starts and for every one
that appears or disappears after that.
"""

from __future__ import annotations

from collections.abc import Callable

import zenoh

from common.messages import liveliness_key


def watch_presence(session: zenoh.Session, pair: str,
                   on_change: Callable[[str, bool], None]) -> zenoh.Subscriber:
    """Call ``on_change(station, alive)`` when a station of the pair appears or disappears.

    Parameters
    ----------
    session : zenoh.Session
        An open session.
    pair : str
        The pair.
    on_change : callable
        Called on zenoh's thread with the station's role and whether it is now up; must not block.

    Returns
    -------
    zenoh.Subscriber
        The liveliness subscriber (undeclared when the session closes).
    """
    def on_token(sample: zenoh.Sample) -> None:
        station = str(sample.key_expr).split("/")[2]  # teleop/<pair>/<station>/alive
        on_change(station, sample.kind == zenoh.SampleKind.PUT)

    return session.liveliness().declare_subscriber(
        liveliness_key(pair, "*"), zenoh.handlers.Callback(on_token), history=True)
