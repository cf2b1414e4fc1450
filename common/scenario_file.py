"""Reading a scenario file: TOML, command-line overrides, and errors that name file, key and reason.

An error says what the key takes instead, from the scenario's declared types: a number's range and unit
(the unit from the end of the key's name), the choices of a kind or an option, the key a mistyped one is
closest to ("did you mean"), and the keys a table has.
"""

from __future__ import annotations

import difflib
import json
import math
import re
import sys
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import msgspec
from msgspec import inspect as msi

from common.config import MAX_TIME_S, Scenario, semantic_errors


class ConfigError(Exception):
    """A scenario that cannot be used, with the file, the key and the reason.

    Parameters
    ----------
    source : str
        The file (and the overrides, when they are involved) the error is about.
    key : str
        The dotted key, or ``""`` when the error concerns the whole file.
    reason : str
        What is wrong, in words a user can act on.
    """

    def __init__(self, source: str, key: str, reason: str) -> None:
        self.source = source
        self.key = key
        self.reason = reason
        where = f"{source}: {key}" if key else source
        super().__init__(f"{where}: {reason}")


_MSGSPEC_PATH = re.compile(r"^(?P<reason>.*) - at `\$(?P<path>[^`]*)`$", re.DOTALL)
_UNKNOWN_FIELD = re.compile(r"^Object contains unknown field `(?P<name>[^`]+)`$")
_MISSING_FIELD = re.compile(r"^Object missing required field `(?P<name>[^`]+)`$")
#: msgspec's words for a value that is not one of a Literal's values or of a tagged union's kinds.
_NOT_A_CHOICE = re.compile(r"^Invalid (enum )?value ")
#: ``__post_init__`` checks (common.config) start their message with the field they are about.
_FIELD_PREFIX = re.compile(r"^(?P<name>[A-Za-z_]\w*): (?P<reason>.*)$", re.DOTALL)
#: A TOML key that needs no quotes.
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_PATH_SEGMENT = re.compile(r"\.([^.\[]+)|\[(\d+)\]")

#: The unit of a number, from the end of its key (longest first): every scenario key with a unit ends so.
_UNIT_SUFFIXES = (("_Ns_per_m", "N·s/m"), ("_N_per_m", "N/m"), ("_m_per_s", "m/s"), ("_rad_s", "rad/s"),
                  ("_kg", "kg"), ("_ms", "ms"), ("_hz", "Hz"), ("_rad", "rad"), ("_N", "N"), ("_s", "s"),
                  ("_m", "m"))
#: The paper's gains keep the paper's names, which carry no unit.
_GAIN_UNITS = {"K0": "N·s/m", "K1": "N/m", "K2": "N·s/m", "tracking_K2": "N·s/m"}
#: The upper bounds of common.config's time types, and their units (a list's times have no key of their own).
_TIME_BOUNDS = {MAX_TIME_S: "s", MAX_TIME_S * 1e3: "ms"}
_TIME_BOUND_WHY = "about 31.7 years, so that every time of the run fits in integer nanoseconds"
#: The upper bound that only keeps infinity out.
_FLOAT_MAX = sys.float_info.max
#: A value the document does not hold (the path runs past it).
_ABSENT = object()


def _dotted(path: str) -> str:
    """Turn msgspec's ``.a.b[0].c`` into ``a.b[0].c``."""
    return path[1:] if path.startswith(".") else path


def _tag_field(node: msi.Type | None) -> str | None:
    """The key that names a tagged union's kind (``kind``), or None for any other type."""
    members = node.types if isinstance(node, msi.UnionType) else ()
    return next((t.tag_field for t in members if isinstance(t, msi.StructType) and t.tag_field), None)


def _kinds(union: msi.UnionType) -> msi.LiteralType:
    """A tagged union's kinds, as the values its tag field may take."""
    return msi.LiteralType(tuple(t.tag for t in union.types if isinstance(t, msi.StructType)))


def _chosen(node: msi.Type | None, value: Any) -> msi.Type | None:
    """The member of an optional, or of a tagged union, that ``value`` is; a union it picks none of stays."""
    if not isinstance(node, msi.UnionType):
        return node
    members = [t for t in node.types if not isinstance(t, msi.NoneType)]
    if len(members) == 1:
        return members[0]
    kind = value.get(_tag_field(node)) if isinstance(value, dict) else None
    by_kind = {t.tag: t for t in members if isinstance(t, msi.StructType)}
    return by_kind.get(kind, node) if isinstance(kind, str) else node


