"""The link between the stations as a runtime sees it.

A link model decides, for every message sent, when it is delivered, or that it is dropped, or that it is
duplicated. :class:`LinkModel` is the seam: the offline runtime talks to any object of that shape, and
records every decision it makes as a :class:`common.messages.LinkDecision`. The model the scenarios use is
:class:`scenarios.link.impairment.ImpairedLink`.
"""

from __future__ import annotations

from typing import Protocol

from common.config import LinkDirection
from common.messages import LinkDecision, Message
from scenarios.link.impairment import ImpairedLink


class LinkModel(Protocol):
    """One direction of the link."""

    def send(self, message: Message, sent_ns: int) -> list[LinkDecision]:
        """Take a message sent at ``sent_ns`` and decide its fate: one decision per copy."""
        ...

    def deliver(self, now_ns: int) -> list[Message]:
        """The messages delivered at or before ``now_ns`` and not yet handed out, in delivery order."""
        ...

    def next_due_ns(self) -> int | None:
        """When the next message in flight is due (None when nothing is), for a real-time emulator."""
        ...


def link_from_config(direction: str, settings: LinkDirection, seed: int) -> LinkModel:
    """Build the model of one direction from its scenario settings.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    settings : LinkDirection
        The validated ``[link.<direction>]`` table.
    seed : int
        The scenario seed; with the direction it selects the model's random stream.

    Returns
    -------
    LinkModel
        The model.
    """
    return ImpairedLink(direction, settings, seed)
