"""Configuration fuzzing (issue 6, item 2): invalid scenario and zenoh files give exit 2, never a traceback.

Scenario files are the paper example with one hypothesis-chosen mutation: an unknown key at any depth, a
value of the wrong type, a negative, zero, NaN, infinite or huge number, a value out of its documented
range, an unknown kind, broken TOML text, or bytes that are not UTF-8. Each goes through
``teleop-scenario run`` in process, and must exit 2 with a message that names the file and (when the
TOML itself decodes) the key, and no exception may escape. A mutation that happens to leave a valid
scenario (``load_scenario`` accepts it) is skipped, never run.

Zenoh configuration files are a small valid JSON5 configuration with one mutation (unknown keys, wrong
types, broken text, bad bytes, a wrong file extension); each must make a station exit 2 naming the file
and the reason, before it opens any session.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import math
import re
import subprocess
import sys
import tomllib
import typing
from pathlib import Path

import msgspec
import pytest
import zenoh
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import common.config
from common.config import Scenario
from common.scenario_file import ConfigError, load_scenario, toml_document
from master_station.station import main as master_main
from runtime.transport import free_loopback_port
from scenarios.cli import main as scenario_main
from tests.conftest import PAPER

PAPER_DOC = tomllib.loads(PAPER.read_text())

# -- the schema, for telling unknown keys from known ones and checking that an error names a real key ----


def _struct_types(tp: object) -> list[type]:
    """The Struct types a field type can hold (through unions and optionals)."""
    if isinstance(tp, type) and issubclass(tp, msgspec.Struct):
        return [tp]
    return [s for arg in typing.get_args(tp) for s in _struct_types(arg)]


def _element_types(tp: object) -> list[object]:
    """What a list or tuple field holds, through unions."""
    origin = typing.get_origin(tp)
    if origin in (list, tuple):
        return list(typing.get_args(tp))
    return [e for arg in typing.get_args(tp) for e in _element_types(arg)] if origin else []


def _schema_has(key: str) -> bool:
    """Whether a dotted key (``a.b[0].c``) is a place the scenario schema defines."""
    types: list[object] = [Scenario]
    for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", key):
        if index:
            types = [e for t in types for e in _element_types(t)]
        else:
            structs = [s for t in types for s in _struct_types(t)]
            if name == "kind" and any(s.__struct_config__.tag_field == "kind" for s in structs):
                types = [str]  # the tag of a tagged union
                continue
            types = [f.type for s in structs for f in msgspec.structs.fields(s) if f.name == name]
        if not types:
            return False
    return True


def _document_has(document: object, key: str) -> bool:
    node = document
    for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", key):
        if index and isinstance(node, list) and int(index) < len(node):
            node = node[int(index)]
        elif name and isinstance(node, dict) and name in node:
            node = node[name]
        else:
            return False
    return True


KNOWN_NAMES = {name for obj in vars(common.config).values()
               if isinstance(obj, type) and issubclass(obj, msgspec.Struct)
               for name in obj.__struct_fields__} | {"kind"}
NAMES = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_0123456789", min_size=1, max_size=12).filter(
    lambda n: n not in KNOWN_NAMES)
#: Printable text: TOML strings cannot hold raw control characters, and the writer does not escape them.
TEXT = st.text(alphabet=st.characters(exclude_categories=("Cc", "Cs")), max_size=12)

# -- paths into the paper example -------------------------------------------------------------------------

KeyPath = tuple[str | int, ...]


def _walk(node: object, path: KeyPath = ()) -> typing.Iterator[tuple[KeyPath, object]]:
    yield path, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _walk(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _walk(v, (*path, i))


def dotted(path: KeyPath) -> str:
    text = ""
    for part in path:
        text += f"[{part}]" if isinstance(part, int) else (f".{part}" if text else part)
    return text


def _set(document: dict, path: KeyPath, value: object) -> dict:
    document = json.loads(json.dumps(document))  # a deep copy (the paper example is plain JSON data)
    node = document
    for part in path[:-1]:
        node = node[part]
    node[path[-1]] = value
    return document


#: Valid additions to the paper example that reach deeper tables: a burst-loss model, a schedule entry
#: and a sum of environment terms (each checked to be valid on its own).
DEEPER = [
    (("link", "master_to_slave", "gilbert_elliott"), {"p": 0.01}),
    (("link", "slave_to_master", "schedule"), [{"at_s": 1.0, "delay_ms": 2.0}]),
    (("environment",), {"kind": "sum", "terms": [{"kind": "constant", "force_N": 1.0},
                                                 {"kind": "wall", "position_m": 0.3}]}),
    (("safety",), {"watchdog_ms": 50.0}),
    (("limits",), {"position_bound_m": 100.0}),
]
BASES = [PAPER_DOC] + [_set(PAPER_DOC, path, value) for path, value in DEEPER]

#: Durations and the rate: infinite or overflowing values for them are tested on their own, below.
TICK_KEYS = {"duration_s", "timing.rate_hz", "controller.period_s", "controller.estimation_s"}
BAD_NUMBERS = [-1.0, 0.0, -0.0, math.nan, -math.inf, -1e300, 1e300, -(10**30), 10**30, 10**400, -5e-324]
HUGE = [math.inf, 1.7976931348623157e308]

# -- the mutations ------------------------------------------------------------------------------------------


class Mutation(typing.NamedTuple):
    label: str
    document: dict | None  # the decoded document; None when the text itself is broken
    text: bytes
    key: str | None = None  # the key the error must name, when the mutation determines it


def _of(label: str, document: dict, key: str | None = None) -> Mutation:
    return Mutation(label, document, toml_document(document).encode(), key)


@st.composite
def unknown_key(draw: st.DrawFn) -> Mutation:
    base = draw(st.sampled_from(BASES))
    tables = [p for p, v in _walk(base) if isinstance(v, dict)]
    table, name = draw(st.sampled_from(tables)), draw(NAMES)
    document = _set(base, (*table, name), draw(st.one_of(st.integers(), TEXT, st.just({}))))
    return _of(f"unknown key {dotted((*table, name))}", document, dotted((*table, name)))


def _wrong_for(value: object) -> st.SearchStrategy:
    if isinstance(value, dict):
        return st.one_of(st.integers(), TEXT, st.booleans(), st.lists(st.integers(), max_size=2))
    if isinstance(value, list):
        return st.one_of(st.integers(), TEXT, st.booleans(), st.just({"a": 1}))
    if isinstance(value, str):
        return st.one_of(st.integers(), st.floats(allow_nan=False), st.booleans(), st.just([]), st.just({}))
    if isinstance(value, int) and not isinstance(value, bool):  # an int field refuses floats too
        return st.one_of(st.floats(allow_nan=False), TEXT, st.booleans(), st.just([1]), st.just({}))
    return st.one_of(TEXT, st.booleans(), st.just([1.0]), st.just({"a": 1.0}))  # a float takes ints


@st.composite
def wrong_type(draw: st.DrawFn) -> Mutation:
    base = draw(st.sampled_from(BASES))
    path, value = draw(st.sampled_from([(p, v) for p, v in _walk(base) if p]))
    document = _set(base, path, draw(_wrong_for(value)))
    return _of(f"wrong type at {dotted(path)}", document, dotted(path))


@st.composite
def bad_number(draw: st.DrawFn) -> Mutation:
    base = draw(st.sampled_from(BASES))
    numbers = [p for p, v in _walk(base) if isinstance(v, int | float) and not isinstance(v, bool)]
    path = draw(st.sampled_from(numbers))
    choices = BAD_NUMBERS + ([] if dotted(path) in TICK_KEYS else HUGE)
    document = _set(base, path, draw(st.one_of(st.sampled_from(choices), st.floats(max_value=0.0))))
    return _of(f"bad number at {dotted(path)}", document)


#: Values outside the documented range of a key, which the error must name.
OUT_OF_RANGE = {
    ("link", "master_to_slave", "loss"): st.floats(min_value=1.0, exclude_min=True, allow_infinity=False),
    ("link", "slave_to_master", "duplicate"): st.floats(max_value=0.0, exclude_max=True,
                                                        allow_infinity=False),
    ("link", "master_to_slave", "reorder_gap"): st.integers(max_value=0),
    ("link", "slave_to_master", "delay_ms"): st.floats(max_value=0.0, exclude_max=True),
    ("controller", "estimation_s"): st.sampled_from([0.01, 0.02, 0.5, 3.0]),  # not below T = 0.01 s
    ("plant", "slave_mass_kg"): st.one_of(st.floats(min_value=10.0, exclude_min=True, max_value=1e9),
                                          st.floats(min_value=1e-9, max_value=0.1, exclude_max=True)),
    ("controller", "mass_range_kg"): st.tuples(st.floats(0.2, 100.0), st.floats(0.01, 0.19)).map(list),
    ("operator", "lag_s"): st.floats(max_value=0.0),
    ("controller", "feedback"): TEXT.filter(lambda t: t not in ("held", "continuous")),
    ("environment", "kind"): TEXT.filter(lambda t: t not in ("none", "constant", "step", "sine", "wall",
                                                             "sum")),
    ("operator", "reference", "kind"): TEXT.filter(lambda t: t not in ("step", "ramp", "sine", "waypoints")),
    ("link", "master_to_slave", "jitter_distribution"): TEXT.filter(
        lambda t: t not in ("uniform", "normal", "pareto")),
}


@st.composite
def out_of_range(draw: st.DrawFn) -> Mutation:
    path = draw(st.sampled_from(sorted(OUT_OF_RANGE)))
    document = _set(PAPER_DOC, path, draw(OUT_OF_RANGE[path]))
    return _of(f"out of range or unknown kind at {dotted(path)}", document, dotted(path))


#: Snippets that break TOML wherever they land (or, sometimes, do not).
SNIPPETS = ["=", "= =", "[", "]", "{", "}", '"', "'", "\n[[x]]\n", "\nduration_s = 1.0\n", "\n=\n", "#", ",",
            "\\", "\x00", "\x7f", "\ufeff", "1e400", "9" * 30, "nan", "-inf", "\n[timing]\n", "\r", "."]


@st.composite
def broken_text(draw: st.DrawFn) -> Mutation:
    text = toml_document(draw(st.sampled_from(BASES)))
    at = draw(st.integers(0, len(text)))
    match draw(st.sampled_from(["insert", "delete", "truncate", "duplicate line"])):
        case "insert":
            text = text[:at] + draw(st.one_of(st.sampled_from(SNIPPETS), TEXT)) + text[at:]
        case "delete":
            text = text[:at] + text[at + draw(st.integers(1, 20)):]
        case "truncate":
            text = text[:at]
        case _:
            lines = text.splitlines(keepends=True)
            line = draw(st.sampled_from(lines))
            text = text + line
    return Mutation("broken TOML text", None, text.encode())


BAD_BYTES = [b"\xff", b"\xfe\xff", b"\xc0\x80", b"\xed\xa0\x80", b"\xe2\x82", b"\x80",
             b"\xf8\x88\x80\x80\x80"]


@st.composite
def not_utf8(draw: st.DrawFn) -> Mutation:
    data = toml_document(draw(st.sampled_from(BASES))).encode()
    at = draw(st.integers(0, len(data)))
    return Mutation("not UTF-8", None, data[:at] + draw(st.sampled_from(BAD_BYTES)) + data[at:])


MUTATIONS = st.one_of(unknown_key(), wrong_type(), bad_number(), out_of_range(), broken_text(), not_utf8())


def _run(argv: list[str], entry: typing.Callable[[list[str]], int]) -> tuple[int, str]:
    """Call a command's main in process; its exit code and standard error (nothing may escape)."""
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        code = entry(argv)
    return code, err.getvalue()


