"""A stand-in for the zenoh session a Station uses: subscriber callbacks kept, puts recorded."""

from __future__ import annotations

import typing
from types import SimpleNamespace


class _Publisher:
    def __init__(self, key_expr: str, sent: list[tuple[str, bytes]]) -> None:
        self.key_expr, self.sent = key_expr, sent

    def put(self, payload: bytes) -> None:
        self.sent.append((self.key_expr, bytes(payload)))


class StandInQuery:
    """A query as a queryable receives it: its payload, and the replies it is given."""

    def __init__(self, payload: bytes) -> None:
        self.payload = SimpleNamespace(to_bytes=lambda: payload)
        self.replies: list[tuple[str, bytes]] = []
        self.dropped = False

    def reply(self, key_expr: str, payload: bytes, **options: object) -> None:
        self.replies.append((key_expr, bytes(payload)))

    def drop(self) -> None:
        self.dropped = True

    def __enter__(self) -> StandInQuery:
        return self

    def __exit__(self, *exc: object) -> None:
        self.drop()


class StandInSession:
    """What a Station uses of a zenoh session: it keeps the subscribers' and queryables' callbacks and what
    is put; a query of its own finds nobody."""

    def __init__(self) -> None:
        self.callbacks: dict[str, typing.Callable[[object], None]] = {}
        self.queryables: dict[str, typing.Callable[[object], None]] = {}
        self.sent: list[tuple[str, bytes]] = []

    def declare_subscriber(self, key_expr: str, handler: typing.Callable[[object], None]) -> object:
        self.callbacks[key_expr] = handler
        return handler

    def declare_publisher(self, key_expr: str, **qos: object) -> _Publisher:
        return _Publisher(key_expr, self.sent)

    def declare_queryable(self, key_expr: str, handler: typing.Callable[[object], None]) -> object:
        self.queryables[key_expr] = handler
        return SimpleNamespace(undeclare=lambda: None)

    def get(self, key_expr: str, **options: object) -> list[object]:
        return []

    def liveliness(self) -> SimpleNamespace:
        """Tokens are declared and withdrawn; nobody watches them."""
        return SimpleNamespace(declare_token=lambda key_expr: SimpleNamespace(undeclare=lambda: None))

    def query(self, key_expr: str, payload: bytes) -> StandInQuery:
        """A query arriving: zenoh calls the queryable's callback with it."""
        query = StandInQuery(payload)
        self.queryables[key_expr](query)
        return query

    def deliver(self, key_expr: str, payload: bytes) -> None:
        """A sample arriving: zenoh calls the subscriber's callback with it."""
        sample = SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload), key_expr=key_expr)
        self.callbacks[key_expr](sample)
