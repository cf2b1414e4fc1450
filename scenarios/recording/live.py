"""The live view: a pair's messages served over the Foxglove WebSocket protocol, as the recording has them.

:class:`LiveView` is a sink (:class:`scenarios.recording.sink.MessageSink`) over a server of the
maintained ``foxglove-sdk``: it advertises one channel per stream of the pair
(:func:`common.messages.pair_streams`) with the recording's JSON schema and topic, before any message,
and logs every message it is given in its JSON form with the recording's Unix log time, so that Foxglove
(or Lichtblick) opens ``ws://HOST:PORT`` with the same layout as a recording. Nothing is encoded for a
channel no client subscribes to. A station that appears or disappears (its liveliness token) is shown as
a status message in the client.

``teleop-view --pair ID -e ENDPOINT [--port PORT]`` serves the live view of stations started by hand (it
runs the recorder's receiving loop, :mod:`scenarios.recording.recorder`, without a file);
``teleop-scenario run --live [PORT]`` has the run's recorder serve it.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable

import foxglove
import msgspec

from common.messages import Message, key, pair_streams
from scenarios.recording.recorder import DEFAULT_PORT, serve
from scenarios.recording.schemas import MESSAGE_ENCODING, SCHEMA_ENCODING, JsonForm, json_schema
from scenarios.recording.timeline import Timeline

#: Messages queued per client before the oldest is dropped: 2 s of a pair's 3 kHz, so that a client
#: that stalls for a moment loses nothing.
BACKLOG_MESSAGES = 8192


class LiveView:
    """Serves a pair's messages over the Foxglove WebSocket protocol (see the module docstring).

    Parameters
    ----------
    pair : str
        The pair: the topics are ``teleop/<pair>/...``, as in its recording.
    timeline : Timeline
        The recording's log times, for the messages' timestamps.
    host : str
        The address to listen on.
    port : int
        The port; 0 for any free one (:attr:`port` says which).

    Raises
    ------
    OSError
        When the server cannot listen there (the reason is foxglove's).
    """

    def __init__(self, pair: str, timeline: Timeline, host: str = "127.0.0.1",
                 port: int = DEFAULT_PORT) -> None:
        self.timeline = timeline
        self._form = JsonForm()
        self._context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        for name, kind in pair_streams().items():
            topic = key(pair, name)
            schema = foxglove.Schema(name=kind.__name__, encoding=SCHEMA_ENCODING,
                                     data=msgspec.json.encode(json_schema(kind)))
            self._channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding=MESSAGE_ENCODING,
                                                     context=self._context)
        try:
            self._server = foxglove.start_server(name=f"sensorless-teleop {pair}", host=host, port=port,
                                                 context=self._context, message_backlog_size=BACKLOG_MESSAGES)
        except RuntimeError as error:
            raise OSError(f"cannot serve the live view on {host}:{port}: {error}") from None
        self.port = self._server.port
        #: Messages sent to at least one client, per topic.
        self.sent: dict[str, int] = dict.fromkeys(self._channels, 0)

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        """Serve one message (see :class:`scenarios.recording.sink.MessageSink`).

        Parameters
        ----------
        key : str
            Its key: the topic.
        message : Message
            The message.
        log_time_ns : int
            When it was received, as the timeline takes it.
        """
        self.write_many(((key, message, log_time_ns),))

    def write_many(self, messages: Iterable[tuple[str, Message, int]],
                   received_ns: int | None = None) -> None:
        """Serve messages in order (``received_ns`` is accepted as the file sink's is, and not needed).

        Parameters
        ----------
        messages : iterable of (str, Message, int)
            Each message with its key and its log time.
        received_ns : int, optional
            Unused: a live client has no chunks to close.
        """
        channels, encode, log_time = self._channels, self._form.encode, self.timeline.log_time_ns
        for topic, message, log_time_ns in messages:
            channel = channels.get(topic)
            if channel is None or not channel.has_sinks():
                continue
            channel.log(encode(message), log_time=log_time(log_time_ns))
            self.sent[topic] += 1

    def presence(self, station: str, alive: bool) -> None:
        """Tell the clients that a station appeared or disappeared.

        Parameters
        ----------
        station : str
            ``master`` or ``slave``.
        alive : bool
            Whether its liveliness token is now present.
        """
        level = foxglove.StatusLevel.Info if alive else foxglove.StatusLevel.Warning
        self._server.publish_status(f"{station} station {'up' if alive else 'gone'}", level, id=station)

    def close(self) -> None:
        """Stop serving (idempotent)."""
        self._server.stop()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``teleop-view``.

    Parameters
    ----------
    argv : list of str, optional
        The arguments.

    Returns
    -------
    int
        0 after a clean stop (SIGINT or SIGTERM), 2 for bad input or a port or session that cannot be
        opened.
    """
    return serve("teleop-view", argv if argv is not None else sys.argv[1:], record=False)
