"""What the records of a recording (and the live view's channels) hold: message types, JSON, schemas.

A message is carried as the JSON of its msgspec Struct, with one exception, because JSON has no NaN or
infinity and a field must have one JSON type: a float field whose value is not finite is left out, and
the object ``non_finite`` names it with its value, ``"nan"``, ``"inf"`` or ``"-inf"`` (``{"latency_p50_ms":
"nan"}``). A plot then shows a gap where the value was not finite. The schemas say so: float fields are
``"type": "number"`` and not required, and ``non_finite`` declares one string property per float field.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec

from common.messages import (
    ClockPing,
    ClockPong,
    EmergencyStop,
    EmergencyStopAck,
    LinkDecision,
    MasterState,
    Message,
    SlaveFeedback,
    SlaveTruth,
    Status,
    float_fields,
)

#: Every message type a recording may hold, by schema name.
MESSAGE_TYPES: dict[str, type[Message]] = {
    kind.__name__: kind
    for kind in (MasterState, SlaveFeedback, SlaveTruth, LinkDecision, Status, EmergencyStop,
                 EmergencyStopAck, ClockPing, ClockPong)
}
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: MCAP's sequence field is a uint32; the exact ``seq`` is in the message (see :mod:`scenarios.recording`).
SEQUENCE_MODULUS = 2**32
#: The object that names the float fields whose value was not finite, and the values it names them with.
NON_FINITE = "non_finite"
NON_FINITE_VALUES = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}

METADATA_SCENARIO = "scenario"
METADATA_RUN = "run"
METADATA_VERSIONS = "versions"
METADATA_SALVAGE = "salvage"
METADATA_JOURNALS = "journals"

_ENCODE = msgspec.json.Encoder().encode
#: What msgspec raises for a payload it cannot decode (RecursionError: absurdly deep nesting).
_UNDECODABLE = (msgspec.DecodeError, msgspec.ValidationError, RecursionError)


def _inline(node: Any, definitions: dict[str, Any]) -> Any:
    """A schema node with every ``$ref`` replaced by the definition it names (Lichtblick follows none)."""
    if isinstance(node, list):
        return [_inline(item, definitions) for item in node]
    if not isinstance(node, dict):
        return node
    reference = node.get("$ref")
    if reference is not None:
        resolved = dict(_inline(definitions[reference.rsplit("/", 1)[-1]], definitions))
        resolved.update({k: _inline(v, definitions) for k, v in node.items() if k != "$ref"})
        return resolved
    return {k: _inline(v, definitions) for k, v in node.items()}


def _non_finite_name(value: float) -> str:
    return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")


def json_schema(kind: type[Message]) -> dict[str, Any]:
    """The JSON schema of a message type, as every Foxglove parser reads it.

    ``msgspec.json.schema`` returns ``{"$ref": "#/$defs/Name", "$defs": {...}}``; the root and every
    nested definition are inlined, so that the top level is ``"type": "object"`` and each object declares
    its properties where it is used. Float fields are ``"number"`` and optional, with ``non_finite``
    beside them (see the module docstring).

    Parameters
    ----------
    kind : type
        A message Struct.

    Returns
    -------
    dict
        A JSON Schema (draft 2020-12) whose top level is ``{"type": "object", ...}``.
    """
    generated = msgspec.json.schema(kind)
    root = _inline(generated, dict(generated.get("$defs", {})))
    root.pop("$defs", None)
    schema: dict[str, Any] = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    floats = float_fields(kind)
    if floats:
        schema["required"] = [name for name in schema.get("required", []) if name not in floats]
        schema["properties"][NON_FINITE] = {
            "type": "object",
            "description": "the float fields left out because their value was not finite, and that value",
            "properties": {name: {"type": "string", "enum": list(NON_FINITE_VALUES)} for name in floats},
            "additionalProperties": False,
        }
    return schema


class JsonForm:
    """Messages to and from their JSON form (see the module docstring)."""

    def __init__(self) -> None:
        self._floats = {kind: float_fields(kind) for kind in MESSAGE_TYPES.values()}
        self._decoders = {kind: msgspec.json.Decoder(kind) for kind in MESSAGE_TYPES.values()}

    def encode(self, message: Message) -> bytes:
        """The JSON of a message.

        Parameters
        ----------
        message : Message
            Any message.

        Returns
        -------
        bytes
            UTF-8 JSON that validates against :func:`json_schema` of its type.
        """
        data = _ENCODE(message)
        # msgspec writes a non-finite float as null, and no other field can be null: a string that
        # happens to hold "null" only costs the slow path, which finds nothing to change.
        if b"null" not in data:
            return data
        fields = msgspec.to_builtins(message)
        absent = {}
        for name in self._floats.get(type(message), ()):
            value = getattr(message, name)
            if not math.isfinite(value):
                absent[name] = _non_finite_name(value)
                del fields[name]
        if absent:
            fields[NON_FINITE] = absent
        return _ENCODE(fields)

    def decode(self, kind: type[Message], data: bytes) -> Message | None:
        """A message back from its JSON.

        Parameters
        ----------
        kind : type
            The message type (the channel's schema).
        data : bytes
            The JSON.

        Returns
        -------
        Message or None
            The message, with its non-finite floats restored; None when it does not decode.
        """
        decoder = self._decoders[kind]
        try:
            return decoder.decode(data)
        except _UNDECODABLE:
            pass
        # The slow path, only for messages with non-finite floats, or damage.
        try:
            fields = msgspec.json.decode(data)
            if not isinstance(fields, dict):
                return None
            absent = fields.pop(NON_FINITE, None)
            if isinstance(absent, dict):
                for name, value in absent.items():
                    if name in self._floats[kind] and value in NON_FINITE_VALUES:
                        fields[name] = NON_FINITE_VALUES[value]
            return msgspec.convert(fields, kind)
        except _UNDECODABLE:
            return None