_counter = itertools.count()


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fuzz_config")


# -- scenario files ---------------------------------------------------------------------------------------


def test_the_mutations_start_from_valid_scenarios(scratch: Path) -> None:
    # Otherwise a mutation could be blamed for an error that was there before it.
    for base in BASES:
        path = scratch / f"base-{next(_counter)}.toml"
        path.write_text(toml_document(base))
        assert tomllib.loads(path.read_text()) == base
        load_scenario(path)


@settings(max_examples=1_000, deadline=None)
@given(mutation=MUTATIONS)
def test_invalid_scenario_files_exit_2_naming_file_key_and_reason(scratch: Path, mutation: Mutation) -> None:
    path = scratch / f"case-{next(_counter)}.toml"
    path.write_bytes(mutation.text)
    try:
        load_scenario(path)
        valid = True
    except ConfigError as error:
        valid, problem = False, error
    assume(not valid)  # a mutation that happens to be harmless is not run (valid runs take seconds)
    out = scratch / f"out-{next(_counter)}"
    code, err = _run(["run", str(path), "--mode", "offline", "--out", str(out), "--no-report", "--quiet"],
                     scenario_main)
    assert code == 2, err
    assert err.startswith(f"teleop-scenario: error: {path}"), err
    assert "Traceback" not in err
    assert not (out / "summary.json").exists()
    try:
        document = tomllib.loads(mutation.text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError):
        # The file cannot be decoded at all: it is the file, and the reason, that the message names.
        assert problem.key == "" and problem.reason, err
        return
    # The message names a key, one that the file or the schema has: a user can find what to fix.
    if problem.key:
        assert f"{path}: {problem.key}: " in err, err
        assert _document_has(document, problem.key) or _schema_has(problem.key), problem.key
    else:
        # msgspec reports a problem of the top-level table without a path; the reason names the key.
        named = re.findall(r"`([^`]*)`", problem.reason)
        assert named and all(n in document or _schema_has(n) for n in named), err
    if mutation.key is not None:
        if "." in mutation.key or "[" in mutation.key:
            assert problem.key == mutation.key, (mutation.label, err)
        else:
            named = re.findall(r"`([^`]*)`", problem.reason)
            assert mutation.key in (problem.key, *named), (mutation.label, err)


