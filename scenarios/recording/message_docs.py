"""``docs/messages.md``: every message's fields and units, generated from the message structs.

``python -m scenarios.recording.message_docs`` writes it; ``--check`` exits 1 when the file differs
from what the structs give (a test runs that), so the document cannot fall behind the code.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from common.messages import SCHEMA_VERSION, Message, pair_streams, wire_encoding
from scenarios.generated_doc import write_or_check
from scenarios.recording.schemas import MESSAGE_TYPES, NON_FINITE, json_schema

#: Where the document lives, from the repository's root.
DOCUMENT = Path(__file__).resolve().parents[2] / "docs" / "messages.md"

_HEADER = f"""# Messages

Generated from the message structs in `common/messages.py` by `python -m scenarios.recording.message_docs`
(a test checks that this file is what they give): edit the structs, not this file.

Every message travels on a Zenoh key under `teleop/<pair>/` as MessagePack (schema version
{SCHEMA_VERSION}), and each sample declares its encoding, `application/msgpack;<schema name>`. Recordings
(MCAP) and the live view (Foxglove WebSocket) carry the same message as JSON, with a JSON Schema generated
from the same struct, on a topic equal to the key. So that every Foxglove parser reads them:

- every field has one JSON type, and every object declares its properties;
- every integer lies within ±(2^53 − 1), which JavaScript numbers hold exactly; a message outside its
  bounds is refused as `malformed`. Epochs are strings of hex digits; times are `{{sec, nsec}}`, as in
  Foxglove's own schemas (`sec + nsec / 1e9` seconds, `0 <= nsec < 1e9`, `sec` negative before the
  origin);
- a float that is not finite (NaN, ±infinity) is left out of the JSON, and the object `{NON_FINITE}` names it
  with its value: `"{NON_FINITE}": {{"latency_p50_ms": "nan"}}`. A plot shows a gap there. On the wire
  (MessagePack) the float itself is carried, and a station refuses it as `non_finite`.

Units are in the field names (SI: `_m`, `_m_per_s`, `_N`; `_ms` and `_us` for milliseconds and
microseconds) and in each description.
"""


def _json_type(node: dict[str, Any]) -> str:
    kind = node.get("type", "")
    if kind == "array":
        return f"array of {_json_type(node.get('items', {}))}"
    if kind == "object" and set(node.get("properties", {})) == {"sec", "nsec"}:
        return "time {sec, nsec}"
    return str(kind)


def _bounds(node: dict[str, Any]) -> str:
    parts = []
    if "minimum" in node and "maximum" in node:
        parts.append(f"{node['minimum']} to {node['maximum']}")
    if "pattern" in node:
        parts.append(f"`{node['pattern']}`")
    if "default" in node:
        parts.append(f"default `{json.dumps(node['default'])}`")
    return "; ".join(parts)


def _rows(schema: dict[str, Any], prefix: str = "") -> list[str]:
    required = set(schema.get("required", []))
    rows = []
    for name, node in schema.get("properties", {}).items():
        if name == NON_FINITE and not prefix:  # the JSON form's own object, described above
            continue
        path = f"{prefix}{name}"
        optional = "" if name in required or "default" in node else " (absent when not finite)"
        description = node.get("description", "").replace("|", "\\|")
        rows.append(f"| `{path}` | {_json_type(node)}{optional} | {description} | {_bounds(node)} |")
        nested = node.get("properties") and _json_type(node) != "time {sec, nsec}"
        if nested:
            rows += _rows(node, f"{path}.")
    return rows


def _section(kind: type[Message], streams: list[str]) -> str:
    schema = json_schema(kind)
    description = " ".join(schema.get("description", "").replace("``", "`").split())
    lines = [f"## {kind.__name__}", "", description, "",
             "Streams: " + ", ".join(f"`{s}`" for s in streams) + f". Encoding: `{wire_encoding(kind)}`.", "",
             "| field | JSON type | meaning | bounds |", "| --- | --- | --- | --- |", *_rows(schema)]
    return "\n".join(lines)


def render() -> str:
    """The document, from the structs.

    Returns
    -------
    str
        Markdown.
    """
    streams: dict[type[Message], list[str]] = {}
    for name, kind in pair_streams().items():
        streams.setdefault(kind, []).append(name)
    streams.setdefault(MESSAGE_TYPES["EmergencyStop"], []).append("estop (the payload of a query)")
    sections = [_section(kind, streams.get(kind, [])) for kind in MESSAGE_TYPES.values()]
    return _HEADER + "\n" + "\n\n".join(sections) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Write ``docs/messages.md``, or check it.

    Parameters
    ----------
    argv : list of str, optional
        ``--check`` to compare instead of writing.

    Returns
    -------
    int
        0, or 1 when ``--check`` finds the file out of date.
    """
    return write_or_check(DOCUMENT, render, "python -m scenarios.recording.message_docs", argv)


if __name__ == "__main__":
    sys.exit(main())