def _at(document: Any, path: str) -> tuple[msi.Type | None, Any, str]:
    """The declared type at a msgspec path (a tag field's: its kinds), the value there, and the last key."""
    node: msi.Type | None = msi.type_info(Scenario)
    value, name = document, ""
    for key, index in _PATH_SEGMENT.findall(path):
        node = _chosen(node, value)
        if key:
            fields = {f.encode_name: f.type for f in getattr(node, "fields", ())}
            node = _kinds(node) if key == _tag_field(node) else fields.get(key)
            name, value = key, value.get(key, _ABSENT) if isinstance(value, dict) else _ABSENT
            continue
        position = int(index)
        if isinstance(node, msi.ListType):
            node = node.item_type
        else:
            items = node.item_types if isinstance(node, msi.TupleType) else ()
            node = items[position] if position < len(items) else None
        value = value[position] if isinstance(value, list) and position < len(value) else _ABSENT
    return node, value, name


def _unit(node: msi.FloatType | msi.IntType, name: str) -> str:
    """A number's unit: from its time bound, from the end of its key, or the paper's gain's."""
    if node.le in _TIME_BOUNDS:
        return _TIME_BOUNDS[node.le]
    return next((unit for suffix, unit in _UNIT_SUFFIXES if name.endswith(suffix)), _GAIN_UNITS.get(name, ""))


def _bounds(node: msi.FloatType | msi.IntType) -> str:
    """A number's range in words (``> 0``, ``in [0, 1e+09]``), or ``""`` when it has none."""
    low, high = (node.gt if node.gt is not None else node.ge), (node.lt if node.lt is not None else node.le)
    high = None if high == _FLOAT_MAX else high
    opening, closing = "(" if node.gt is not None else "[", ")" if node.lt is not None else "]"
    if low is not None and high is not None:
        return f"in {opening}{low:g}, {high:g}{closing}"
    if low is not None:
        return f"{'>' if node.gt is not None else '>='} {low:g}"
    return f"{'<' if node.lt is not None else '<='} {high:g}" if high is not None else ""


def _expected(node: msi.Type | None, name: str) -> str | None:
    """What a key takes, in words, with a number's range and unit; None for a type not described here."""
    node = _chosen(node, _ABSENT)
    if isinstance(node, msi.FloatType) and node.ge == 0.0 and node.le == 1.0:
        return "a probability in [0, 1]"
    if isinstance(node, msi.FloatType | msi.IntType):
        noun = "a whole number" if isinstance(node, msi.IntType) else "a number"
        noun = "a finite number" if node.le == _FLOAT_MAX else noun
        return " ".join(part for part in (noun, _bounds(node), _unit(node, name)) if part)
    if isinstance(node, msi.LiteralType):
        return "one of " + ", ".join(map(repr, node.values))
    if isinstance(node, msi.TupleType):
        items = {_expected(item, name) for item in node.item_types}
        each = f", each {items.pop()}" if len(items) == 1 and None not in items else ""
        return f"a list of {len(node.item_types)} values{each}"
    if isinstance(node, msi.UnionType) and _tag_field(node):
        return f"a table with {_tag_field(node)} = " + " | ".join(map(repr, _kinds(node).values))
    words = {msi.BoolType: "true or false", msi.StrType: "a string", msi.ListType: "a list",
             msi.StructType: "a table"}
    return words.get(type(node))


