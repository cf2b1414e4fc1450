"""A Foxglove WebSocket client written from the protocol's specification, not from our server's code.

The protocol (``foxglove.websocket.v1``, which ``foxglove.sdk.v1`` extends): the server sends JSON text
frames ``serverInfo``, ``advertise`` (channels: ``id``, ``topic``, ``encoding``, ``schemaName``, ``schema``,
``schemaEncoding``) and ``status``; the client sends ``{"op": "subscribe", "subscriptions": [{"id",
"channelId"}]}``; the server then sends binary frames, opcode 0x01, the subscription id (uint32 LE), the
receive timestamp (uint64 LE, ns) and the message.
"""

from __future__ import annotations

import json
import struct
import time
from collections import defaultdict
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
MESSAGE_DATA = 0x01
_HEADER = struct.Struct("<BIQ")


@dataclass
class Received:
    """What the client saw."""

    server_info: dict[str, Any] = field(default_factory=dict)
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    statuses: list[dict[str, Any]] = field(default_factory=list)
    #: Per topic, (timestamp ns, the message decoded from JSON) in arrival order.
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=lambda: defaultdict(list))


def open_client(port: int, timeout_s: float) -> ClientConnection:
    """Connect to ws://127.0.0.1:PORT, retrying until the server listens or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=2,
                           max_size=None)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def listen(client: ClientConnection, seconds: float, received: Received,
           topics: Collection[str] | None = None) -> None:
    """Subscribe to the channels advertised (those of ``topics``, default all) and collect for ``seconds``.

    Each channel gets one subscription, numbered as the channel is, so that a message's subscription id
    names its channel.
    """
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            frame = client.recv(timeout=max(0.01, deadline - time.monotonic()))
        except TimeoutError:
            continue
        except ConnectionClosed:
            return
        if isinstance(frame, bytes):
            opcode, subscription, timestamp_ns = _HEADER.unpack_from(frame)
            if opcode == MESSAGE_DATA:
                received.messages[received.channels[subscription]["topic"]].append(
                    (timestamp_ns, json.loads(frame[_HEADER.size:])))
            continue
        document = json.loads(frame)
        if document["op"] == "serverInfo":
            received.server_info = document
        elif document["op"] == "status":
            received.statuses.append(document)
        elif document["op"] == "advertise":
            new = [c for c in document["channels"] if c["id"] not in received.channels]
            for channel in new:
                received.channels[channel["id"]] = channel
            wanted = [c for c in new if topics is None or c["topic"] in topics]
            if wanted:
                client.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": c["id"], "channelId": c["id"]} for c in wanted]}))
