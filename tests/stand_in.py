"""A stand-in for the zenoh session a Station uses: subscriber callbacks kept, puts recorded."""

from __future__ import annotations

import typing
from types import SimpleNamespace


class _Publisher:
    def __init__(self, key_expr: str, sent: list[tuple[str, bytes]]) -> None:
        self.key_expr, self.sent = key_expr, sent

    def put(self, payload: bytes) -> None:
        self.sent.append((self.key_expr, bytes(payload)))


class StandInSession:
    """What a Station uses of a zenoh session: it keeps the subscribers' callbacks and what is put."""

    def __init__(self) -> None:
        self.callbacks: dict[str, typing.Callable[[object], None]] = {}
        self.sent: list[tuple[str, bytes]] = []

    def declare_subscriber(self, key_expr: str, handler: typing.Callable[[object], None]) -> object:
        self.callbacks[key_expr] = handler
        return handler

    def declare_publisher(self, key_expr: str, **qos: object) -> _Publisher:
        return _Publisher(key_expr, self.sent)

    def deliver(self, key_expr: str, payload: bytes) -> None:
        """A sample arriving: zenoh calls the subscriber's callback with it."""
        sample = SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload), key_expr=key_expr)
        self.callbacks[key_expr](sample)
