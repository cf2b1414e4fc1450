"""What the records of a recording hold: the message types, their JSON schemas, the metadata names."""

from __future__ import annotations

from typing import Any

import msgspec

from common.messages import (
    ClockPing,
    ClockPong,
    EmergencyStop,
    LinkDecision,
    MasterState,
    Message,
    SlaveFeedback,
    SlaveTruth,
    Status,
)

#: Every message type a recording may hold, by schema name.
MESSAGE_TYPES: dict[str, type[Message]] = {
    kind.__name__: kind
    for kind in (MasterState, SlaveFeedback, SlaveTruth, LinkDecision, Status, EmergencyStop, ClockPing,
                 ClockPong)
}
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"
#: MCAP's sequence field is a uint32; the exact ``seq`` is in the message (see :mod:`scenarios.recording`).
SEQUENCE_MODULUS = 2**32

METADATA_SCENARIO = "scenario"
METADATA_RUN = "run"
METADATA_VERSIONS = "versions"
METADATA_SALVAGE = "salvage"


def json_schema(kind: type[Message]) -> dict[str, Any]:
    """The JSON schema of a message type, with the root definition at the top level.

    ``msgspec.json.schema`` returns ``{"$ref": "#/$defs/Name", "$defs": {...}}``; Foxglove needs
    ``"type": "object"`` at the top, so the root definition is inlined (other definitions, if any, stay
    under ``$defs``). Float fields also accept ``null``, which is how JSON carries NaN and infinity.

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
    definitions = dict(generated.get("$defs", {}))
    reference = generated.get("$ref", "")
    root = definitions.pop(reference.rsplit("/", 1)[-1]) if reference else generated
    schema: dict[str, Any] = {"$schema": "https://json-schema.org/draft/2020-12/schema", **root}
    if definitions:
        schema["$defs"] = definitions
    for struct_field in msgspec.structs.fields(kind):
        if struct_field.type is float:
            prop = schema["properties"][struct_field.encode_name]
            prop["type"] = ["number", "null"]
            prop["description"] = "null when the value was not finite (JSON has no NaN or infinity)"
    return schema