def _shown(value: Any) -> str:
    """A value as a message quotes it, cut short when long."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _did_you_mean(word: str, choices: Sequence[str]) -> str:
    """``"; did you mean 'K2'?"`` for the choice closest to ``word`` (letter case aside), or ``""``."""
    folded = {str(choice).lower(): str(choice) for choice in choices}
    close = difflib.get_close_matches(word.lower(), list(folded), n=1, cutoff=0.6)
    return f"; did you mean {folded[close[0]]!r}?" if close else ""


def _unknown_key(document: Any, path: str, name: str) -> str:
    """Why ``name`` is not a key of the table at ``path``: the key it is close to and the keys there are."""
    node, value, _ = _at(document, path)
    table = _chosen(node, value)
    if not isinstance(table, msi.StructType):
        return "unknown key"
    keys = [f.encode_name for f in table.fields]
    where = (_dotted(path) or "the top level") + (f" of kind {table.tag!r}" if table.tag_field else "")
    reason = f"unknown key{_did_you_mean(name, keys)} ({where} takes {', '.join(keys) or 'no other key'})"
    owners = [t.tag for t in getattr(node, "types", ()) if isinstance(t, msi.StructType)
              and name in {f.encode_name for f in t.fields}]
    return reason + (f"; {name} belongs to kind {' or '.join(map(repr, owners))}" if owners else "")


def _wrong_value(document: Any, path: str, msgspec_reason: str) -> str:
    """A value of the wrong type, out of range, or not one of the choices: what the key takes instead."""
    node, value, name = _at(document, path)
    expected = _expected(node, name)
    if expected is None:
        return msgspec_reason
    chosen = _chosen(node, value)
    shown = f", not {_shown(value)}" if value is not _ABSENT else ""
    if isinstance(chosen, msi.LiteralType) and isinstance(value, str):
        return f"unknown {name} {value!r}{_did_you_mean(value, chosen.values)} (must be {expected})"
    reason = f"must be {expected}{shown}"
    bound = getattr(chosen, "le", None)
    if bound in _TIME_BOUNDS and isinstance(value, int | float) and value > bound:
        reason += f" ({bound:g} {_TIME_BOUNDS[bound]} is {_TIME_BOUND_WHY})"
    return reason


def _explain(error: msgspec.ValidationError, document: Any) -> tuple[str, str]:
    """Split a msgspec validation error into (dotted key, reason), the reason in the scenario's terms."""
    text = str(error)
    match = _MSGSPEC_PATH.match(text)
    # At the top level msgspec names no path.
    reason, path = (match["reason"], match["path"]) if match else (text, "")
    key = _dotted(path)
    unknown = _UNKNOWN_FIELD.match(reason)
    missing = _MISSING_FIELD.match(reason)
    prefixed = _FIELD_PREFIX.match(reason)
    if unknown:
        name, reason = unknown["name"], _unknown_key(document, path, unknown["name"])
    elif missing:
        # msgspec names the table that lacks the key; the key itself is what the user has to add.
        name = missing["name"]
        kinds = _at(document, f"{path}.{name}")[0]
        reason = "missing (required)"
        if isinstance(kinds, msi.LiteralType):  # a tagged table without its kind
            reason += f": {_expected(kinds, name)}"
    elif prefixed:
        name, reason = prefixed["name"], prefixed["reason"]
    elif reason.startswith("Expected ") or _NOT_A_CHOICE.match(reason):
        return key, _wrong_value(document, path, reason)
    else:
        return key, reason
    return (f"{key}.{name}" if key else name), reason


