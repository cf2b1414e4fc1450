"""The link between the stations as the offline runtime sees it.

A link model decides, for every message sent, when it is delivered (or that it is dropped).

:class:`LinkModel` is the seam: the offline runtime talks to any object of that shape, and every decision
it makes is recorded as a :class:`common.messages.LinkDecision`. This version has a fixed delay per
direction; the full impairment model (jitter, loss, bursts, outages) plugs in here.
"""

from __future__ import annotations

from collections import deque
from typing import Protocol

from common.config import LinkDirection
from common.messages import LinkDecision, Message


class LinkModel(Protocol):
    """One direction of the link."""

    def send(self, message: Message, sent_ns: int) -> LinkDecision:
        """Take a message sent at ``sent_ns`` and decide its fate."""
        ...

    def deliver(self, now_ns: int) -> list[Message]:
        """The messages delivered at or before ``now_ns`` and not yet handed out, in delivery order."""
        ...


class FixedDelayLink:
    """A link that delivers every message after the same delay, in order.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``, for the decision records.
    delay_ms : float
        The one-way delay.
    """

    def __init__(self, direction: str, delay_ms: float) -> None:
        self.direction = direction
        self._delay_ns = round(delay_ms * 1e6)
        self._in_flight: deque[tuple[int, Message]] = deque()
        self._decisions = 0

    def send(self, message: Message, sent_ns: int) -> LinkDecision:
        """Schedule ``message`` for delivery ``delay_ms`` after ``sent_ns``.

        Parameters
        ----------
        message : Message
            The message.
        sent_ns : int
            When it was sent.

        Returns
        -------
        LinkDecision
            The decision, for the recording.
        """
        delivered_ns = sent_ns + self._delay_ns
        self._in_flight.append((delivered_ns, message))
        decision = LinkDecision(
            seq=self._decisions, mono_ns=sent_ns, wall_ns=sent_ns, direction=self.direction,
            message_seq=message.seq, sent_ns=sent_ns, delivered_ns=delivered_ns, dropped=False,
        )
        self._decisions += 1
        return decision

    def deliver(self, now_ns: int) -> list[Message]:
        """Hand out what has arrived by ``now_ns``.

        Parameters
        ----------
        now_ns : int
            The current time.

        Returns
        -------
        list of Message
            Arrived messages, oldest first.
        """
        arrived = []
        while self._in_flight and self._in_flight[0][0] <= now_ns:
            arrived.append(self._in_flight.popleft()[1])
        return arrived


def link_from_config(direction: str, settings: LinkDirection) -> LinkModel:
    """Build the model of one direction from its scenario settings.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    settings : LinkDirection
        The ``[link.<direction>]`` table (validation has rejected what this version cannot model).

    Returns
    -------
    LinkModel
        The model.
    """
    return FixedDelayLink(direction, settings.delay_ms)
