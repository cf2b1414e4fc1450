"""Reading a scenario file: TOML, command-line overrides, and errors that name file, key and reason."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import msgspec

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
#: ``__post_init__`` checks (common.config) start their message with the field they are about.
_FIELD_PREFIX = re.compile(r"^(?P<name>[A-Za-z_]\w*): (?P<reason>.*)$", re.DOTALL)


#: msgspec's words for the time bounds of common.config, and what they mean.
_TIME_BOUND_WHY = "(about 31.7 years), so that every time of the run fits in integer nanoseconds"
_TIME_BOUNDS = {
    f"Expected `float` <= {MAX_TIME_S!r}": f"must be at most {MAX_TIME_S:g} s {_TIME_BOUND_WHY}",
    f"Expected `float` <= {MAX_TIME_S * 1e3!r}": f"must be at most {MAX_TIME_S * 1e3:g} ms {_TIME_BOUND_WHY}",
}


def _dotted(path: str) -> str:
    """Turn msgspec's ``.a.b[0].c`` into ``a.b[0].c``."""
    return path[1:] if path.startswith(".") else path


def _explain(error: msgspec.ValidationError) -> tuple[str, str]:
    """Split a msgspec validation error into (dotted key, reason)."""
    text = str(error)
    match = _MSGSPEC_PATH.match(text)
    # At the top level msgspec names no path.
    reason, key = (match["reason"], _dotted(match["path"])) if match else (text, "")
    unknown = _UNKNOWN_FIELD.match(reason)
    missing = _MISSING_FIELD.match(reason)
    prefixed = _FIELD_PREFIX.match(reason)
    if unknown:
        name, reason = unknown["name"], "unknown key"
    elif missing:
        # msgspec names the table that lacks the key; the key itself is what the user has to add.
        name, reason = missing["name"], "missing (required)"
    elif prefixed:
        name, reason = prefixed["name"], prefixed["reason"]
    elif reason in _TIME_BOUNDS:
        return key, _TIME_BOUNDS[reason]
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
        key, reason = _explain(error)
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
    source = str(path)
    try:
        document = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(source, "", "no such file") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(source, "", f"cannot read the file: {error}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(source, "", f"invalid TOML: {error}") from None
    except RecursionError:
        raise ConfigError(source, "", "invalid TOML: nested too deeply to read") from None
    if overrides:
        source = f"{path} (with --set {' --set '.join(overrides)})"
        for text in overrides:
            try:
                key_path, value = parse_override(text)
                apply_override(document, key_path, value)
            except ValueError as error:
                raise ConfigError(source, "", str(error)) from None
    return scenario_from_document(document, source, default_name=path.stem)
