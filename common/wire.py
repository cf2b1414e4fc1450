"""Encoding messages for the wire, and decoding what arrives with a reason for every rejection.

Everything a station receives comes from the network and may be garbage, truncated, from another
version, or carry NaN. :func:`decode` never raises: it returns the message or the reason it was refused,
and the station counts the reasons (see :data:`REJECTIONS`).
"""

from __future__ import annotations

import math
from typing import Generic, TypeVar

import msgspec

from common.messages import SCHEMA_VERSION, Message, Rejections, float_fields

M = TypeVar("M", bound=Message)

MALFORMED = "malformed"
WRONG_VERSION = "wrong_version"
NON_FINITE = "non_finite"
DUPLICATE = "duplicate"
OUT_OF_ORDER = "out_of_order"
SEQ_JUMP = "seq_jump"  # further ahead than a live sender can be
STALE = "stale"
FROM_FUTURE = "from_future"
FOREIGN_EPOCH = "foreign_epoch"
UNSOLICITED = "unsolicited"  # a clock pong that answers no ping of ours, or whose times are not causal

#: Every reason a received message can be refused for, in the order they are checked: the fields of
#: the Status message's :class:`common.messages.Rejections`.
REJECTIONS: tuple[str, ...] = Rejections.__struct_fields__

_ENCODER = msgspec.msgpack.Encoder()


class _Header(msgspec.Struct):
    """Just enough of any message to tell a wrong version from garbage."""

    schema_version: int


_HEADER = msgspec.msgpack.Decoder(_Header)

#: What msgspec raises for a payload it cannot decode. RecursionError: a value nested deeper than
#: the interpreter's recursion limit (about a kilobyte of ``0x91`` bytes in a field the struct does not
#: know, which msgspec skips).
_UNDECODABLE = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)


def encode(message: Message) -> bytes:
    """MessagePack bytes of a message.

    Parameters
    ----------
    message : Message
        Any wire message.

    Returns
    -------
    bytes
        The encoded message.
    """
    return _ENCODER.encode(message)


class WireDecoder(Generic[M]):
    """Decodes and sanity-checks one message type.

    Parameters
    ----------
    kind : type
        The message struct expected on the key.
    require_finite : bool
        Refuse a message with a NaN or an infinity (``non_finite``), as a station must. An observer (the
        recorder, a test's collector) records them: a Status has NaN latencies while no input arrives.
    """

    def __init__(self, kind: type[M], require_finite: bool = True) -> None:
        self.kind = kind
        self._decoder = msgspec.msgpack.Decoder(kind)
        self._floats = float_fields(kind) if require_finite else []

    def decode(self, payload: bytes) -> M | str:
        """Decode one payload.

        Parameters
        ----------
        payload : bytes
            What arrived.

        Returns
        -------
        Message or str
            The message, or one of :data:`REJECTIONS` (``malformed``, ``wrong_version``, ``non_finite``).
        """
        try:
            message = self._decoder.decode(payload)
        except _UNDECODABLE:
            try:
                header = _HEADER.decode(payload)
            except _UNDECODABLE:
                return MALFORMED
            return WRONG_VERSION if header.schema_version != SCHEMA_VERSION else MALFORMED
        if message.schema_version != SCHEMA_VERSION:
            return WRONG_VERSION
        for name in self._floats:
            if not math.isfinite(getattr(message, name)):
                return NON_FINITE
        return message