def parse_override(text: str) -> tuple[list[str | int], Any]:
    """Parse one ``--set KEY=VALUE`` argument.

    Parameters
    ----------
    text : str
        ``dotted.key=value``; the value is read as a TOML value (``5``, ``1e5``, ``true``, ``[0.1, 10]``,
        ``{kind = "ramp"}``, ``"text"``), and taken as a bare string when it is not valid TOML, so that
        ``controller.feedback=continuous`` works without quotes. A numeric key segment indexes a list.

    Returns
    -------
    tuple
        The key path and the value.

    Raises
    ------
    ValueError
        When the argument has no ``=`` or an empty key segment.
    """
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ValueError(f"--set {text!r}: expected KEY=VALUE, for example controller.K2=5")
    segments = key.split(".")
    if any(not s for s in segments):
        raise ValueError(f"--set {text!r}: empty segment in key {key!r}")
    try:
        value = tomllib.loads(f"value = {raw.strip()}")["value"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    path: list[str | int] = [int(s) if s.isdigit() else s for s in segments]
    return path, value


def apply_override(document: dict[str, Any], path: list[str | int], value: Any) -> None:
    """Set ``value`` at ``path`` inside a decoded TOML document, creating tables as needed.

    Parameters
    ----------
    document : dict
        The raw TOML document, modified in place.
    path : list of str or int
        Key path; integers index lists.
    value : Any
        The new value.

    Raises
    ------
    ValueError
        When the path runs through a value that is neither a table nor a list, or past a list's end.
    """
    node: Any = document
    for depth, segment in enumerate(path[:-1]):
        shown = ".".join(map(str, path[: depth + 1]))
        if isinstance(segment, int):
            if not isinstance(node, list) or segment >= len(node):
                raise ValueError(f"{shown}: no list element {segment} to override")
            node = node[segment]
        else:
            if not isinstance(node, dict):
                raise ValueError(f"{shown}: cannot set a key inside a value that is not a table")
            node = node.setdefault(segment, {})
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(node, list) or last >= len(node):
            raise ValueError(f"{'.'.join(map(str, path))}: no list element {last} to override")
        node[last] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ValueError(f"{'.'.join(map(str, path))}: cannot set a key inside a value that is not a table")


def scenario_from_document(document: dict[str, Any], source: str, default_name: str = "") -> Scenario:
    """Validate a decoded document into a :class:`Scenario`.

    Parameters
    ----------
    document : dict
        The TOML document with any overrides applied.
    source : str
        How to name the origin of the document in errors.
    default_name : str
        Scenario name to use when the document has none.

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ConfigError
        On the first decoding error, or listing every semantic error.
    """
    if default_name and "name" not in document:
        document = {**document, "name": default_name}
    try:
        scenario = msgspec.convert(document, Scenario)
    except msgspec.ValidationError as error:
        key, reason = _explain(error, document)
        raise ConfigError(source, key, reason) from None
    problems = semantic_errors(scenario)
    if problems:
        key, reason = problems[0]
        extra = "".join(f"\n  {k}: {r}" for k, r in problems[1:])
        raise ConfigError(source, key, reason + extra)
    return scenario


def revalidate_scenario(scenario: Scenario, source: str) -> Scenario:
    """Validate a scenario that did not come from a scenario file as strictly as if it had.

    A recording's metadata holds a scenario that was decoded into a :class:`Scenario` but not checked
    against :func:`common.config.semantic_errors`; a damaged or hand-made file can hold any numbers there.

    Parameters
    ----------
    scenario : Scenario
        The scenario to check.
    source : str
        How to name its origin in errors, e.g. ``"run.mcap: scenario metadata"``.

    Returns
    -------
    Scenario
        The scenario, validated again from its plain data.

    Raises
    ------
    ConfigError
        As :func:`scenario_from_document` does.
    """
    return scenario_from_document(msgspec.to_builtins(scenario), source)


def load_scenario(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Scenario:
    """Read, override and validate a scenario file.

    Parameters
    ----------
    path : str or Path
        The TOML scenario file.
    overrides : sequence of str
        ``KEY=VALUE`` strings, applied in order (see :func:`parse_override`).

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ConfigError
        When the file cannot be read or parsed, an override is malformed, or validation fails.
    """
    path = Path(path)
    return scenario_from_text(_read(path), overrides, str(path), default_name=path.stem)


def load_scenarios(path: str | Path, override_lists: Sequence[Sequence[str]]) -> list[Scenario | ConfigError]:
    """Load one scenario file under each of many override lists, as :func:`load_scenario` loads each.

    The file is read and parsed once, and an override text given to several runs is parsed once; each
    run then gets its own copy of the document. A sweep's 256 combinations load in a fifth of the time
    that 256 calls of :func:`load_scenario` take (each parses the file and three override values).

    Parameters
    ----------
    path : str or Path
        The TOML scenario file.
    override_lists : sequence of sequence of str
        One list of ``KEY=VALUE`` strings per scenario.

    Returns
    -------
    list of Scenario or ConfigError
        Per override list, the validated scenario, or the error :func:`load_scenario` would raise.
    """
    path = Path(path)
    try:
        document = _parsed(_read(path), str(path))
    except ConfigError as error:
        return [error] * len(override_lists)
    parsed: dict[str, tuple[list[str | int], Any] | str] = {}
    loaded: list[Scenario | ConfigError] = []
    for overrides in override_lists:
        try:
            loaded.append(_overridden(_copied(document), overrides, str(path), path.stem, parsed))
        except ConfigError as error:
            loaded.append(error)
    return loaded


def _read(path: Path) -> str:
    """A scenario file's text, or the ConfigError that says why it cannot be read."""
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(str(path), "", "no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(str(path), "", f"cannot read the file: {error}") from None


def _parsed(text: str, source: str) -> dict[str, Any]:
    """The TOML document of a scenario's text, or the ConfigError that says why it is not TOML."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(source, "", f"invalid TOML: {error}") from None
    except RecursionError:
        raise ConfigError(source, "", "invalid TOML: nested too deeply to read") from None


def _copied(value: Any) -> Any:
    """A copy of a decoded TOML value whose tables and lists are new (the leaves are immutable)."""
    if isinstance(value, dict):
        return {key: _copied(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_copied(item) for item in value]
    return value


def _overridden(document: dict[str, Any], overrides: Sequence[str], source: str, default_name: str,
                parsed: dict[str, tuple[list[str | int], Any] | str]) -> Scenario:
    """Apply overrides to a document of its own and validate it; ``parsed`` keeps each override parsed."""
    if overrides:
        source = f"{source} (with --set {' --set '.join(overrides)})"
        for override in overrides:
            if override not in parsed:
                try:
                    parsed[override] = parse_override(override)
                except ValueError as error:
                    parsed[override] = str(error)
            found = parsed[override]
            if isinstance(found, str):
                raise ConfigError(source, "", found)
            key_path, value = found
            try:
                # The value is copied: a later override may set a key inside a table it holds.
                apply_override(document, key_path, _copied(value))
            except ValueError as error:
                raise ConfigError(source, "", str(error)) from None
    return scenario_from_document(document, source, default_name=default_name)


def scenario_from_text(text: str, overrides: list[str] | tuple[str, ...] = (), source: str = "<text>",
                       default_name: str = "") -> Scenario:
    """Parse, override and validate a scenario given as TOML text.

    Parameters
    ----------
    text : str
        The scenario, as a scenario file holds it.
    overrides : sequence of str
        ``KEY=VALUE`` strings, applied in order (see :func:`parse_override`).
    source : str
        How to name the origin of the text in errors (a file's path).
    default_name : str
        The scenario's name when the text gives none.

    Returns
    -------
    Scenario
        The validated scenario.

    Raises
    ------
    ConfigError
        When the text is not TOML, an override is malformed, or validation fails.
    """
    return _overridden(_parsed(text, source), overrides, source, default_name, {})


def toml_value(value: Any) -> str:
    """A value written as TOML, as :func:`parse_override` reads it back.

    Parameters
    ----------
    value : Any
        A bool, number, string, list or tuple, or mapping (an inline table) of those.

    Returns
    -------
    str
        Its TOML text, e.g. ``5``, ``1e-05``, ``"held"``, ``[0.1, 10.0]``, ``{kind = "sine"}``.

    Raises
    ------
    TypeError
        For a value TOML cannot hold (None, among others).
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # JSON's escapes are TOML's (no control characters)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(toml_value(item) for item in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {toml_value(v)}" for k, v in value.items()
                               if v is not None) + "}"
    raise TypeError(f"{value!r} ({type(value).__name__}) has no TOML form")


def _toml_key(key: str) -> str:
    """A key bare when TOML allows it, else quoted."""
    return key if _BARE_KEY.fullmatch(key) else json.dumps(key, ensure_ascii=False)


def scenario_toml(scenario: Scenario) -> str:
    """A scenario as the text of a scenario file that loads back to the same scenario.

    Parameters
    ----------
    scenario : Scenario
        Any scenario (a key without a value, None, is left out: it takes its default).

    Returns
    -------
    str
        TOML, one top-level key per line (tables inline).
    """
    return toml_document(msgspec.to_builtins(scenario))


def toml_document(document: Mapping[str, Any]) -> str:
    """A TOML document with one line per top-level key, its tables inline.

    Parameters
    ----------
    document : mapping
        Keys and values as :func:`toml_value` takes them (a None value is left out).

    Returns
    -------
    str
        The document's text.
    """
    return "".join(f"{_toml_key(str(key))} = {toml_value(value)}\n" for key, value in document.items()
                   if value is not None)
