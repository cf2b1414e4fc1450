"""Where a runtime sends every message it publishes or the link decides about.

The offline runtime and, later, the recorder process call ``write`` once per message per key; the MCAP
recorder and the in-memory :class:`scenarios.trace.TraceBuilder` both implement this protocol.
"""

from __future__ import annotations

from typing import Protocol

from common.messages import Message


class MessageSink(Protocol):
    """A consumer of the message stream of one run."""

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Take one message seen on ``key`` at ``log_time_ns`` (receive time).

        The message's own ``mono_ns`` is its publish time and ``seq`` its sequence number.
        """
        ...

    def close(self) -> None:
        """Finish: flush and release whatever the sink holds."""
        ...