@pytest.mark.parametrize("key", sorted(TICK_KEYS))
@pytest.mark.parametrize("value", ["inf", "1.7976931348623157e308"])
def test_an_infinite_or_overflowing_duration_or_rate_exits_2(scratch: Path, key: str, value: str) -> None:
    path = scratch / f"tick-{next(_counter)}.toml"
    table, _, name = key.rpartition(".")
    document = _set(PAPER_DOC, (table, name) if table else (name,), float(value))
    path.write_text(toml_document(document))
    code, err = _run(["run", str(path), "--mode", "offline", "--out", str(scratch / "never"), "--quiet"],
                     scenario_main)
    assert code == 2 and str(path) in err and key in err


@pytest.mark.parametrize("opening", ["[", "{a = "])
def test_deeply_nested_toml_exits_2(scratch: Path, opening: str) -> None:
    path = scratch / f"deep-{next(_counter)}.toml"
    closing = "]" if opening == "[" else "}"
    path.write_text("duration_s = 1.0\nx = " + opening * 5000 + "1" + closing * 5000 + "\n")
    code, err = _run(["run", str(path), "--mode", "offline", "--out", str(scratch / "never"), "--quiet"],
                     scenario_main)
    assert code == 2 and str(path) in err


# -- zenoh configuration files -------------------------------------------------------------------------------

ZENOH_BASE = {
    "mode": "peer",
    "connect": {"endpoints": []},
    "listen": {"endpoints": ["tcp/127.0.0.1:0"]},
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    "transport": {"unicast": {"lowlatency": False, "max_links": 1}},
    "queries_default_timeout": 10000,
}


class ZenohMutation(typing.NamedTuple):
    label: str
    suffix: str
    text: bytes


def _json5(document: object) -> bytes:
    return json.dumps(document, ensure_ascii=False).encode()


@st.composite
def zenoh_mutations(draw: st.DrawFn) -> ZenohMutation:
    tables = [p for p, v in _walk(ZENOH_BASE) if isinstance(v, dict)]
    leaves = [(p, v) for p, v in _walk(ZENOH_BASE) if p and not isinstance(v, dict)]
    kind = draw(st.sampled_from(["unknown key", "wrong type", "bad endpoint", "broken text", "not UTF-8",
                                 "extension"]))
    text = _json5(ZENOH_BASE)
    suffix = ".json5"
    if kind == "unknown key":
        table = draw(st.sampled_from(tables))
        text = _json5(_set(ZENOH_BASE, (*table, "zz_" + draw(NAMES)), draw(st.integers())))
    elif kind == "wrong type":
        path, value = draw(st.sampled_from(leaves))
        wrong = {bool: st.one_of(TEXT, st.integers(), st.just([])),
                 str: st.one_of(st.integers(), st.booleans(), st.just([])),
                 list: st.one_of(st.integers(), st.booleans(), st.just({"peer": 5})),
                 int: st.one_of(TEXT, st.booleans(), st.just([]), st.integers(max_value=-1))}[type(value)]
        text = _json5(_set(ZENOH_BASE, path, draw(wrong)))
    elif kind == "bad endpoint":
        endpoint = draw(st.one_of(TEXT.filter(lambda t: "/" not in t), st.sampled_from(
            ["tcp/", "/127.0.0.1:7447", "tcp127.0.0.1:7447", "tcp/127.0.0.1:7447?", "tcp/[::1"])))
        text = _json5(_set(ZENOH_BASE, ("connect", "endpoints"), [endpoint]))
    elif kind == "broken text":
        raw = text.decode()
        at = draw(st.integers(0, len(raw)))
        raw = draw(st.sampled_from([raw[:at], raw[:at] + draw(st.sampled_from(
            ["{", "}", "[", ":", ",,", '"', "/*", "\x00", "1e400", "'"])) + raw[at:]]))
        text = raw.encode()
    elif kind == "not UTF-8":
        at = draw(st.integers(0, len(text)))
        text = text[:at] + draw(st.sampled_from(BAD_BYTES)) + text[at:]
    else:
        suffix = draw(st.sampled_from(["", ".txt", ".toml", ".JSON5", ".json5.bak"]))
    return ZenohMutation(kind, suffix, text)


def _zenoh_accepts(path: Path) -> bool:
    try:
        zenoh.Config.from_file(str(path))
    except zenoh.ZError:
        return False
    except BaseException as error:  # a panic in zenoh's parser (pyo3's PanicException) is no Exception
        if type(error).__name__ != "PanicException":
            raise
        return False
    return True


def _station(config: Path) -> tuple[int, str]:
    return _run(["--config", str(PAPER), "--zenoh-config", str(config), "-l", "tcp/127.0.0.1:0", "--quiet"],
                master_main)


def test_the_zenoh_mutations_start_from_a_valid_configuration(scratch: Path) -> None:
    path = scratch / "zenoh-base.json5"
    path.write_bytes(_json5(ZENOH_BASE))
    zenoh.Config.from_file(str(path))


@settings(max_examples=400, deadline=None)
@given(mutation=zenoh_mutations())
def test_invalid_zenoh_configuration_exits_2_naming_file_and_reason(scratch: Path,
                                                                    mutation: ZenohMutation) -> None:
    path = scratch / f"zenoh-{next(_counter)}{mutation.suffix}"
    path.write_bytes(mutation.text)
    # A valid configuration would start the station, which then waits for its peer forever.
    assume(not _zenoh_accepts(path))
    code, err = _station(path)
    assert code == 2, err
    prefix = f"teleop-master: error: {path}: "
    assert err.startswith(prefix) and err[len(prefix):].strip(), err
    assert "Traceback" not in err


@pytest.mark.parametrize("what", ["missing", "directory"])
def test_an_unreadable_zenoh_configuration_exits_2(scratch: Path, what: str) -> None:
    path = scratch / f"zenoh-{what}-{next(_counter)}.json5"
    if what == "directory":
        path.mkdir()
    code, err = _station(path)
    assert code == 2 and err.startswith(f"teleop-master: error: {path}: ") and "Traceback" not in err, err


def test_a_deeply_nested_zenoh_configuration_exits_2_instead_of_crashing(scratch: Path) -> None:
    # zenoh's JSON5 parser overflows its stack on this (about 40 000 levels): a segmentation fault, so
    # the station runs in its own process here.
    path = scratch / "zenoh-deep.json5"
    path.write_text("{ a: " + "[" * 100_000 + "]" * 100_000 + " }")
    result = subprocess.run(
        [sys.executable, "-m", "master_station.station", "--config", str(PAPER), "--zenoh-config", str(path),
         "-l", "tcp/127.0.0.1:0", "--quiet"], capture_output=True, text=True, timeout=120, check=False)
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert f"{path}: nested more than" in result.stderr and "Traceback" not in result.stderr


def test_a_session_that_the_configuration_file_keeps_from_opening_names_the_file(scratch: Path) -> None:
    # Nothing listens on the port, and the file asks to give up rather than retry.
    path = scratch / "zenoh-unreachable.json5"
    endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
    path.write_bytes(_json5({"connect": {"endpoints": [endpoint], "timeout_ms": 200,
                                         "exit_on_failure": True}}))
    code, err = _station(path)
    assert code == 2, err
    assert "cannot open the zenoh session" in err and str(path) in err and "Traceback" not in err, err


@pytest.mark.parametrize("value", ['"\u00e9x"', '"\U0001f600"'])
def test_a_value_that_makes_zenohs_parser_panic_exits_2(scratch: Path, value: str) -> None:
    # zenoh's JSON5 parser panics on a string that starts with a multi-byte character where a number
    # belongs (Rust prints the panic; Python sees a PanicException, which is not an Exception).
    path = scratch / f"zenoh-panic-{next(_counter)}.json5"
    path.write_text(f'{{"transport": {{"unicast": {{"max_links": {value}}}}}}}', encoding="utf-8")
    code, err = _station(path)
    assert code == 2 and err.startswith(f"teleop-master: error: {path}: ") and "Traceback" not in err, err


@pytest.mark.parametrize(("key", "known"), [
    ("controller.K2", True), ("controller.mass_range_kg[1]", True), ("environment.kind", True),
    ("environment.terms[0].stiffness_N_per_m", True), ("link.master_to_slave.schedule[2].at_s", True),
    ("link.slave_to_master.outages[0][1]", True), ("controller.K9", False), ("plant.kind", False),
    ("zz", False)])
def test_the_schema_lookup_used_above_knows_the_keys(key: str, known: bool) -> None:
    assert _schema_has(key) is known
