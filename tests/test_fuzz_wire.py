"""Wire fuzzing (issue 6, item 1): exactly what a station's subscriber callbacks run, against hostile input.

A station decodes every sample with ``WireDecoder(kind).decode(payload)``; a control stream then hands the
message to ``LatestInput.offer`` (or counts the decoder's reason with ``LatestInput.reject``), see
``runtime.station.Station.input_stream``; clock pings, pongs and the emergency stop use the decoded
message directly, and the recorder decodes Status and SlaveTruth the same way. For every one of those
message types, and any payload at all:

- ``decode`` never raises; it returns a message of the expected type whose float fields are all finite
  and whose schema version is the current one, or one of the decoder's reasons in ``REJECTIONS``;
- each kind of hostile payload gets its own reason: garbage, truncation, wrong shapes and nesting past
  the recursion limit are ``malformed``, another schema version is ``wrong_version``, NaN or infinity
  is ``non_finite``, and a valid message (extreme but finite values, unknown extra fields) decodes to
  itself;
- after ``offer``, every payload is counted exactly once (accepted + rejected == offered), ``latest``
  only moves forward within an epoch and changes epoch only after the documented silence, and each
  refusal carries the reason the documented rule gives (duplicate, out of order, foreign epoch, stale,
  from the future);
- a real SlaveStation and MasterStation, on a stand-in session that calls their subscriber callbacks
  directly, survive the same payloads on every key they subscribe to, answer only valid pings, change
  their emergency stop only on a valid command, and show every rejection of their control stream in
  Status. Two gaps found on the way are kept as strict xfails (see the end of the file).

Hypothesis draws a 64-bit seed, which picks the kind of hostility; the payload is built from it by
:class:`Fuzz`, weighted to the edges of every type. Hypothesis's own per-example cost is what limits
how many examples fit in the time, and this keeps each one cheap: 10,000 examples per message type.
"""

from __future__ import annotations

import functools
import math
import random
import string
import struct
import typing
from collections import Counter
from dataclasses import dataclass

import msgspec
import pytest
from hypothesis import given, note, settings
from hypothesis import strategies as st

from common.messages import (
    EMERGENCY_STOP,
    MASTER_STATE,
    MAX_SAFE_INTEGER,
    SCHEMA_VERSION,
    SLAVE_FEEDBACK,
    ClockPing,
    ClockPong,
    EmergencyStop,
    MasterState,
    Message,
    Rejections,
    SlaveFeedback,
    SlaveTruth,
    Status,
    Time,
    clock_key,
    envelope,
    estop_ack_key,
    estop_relay_key,
    float_fields,
    key,
)
from common.scenario_file import load_scenario
from common.wire import (
    DUPLICATE,
    FOREIGN_EPOCH,
    FROM_FUTURE,
    MALFORMED,
    NON_FINITE,
    OUT_OF_ORDER,
    REJECTIONS,
    SEQ_JUMP,
    STALE,
    WRONG_VERSION,
    WireDecoder,
)
from master_station.station import MasterStation
from runtime.clock_sync import ClockSync
from runtime.latest_input import LatestInput
from runtime.station import StationOptions
from runtime.ticker import DeadlineTicker
from slave_station.station import SlaveStation
from tests.conftest import PAPER
from tests.stand_in import StandInSession

#: Every message type a station or the recorder decodes from the network.
KINDS = [MasterState, SlaveFeedback, ClockPing, ClockPong, EmergencyStop, Status, SlaveTruth]
#: The two control streams, which go through a LatestInput.
STREAM_KINDS = [MasterState, SlaveFeedback]
#: What the decoder alone can refuse a payload for; the other reasons need the stream's history.
DECODER_REASONS = {MALFORMED, WRONG_VERSION, NON_FINITE}

#: The paper example's safety settings (safety.stale_ms = 200, watchdog_ms = 50), in ns.
STALE_NS = 200_000_000
SILENCE_NS = 50_000_000
#: A 1 kHz sender cannot be further ahead of a stream accepted less than SILENCE_NS ago, with messages
#: up to STALE_NS old, than (STALE_NS + SILENCE_NS) at 1 kHz: 250 messages (the stations allow twice that).
MAX_SEQ_JUMP = 500
#: The sender's clock is an hour ahead of ours (as in the skewed-clock station test).
PEER_AHEAD_NS = 3_600 * 10**9
#: Our monotonic clock when a test starts: any positive value will do.
START_NS = 10**12

#: Every integer MessagePack can carry (msgspec encodes int64 and uint64).
INT_MIN, INT_MAX = -(2**63), 2**64 - 1
INTS = st.integers(min_value=INT_MIN, max_value=INT_MAX)
NON_FINITE_VALUES = st.sampled_from([math.nan, math.inf, -math.inf, -math.nan])

EDGE_INTS = (0, 1, -1, 2**31 - 1, -(2**31), 2**32, 2**53 + 1, 2**63 - 1, 2**63, INT_MIN, INT_MAX)
EDGE_FLOATS = (0.0, -0.0, 5e-324, -5e-324, 2.2250738585072014e-308, 1.7976931348623157e308,
               -1.7976931348623157e308, 1e300, -1e300, 1e-300, 1.0, -1.0, 2.0**63, 0.1)
ALPHABET = string.ascii_letters + string.digits + string.punctuation + " \x00\t\n\u00e9\u6f22\U0001f600\u200b"


@functools.cache
def _fields(kind: type[Message]) -> tuple[msgspec.structs.FieldInfo, ...]:
    return msgspec.structs.fields(kind)  # slow: it evaluates the annotations every time


@functools.cache
def _float_fields(kind: type[Message]) -> list[str]:
    return float_fields(kind)


def _unwrap(tp: object) -> tuple[object, msgspec.Meta | None]:
    """A field's type without its Annotated bounds, and the bounds (ge, le, pattern)."""
    if typing.get_origin(tp) is typing.Annotated:
        base, *extras = typing.get_args(tp)
        return base, next((m for m in extras if isinstance(m, msgspec.Meta)), None)
    return tp, None


def _is_struct(tp: object) -> bool:
    return isinstance(tp, type) and issubclass(tp, msgspec.Struct)


@functools.cache
def decoder(kind: type[Message]) -> WireDecoder:
    """The decoder of a type; it keeps no state between payloads, so one per type will do."""
    return WireDecoder(kind)


@functools.cache
def _required(kind: type[Message]) -> list[str]:
    return [f.name for f in _fields(kind) if f.required]


class Fuzz:
    """Values drawn from a seeded generator, weighted to the edges of every type.

    Hypothesis chooses the seed (so a failure is reported, and replayed, as that number); the bulk of
    each payload comes from here, which keeps an example cheap enough to run 10,000 of them per message
    type.
    """

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def chance(self, p: float) -> bool:
        return self.rng.random() < p

    def integer(self) -> int:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(EDGE_INTS)
        if r < 0.7:
            return self.rng.randint(INT_MIN, INT_MAX)
        return self.rng.randint(-1000, 1000)

    def bounded(self, low: int, high: int) -> int:
        """An integer from low to high, weighted to both ends."""
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice((low, high, min(max(0, low), high), min(low + 1, high),
                                    max(high - 1, low)))
        if r < 0.7:
            return self.rng.randint(low, high)
        return self.rng.randint(max(low, -1000), min(high, 1000))

    def epoch(self) -> str:
        """An epoch: 1 to 16 lowercase hex digits."""
        return self.rng.randbytes(8).hex()[: self.rng.randint(1, 16)]

    def finite(self) -> float:
        r = self.rng.random()
        if r < 0.3:
            return self.rng.choice(EDGE_FLOATS)
        if r < 0.7:
            value = struct.unpack("<d", self.rng.randbytes(8))[0]  # any bit pattern
            return value if math.isfinite(value) else 0.0
        return self.rng.uniform(-1e3, 1e3)

    def non_finite(self) -> float:
        return self.rng.choice((math.nan, math.inf, -math.inf, -math.nan))

    def text(self) -> str:
        if self.chance(0.2):
            return self.rng.choice(("master", "slave", "", "lab1"))
        return "".join(self.rng.choices(ALPHABET, k=self.rng.randint(0, 12)))

    def value(self, tp: object) -> object:
        """A valid value of a message field's type (within its bounds; a nested struct as a map)."""
        tp, meta = _unwrap(tp)
        if meta is not None and tp is int:
            return self.bounded(meta.ge, meta.le)
        if meta is not None and meta.pattern is not None:
            return self.epoch()
        if _is_struct(tp):
            return {f.name: self.value(f.type) for f in _fields(tp)}
        if tp is float:
            return self.finite()
        if tp is bool:
            return self.chance(0.5)
        if tp is int:
            return self.integer()
        if tp is str:
            return self.text()
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin is list:
            return [self.value(args[0]) for _ in range(self.rng.randint(0, 6))]
        if origin is dict:
            return {self.value(args[0]): self.value(args[1]) for _ in range(self.rng.randint(0, 4))}
        raise TypeError(f"no generator for {tp!r}")

    def wrong_value(self, tp: object) -> object:
        """A value msgspec must refuse for the type (never an int for a float: that one converts)."""
        tp, meta = _unwrap(tp)
        if meta is not None and tp is int and self.chance(0.4):
            return self.rng.choice((meta.ge - 1, meta.le + 1, INT_MIN, INT_MAX))  # out of its bounds
        if meta is not None and meta.pattern is not None and self.chance(0.4):
            return self.rng.choice(("", "A", "xyz", "0" * 17, "-1", " 1"))  # not an epoch
        if _is_struct(tp):
            return self.rng.choice((self.integer, self.text, lambda: None, lambda: [1, 2]))()
        options = {
            float: (self.text, lambda: self.chance(0.5), lambda: None, lambda: b"\x00", lambda: [1.0]),
            int: (self.finite, self.text, lambda: self.chance(0.5), lambda: None, lambda: b"", dict),
            str: (self.integer, self.finite, lambda: self.chance(0.5), lambda: None, lambda: b"x", list),
            bool: (self.integer, self.finite, self.text, lambda: None, list),
            list: (self.integer, self.text, lambda: None, dict),
            dict: (self.integer, self.text, lambda: None, lambda: [1, 2]),
        }[typing.get_origin(tp) or tp]
        return self.rng.choice(options)()

    def anything(self, depth: int = 0) -> object:
        """Any MessagePack-encodable value: scalars (NaN included), and lists and maps of them."""
        r = self.rng.random() if depth < 3 else self.rng.random() * 0.7
        if r < 0.1:
            return None
        if r < 0.2:
            return self.chance(0.5)
        if r < 0.35:
            return self.integer()
        if r < 0.45:
            return self.finite() if self.chance(0.8) else self.non_finite()
        if r < 0.6:
            return self.text()
        if r < 0.7:
            return self.rng.randbytes(self.rng.randint(0, 8))
        if r < 0.85:
            return [self.anything(depth + 1) for _ in range(self.rng.randint(0, 4))]
        return {self.text() if self.chance(0.8) else self.integer(): self.anything(depth + 1)
                for _ in range(self.rng.randint(0, 4))}

    def fields(self, kind: type[Message]) -> dict:
        """The fields of a valid message of the current schema version."""
        fields = {f.name: self.value(f.type) for f in _fields(kind)}
        fields["schema_version"] = SCHEMA_VERSION
        return fields

    def garbage_keys(self) -> dict:
        """Fields no version of any message has."""
        return {f"zz_{self.text()}": self.anything() for _ in range(self.rng.randint(0, 3))}


def _encode_map(entries: dict[str, object], raw_extra: dict[str, bytes] | None = None) -> bytes:
    """A MessagePack map of ``entries`` (encoded by msgspec) plus ``raw_extra`` values given as bytes."""
    raw_extra = raw_extra or {}
    count = len(entries) + len(raw_extra)
    head = bytes([0x80 | count]) if count < 16 else b"\xde" + count.to_bytes(2, "big")
    body = b"".join(msgspec.msgpack.encode(k) + msgspec.msgpack.encode(v) for k, v in entries.items())
    body += b"".join(msgspec.msgpack.encode(k) + v for k, v in raw_extra.items())
    return head + body


#: The expected outcome "decodes to the very message that was encoded".
ITSELF = "itself"


@dataclass(frozen=True)
class Case:
    """One hostile (or valid) payload and what decoding it must give (None: any decoder outcome)."""

    label: str
    payload: bytes
    expect: str | None
    original: dict | None = None


def _random_bytes(kind: type[Message], fuzz: Fuzz) -> Case:
    size = fuzz.rng.randint(0, 300)
    payload = fuzz.rng.randbytes(size)
    if size and fuzz.chance(0.5):
        # Start like a map, so that the decoder gets past the first byte.
        payload = bytes([fuzz.rng.choice((0x80 + fuzz.rng.randint(0, 15), 0xDE, 0xDF))]) + payload[1:]
    return Case("random bytes", payload, None)


def _corrupted(kind: type[Message], fuzz: Fuzz) -> Case:
    payload = bytearray(msgspec.msgpack.encode(fuzz.fields(kind)))
    for _ in range(fuzz.rng.randint(1, 4)):
        payload[fuzz.rng.randrange(len(payload))] = fuzz.rng.randrange(256)
    return Case("valid message with bytes changed", bytes(payload), None)


def _not_a_map(kind: type[Message], fuzz: Fuzz) -> Case:
    value = fuzz.anything()
    while isinstance(value, dict):
        value = fuzz.anything()
    return Case("MessagePack, not a map", msgspec.msgpack.encode(value), MALFORMED)


def _wrong_shape(kind: type[Message], fuzz: Fuzz) -> Case:
    # A map without the message's fields: only a schema_version in it can tell a newer version.
    document = fuzz.garbage_keys()
    if fuzz.chance(0.3):
        return Case("map without the fields", msgspec.msgpack.encode(document), MALFORMED)
    version = fuzz.integer() if fuzz.chance(0.7) else fuzz.anything()
    is_int = isinstance(version, int) and not isinstance(version, bool)
    expect = WRONG_VERSION if is_int and version != SCHEMA_VERSION else MALFORMED
    return Case(f"map with schema_version {version!r}",
                msgspec.msgpack.encode({**document, "schema_version": version}), expect)


def _wrong_type(kind: type[Message], fuzz: Fuzz) -> Case:
    field = fuzz.rng.choice(_fields(kind))
    wrong = fuzz.wrong_value(field.type)
    fields = {**fuzz.fields(kind), field.name: wrong}
    # An integer outside schema_version's bounds is still a version, and not this one.
    version = field.name == "schema_version" and isinstance(wrong, int) and not isinstance(wrong, bool)
    return Case(f"wrong type of {field.name}", msgspec.msgpack.encode(fields),
                WRONG_VERSION if version else MALFORMED)


def _missing(kind: type[Message], fuzz: Fuzz) -> Case:
    name = fuzz.rng.choice(_required(kind))
    fields = {k: v for k, v in fuzz.fields(kind).items() if k != name}
    return Case(f"no {name}", msgspec.msgpack.encode(fields), MALFORMED)


def _other_version(kind: type[Message], fuzz: Fuzz) -> Case:
    # Told apart even when the rest does not fit this version's struct, or carries NaN.
    version = fuzz.integer()
    while version == SCHEMA_VERSION:
        version = fuzz.integer()
    fields = {**fuzz.fields(kind), "schema_version": version}
    if fuzz.chance(0.3):
        fields.pop(fuzz.rng.choice(_required(kind)))
    if _float_fields(kind) and fuzz.chance(0.3):
        fields[fuzz.rng.choice(_float_fields(kind))] = fuzz.non_finite()
    return Case(f"schema version {version}", msgspec.msgpack.encode(fields), WRONG_VERSION)


def _truncated(kind: type[Message], fuzz: Fuzz) -> Case:
    full = msgspec.msgpack.encode(fuzz.fields(kind))
    return Case("truncated", full[: fuzz.rng.randrange(len(full))], MALFORMED)


def _trailing(kind: type[Message], fuzz: Fuzz) -> Case:
    tail = fuzz.rng.randbytes(fuzz.rng.randint(1, 8))
    return Case("trailing bytes", msgspec.msgpack.encode(fuzz.fields(kind)) + tail, MALFORMED)


def _valid(kind: type[Message], fuzz: Fuzz) -> Case:
    # Extreme but finite values, every representable integer, and unknown extra fields (tolerated:
    # a sender of the same version may add some).
    fields = fuzz.fields(kind)
    return Case("valid, extreme values", msgspec.msgpack.encode({**fields, **fuzz.garbage_keys()}),
                ITSELF, fields)


def _nested(kind: type[Message], fuzz: Fuzz) -> Case:
    # A deeply nested value in a field the struct does not know, which msgspec skips.
    depth = fuzz.rng.choice((fuzz.rng.randint(1, 64), fuzz.rng.randint(64, 5000)))
    fields = fuzz.fields(kind)
    deep = b"\x91" * depth + b"\xc0"
    return Case(f"nested {depth} deep", _encode_map(fields, {"zz_unknown": deep}), None, fields)


def _non_finite(kind: type[Message], fuzz: Fuzz) -> Case:
    names = _float_fields(kind)
    chosen = fuzz.rng.sample(names, fuzz.rng.randint(1, len(names)))
    fields = {**fuzz.fields(kind), **{name: fuzz.non_finite() for name in chosen}}
    return Case(f"non-finite {', '.join(chosen)}", msgspec.msgpack.encode(fields), NON_FINITE)


HOSTILE = {
    "random bytes": _random_bytes,
    "corrupted": _corrupted,
    "not a map": _not_a_map,
    "wrong shape": _wrong_shape,
    "wrong type": _wrong_type,
    "missing field": _missing,
    "other version": _other_version,
    "truncated": _truncated,
    "trailing bytes": _trailing,
    "valid": _valid,
    "nested": _nested,
    "non-finite": _non_finite,
}
CATEGORIES = sorted(HOSTILE)
SEEDS = st.integers(min_value=0, max_value=2**64 - 1)


def hostile(kind: type[Message], category: str, fuzz: Fuzz) -> Case:
    """One payload of a category; a type without float fields gets a valid message for "non-finite"."""
    if category == "non-finite" and not _float_fields(kind):
        category = "valid"
    return HOSTILE[category](kind, fuzz)


def assert_decoder_contract(kind: type[Message], decoded: object) -> None:
    """A message of the type, finite, of the current version; or a decoder reason."""
    if isinstance(decoded, str):
        assert decoded in REJECTIONS and decoded in DECODER_REASONS, decoded
        return
    assert type(decoded) is kind
    assert decoded.schema_version == SCHEMA_VERSION
    for name in _float_fields(kind):
        assert math.isfinite(getattr(decoded, name)), name


# -- clocks and streams, as a station has them -----------------------------------------------------------


def synced_clock() -> ClockSync:
    """A clock that has completed one exchange with a peer PEER_AHEAD_NS ahead (1 ms each way)."""
    clock = ClockSync()
    t1 = START_NS - 10_000_000
    t2 = t1 + 1_000_000 + PEER_AHEAD_NS
    t3 = t2 + 100_000
    t4 = t3 - PEER_AHEAD_NS + 1_000_000
    assert clock.add_exchange(t1, t2, t3, t4).peer_ahead_ns == PEER_AHEAD_NS
    return clock


class Handler:
    """``Station.input_stream``'s subscriber callback, with a tally of what was handed to it."""

    def __init__(self, kind: type[Message], clock: ClockSync | None = None) -> None:
        self.decoder = decoder(kind)
        self.stream: LatestInput = LatestInput(STALE_NS, SILENCE_NS, clock or synced_clock(), MAX_SEQ_JUMP)
        self.offered = 0

    def __call__(self, payload: bytes, arrival_ns: int) -> str | None:
        """The station's ``handle``; returns the reason it was refused for, or None when accepted."""
        self.offered += 1
        decoded = self.decoder.decode(payload)
        if isinstance(decoded, str):
            self.stream.reject(decoded)
            return decoded
        return self.stream.offer(decoded, arrival_ns)

    def assert_counts_add_up(self) -> None:
        assert self.stream.accepted + sum(self.stream.rejected.values()) == self.offered
        assert set(self.stream.rejected) <= set(REJECTIONS)


def genuine(kind: type[Message], seq: int, arrival_ns: int, epoch: str = "7", age_ns: int = 1_000_000,
            **changes: object) -> dict:
    """The fields of a plausible message that left the peer ``age_ns`` before ``arrival_ns``."""
    fields = dict(_plain_fields(kind))
    sent_peer_ns = arrival_ns - age_ns + PEER_AHEAD_NS
    stamp = envelope(seq, sent_peer_ns, sent_peer_ns, epoch)
    fields.update(schema_version=SCHEMA_VERSION, **{k: msgspec.to_builtins(v) for k, v in stamp.items()})
    fields.update(changes)
    return fields


def _plain(tp: object) -> object:
    """A plain valid value of a field's type."""
    tp, meta = _unwrap(tp)
    if _is_struct(tp):
        return {f.name: _plain(f.type) for f in _fields(tp)}
    if meta is not None and meta.pattern is not None:
        return "1"
    return {float: 0.25, int: 1, bool: True, str: "master", list: [], dict: {}}[typing.get_origin(tp) or tp]


@functools.cache
def _plain_fields(kind: type[Message]) -> dict:
    return {f.name: _plain(f.type) for f in _fields(kind)}


def built(kind: type[Message], fields: dict) -> Message:
    """The message those fields make (nested structs given as maps)."""
    return msgspec.convert(fields, kind)


def packed(fields: dict) -> bytes:
    return msgspec.msgpack.encode(fields)


# -- the decoder, per message type -------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@settings(max_examples=10_000, deadline=None)
@given(seed=SEEDS)
def test_decoder_never_raises_and_names_the_reason(kind: type[Message], seed: int) -> None:
    # One draw per example (each costs hypothesis about half a millisecond): the seed picks the category.
    category = CATEGORIES[seed % len(CATEGORIES)]
    note(f"category: {category}")
    case = hostile(kind, category, Fuzz(seed))
    decoded = decoder(kind).decode(case.payload)
    assert_decoder_contract(kind, decoded)
    if case.expect == ITSELF:
        assert decoded == built(kind, case.original), case.label
    elif case.expect is not None:
        assert decoded == case.expect, case.label
    if category == "nested":
        # Either skipped like any unknown field, or too deep to decode: never an exception.
        assert decoded in (MALFORMED, built(kind, case.original)), case.label
    # What the station does next: offer it to a stream that already holds a genuine message.
    handle = Handler(kind)
    assert handle(packed(genuine(kind, seq=100, arrival_ns=START_NS)), START_NS) is None
    before = handle.stream.latest
    reason = handle(case.payload, START_NS + 1_000_000)
    handle.assert_counts_add_up()
    if reason is None:
        after = handle.stream.latest
        assert after == decoded and after.epoch == before.epoch and after.seq > before.seq
    else:
        assert reason in REJECTIONS and handle.stream.latest is before


def test_every_field_of_every_message_type_can_be_generated() -> None:
    # The per-type property above builds every field; a new field type must get a generator.
    for kind in KINDS:
        fuzz = Fuzz(0)
        for field in _fields(kind):
            fuzz.value(field.type)
            fuzz.wrong_value(field.type)
        fields = fuzz.fields(kind)
        assert WireDecoder(kind).decode(packed(fields)) == built(kind, fields)


# -- one test per reason -----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
def test_garbage_truncation_and_deep_nesting_are_malformed(kind: type[Message]) -> None:
    full = packed(genuine(kind, seq=1, arrival_ns=START_NS))
    decoder = WireDecoder(kind)
    assert decoder.decode(full) == built(kind, genuine(kind, seq=1, arrival_ns=START_NS))
    for payload in (b"", b"\x00garbage", b"\xc1", full[:-1], full[: len(full) // 2], full + b"\x00",
                    msgspec.msgpack.encode([1, 2, 3]), msgspec.msgpack.encode("master/state"),
                    b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff"):
        assert decoder.decode(payload) == MALFORMED, payload
    # Nested far beyond the interpreter's recursion limit (which msgspec enforces by raising).
    deep = _encode_map(genuine(kind, seq=1, arrival_ns=START_NS), {"zz": b"\x91" * 100_000 + b"\xc0"})
    assert decoder.decode(deep) == MALFORMED
    assert decoder.decode(b"\x91" * 100_000 + b"\xc0") == MALFORMED


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(version=INTS.filter(lambda v: v != SCHEMA_VERSION))
def test_another_schema_version_is_counted_as_wrong_version(kind: type[Message], version: int) -> None:
    handle = Handler(kind)
    assert handle(packed(genuine(kind, seq=1, arrival_ns=START_NS, schema_version=version)), START_NS) \
        == WRONG_VERSION
    # Also when the rest does not fit this version's struct (a newer version may look different).
    assert handle(packed({"schema_version": version, "something": "else"}), START_NS) == WRONG_VERSION
    assert handle.stream.rejected == Counter({WRONG_VERSION: 2}) and handle.stream.latest is None
    handle.assert_counts_add_up()


@pytest.mark.parametrize("kind", [k for k in KINDS if _float_fields(k)], ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(data=st.data())
def test_nan_and_infinity_are_counted_as_non_finite(kind: type[Message], data: st.DataObject) -> None:
    field = data.draw(st.sampled_from(_float_fields(kind)))
    value = data.draw(NON_FINITE_VALUES)
    handle = Handler(kind)
    # A huge sequence jump does not help a non-finite message through.
    payload = packed(genuine(kind, seq=MAX_SAFE_INTEGER, arrival_ns=START_NS, **{field: value}))
    assert handle(payload, START_NS) == NON_FINITE
    assert handle.stream.rejected == Counter({NON_FINITE: 1}) and handle.stream.latest is None


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
def test_extreme_finite_values_are_delivered_intact(kind: type[Message]) -> None:
    handle = Handler(kind)
    extremes = {name: value for name, value in zip(_float_fields(kind), [1.7976931348623157e308,
                -1.7976931348623157e308, 5e-324, -0.0, -5e-324], strict=False)}
    fields = genuine(kind, seq=1, arrival_ns=START_NS, **extremes)
    assert handle(packed(fields), START_NS) is None
    assert handle.stream.latest == built(kind, fields)


#: Where the stream of the next test starts: half the largest seq, room either way.
FIRST_SEQ = MAX_SAFE_INTEGER // 2


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(behind=st.integers(1, FIRST_SEQ), step=st.integers(1, MAX_SEQ_JUMP),
       jump=st.integers(MAX_SEQ_JUMP + 1, MAX_SAFE_INTEGER - FIRST_SEQ - MAX_SEQ_JUMP))
def test_repeats_replays_and_jumps_are_refused_while_the_stream_is_live(kind: type[Message], behind: int,
                                                                       step: int, jump: int) -> None:
    handle = Handler(kind)
    now = START_NS
    first = FIRST_SEQ
    # A step forward that a live sender can make is a newer message: it is accepted...
    assert handle(packed(genuine(kind, seq=first, arrival_ns=now)), now) is None
    assert handle(packed(genuine(kind, seq=first + step, arrival_ns=now + 1)), now + 1) is None
    assert handle.stream.latest.seq == first + step
    # ...and from then on a repeat is a duplicate, anything behind it out of order, and a jump further
    # than a live sender can get ahead a forgery that must not lock the genuine stream out.
    assert handle(packed(genuine(kind, seq=first + step, arrival_ns=now + 2)), now + 2) == DUPLICATE
    behind_payload = packed(genuine(kind, seq=first + step - behind, arrival_ns=now + 3))
    assert handle(behind_payload, now + 3) == OUT_OF_ORDER
    assert handle(packed(genuine(kind, seq=first + step + jump, arrival_ns=now + 4)), now + 4) == SEQ_JUMP
    assert handle(packed(genuine(kind, seq=first + step + 1, arrival_ns=now + 5)), now + 5) is None
    assert handle.stream.rejected == Counter({DUPLICATE: 1, OUT_OF_ORDER: 1, SEQ_JUMP: 1})
    assert handle.stream.latest.seq == first + step + 1 and handle.stream.accepted == 3
    handle.assert_counts_add_up()


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(seq=st.integers(0, MAX_SAFE_INTEGER), quiet_ns=st.integers(0, 10 * SILENCE_NS))
def test_one_accepted_message_locks_the_stream_out_for_at_most_the_silence(kind: type[Message], seq: int,
                                                                          quiet_ns: int) -> None:
    # Whatever got accepted last (here a message after a silence, with any sequence number), the genuine
    # sender is accepted again as soon as nothing else has been for SILENCE_NS.
    handle = Handler(kind)
    assert handle(packed(genuine(kind, seq=seq, arrival_ns=START_NS)), START_NS) is None
    now = START_NS + quiet_ns
    reason = handle(packed(genuine(kind, seq=0, arrival_ns=now)), now)
    if seq == 0:
        assert reason == (None if quiet_ns >= SILENCE_NS else DUPLICATE)
    else:
        assert reason == (None if quiet_ns >= SILENCE_NS else OUT_OF_ORDER)
    handle.assert_counts_add_up()


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(epoch=st.integers(0, 2**64 - 1).filter(lambda e: e != 7).map(lambda e: f"{e:x}"),
       quiet_ns=st.integers(0, SILENCE_NS - 1),
       seq=st.integers(0, MAX_SAFE_INTEGER))
def test_another_epoch_is_foreign_while_the_current_one_is_alive(kind: type[Message], epoch: str,
                                                                 quiet_ns: int, seq: int) -> None:
    handle = Handler(kind)
    assert handle(packed(genuine(kind, seq=5, arrival_ns=START_NS)), START_NS) is None
    now = START_NS + quiet_ns
    assert handle(packed(genuine(kind, seq=seq, arrival_ns=now, epoch=epoch)), now) == FOREIGN_EPOCH
    assert handle.stream.latest.epoch == "7"
    # Once the current epoch has been silent that long, the other one takes over (a restarted peer),
    # whatever its sequence numbers.
    later = START_NS + SILENCE_NS
    assert handle(packed(genuine(kind, seq=seq, arrival_ns=later, epoch=epoch)), later) is None
    assert handle.stream.latest.epoch == epoch and handle.stream.epoch_changes == 1
    assert handle.stream.rejected == Counter({FOREIGN_EPOCH: 1})
    handle.assert_counts_add_up()


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
@settings(max_examples=150, deadline=None)
@given(beyond_ns=st.integers(1, 2**62), seq=st.integers(1, MAX_SEQ_JUMP - 1))
def test_old_and_future_timestamps_are_stale_and_from_future(kind: type[Message], beyond_ns: int,
                                                            seq: int) -> None:
    handle = Handler(kind)
    assert handle(packed(genuine(kind, seq=0, arrival_ns=START_NS)), START_NS) is None
    old = genuine(kind, seq=seq, arrival_ns=START_NS, age_ns=STALE_NS + beyond_ns)
    future = genuine(kind, seq=seq, arrival_ns=START_NS, age_ns=-STALE_NS - beyond_ns)
    assert handle(packed(old), START_NS) == STALE
    assert handle(packed(future), START_NS) == FROM_FUTURE
    # At the limits themselves a message is still fresh.
    assert handle(packed(genuine(kind, seq=seq, arrival_ns=START_NS, age_ns=-STALE_NS)), START_NS) is None
    assert handle(packed(genuine(kind, seq=seq + 1, arrival_ns=START_NS, age_ns=STALE_NS)), START_NS) is None
    assert handle.stream.rejected == Counter({STALE: 1, FROM_FUTURE: 1})
    handle.assert_counts_add_up()


def test_without_clock_sync_age_is_not_judged() -> None:
    handle = Handler(MasterState, clock=ClockSync())
    far = genuine(MasterState, seq=1, arrival_ns=START_NS, age_ns=10**18)
    assert handle(packed(far), START_NS) is None
    future = genuine(MasterState, seq=2, arrival_ns=START_NS, age_ns=-(10**18))
    assert handle(packed(future), START_NS) is None


# -- streams of hostile and genuine messages -----------------------------------------------------------------


#: The live epoch, a rival one, and how a hostile sender picks its sequence numbers and stamps.
LIVE, RIVAL = "7", "8"


HEADER = {"schema_version", "epoch", "seq", "mono", "wall"}


def stream_events(kind: type[Message], fuzz: Fuzz, count: int) -> list[tuple[int, bytes | tuple]]:
    """Arrival gaps and payloads: the live sender's messages interleaved with every kind of hostility.

    An event is either raw bytes (any hostile payload) or ``(seq, epoch, age_ns, body)``: a message
    that left its sender ``age_ns`` before it arrived (negative: stamped in the future).
    """
    events: list[tuple[int, bytes | tuple]] = []
    live_seq = 0
    rng = fuzz.rng
    for _ in range(count):
        gap_ns = rng.randint(0, 2_000_000) if fuzz.chance(0.8) else rng.randint(0, 3 * SILENCE_NS)
        r = rng.random()
        if r < 0.25:
            case = hostile(kind, rng.choice(CATEGORIES), fuzz)
            events.append((gap_ns, case.payload))
            continue
        if r < 0.6:
            live_seq += rng.randint(1, 3)
            events.append((gap_ns, (live_seq, LIVE, rng.randint(0, 5_000_000), {})))
            continue
        epoch = rng.choice((LIVE, LIVE, RIVAL, fuzz.epoch()))
        seq = rng.choice((
            rng.randint(live_seq - 3, live_seq + 3),  # repeats, replays, small steps
            rng.randint(2**40, MAX_SAFE_INTEGER),  # huge jumps
            fuzz.integer(),
        ))
        age_ns = rng.choice((
            rng.randint(-STALE_NS, STALE_NS),  # fresh
            rng.randint(STALE_NS + 1, 10**18),  # far in the past
            rng.randint(-(10**18), -STALE_NS - 1),  # far in the future
        ))
        body = {k: v for k, v in fuzz.fields(kind).items() if k not in HEADER}
        events.append((gap_ns, (seq, epoch, age_ns, body)))
    return events


@pytest.mark.parametrize("kind", STREAM_KINDS, ids=lambda k: k.__name__)
@pytest.mark.parametrize("synced", [True, False], ids=["synced", "unsynced"])
@settings(max_examples=400, deadline=None)
@given(seed=SEEDS, count=st.integers(1, 60))
def test_latest_only_moves_forward_and_every_message_is_counted_once(kind: type[Message], synced: bool,
                                                                      seed: int, count: int) -> None:
    handle = Handler(kind, clock=synced_clock() if synced else ClockSync())
    stream = handle.stream
    now = START_NS
    for gap_ns, event in stream_events(kind, Fuzz(seed), count):
        now += gap_ns
        if isinstance(event, bytes):
            payload = event
        else:
            seq, epoch, age_ns, body = event
            payload = packed(genuine(kind, seq=seq, arrival_ns=now, epoch=epoch, age_ns=age_ns, **body))
        before, before_arrival = stream.latest, stream.arrived_ns
        counts = Counter(stream.rejected)
        accepted = stream.accepted
        reason = handle(payload, now)
        handle.assert_counts_add_up()
        if reason is not None:
            # Counted once, under that reason, and nothing else changed.
            assert reason in REJECTIONS
            assert stream.rejected - counts == Counter({reason: 1}) and stream.accepted == accepted
            assert stream.latest is before
        else:
            assert stream.accepted == accepted + 1 and stream.rejected == counts
            assert stream.latest is not before and stream.arrived_ns == now
        if reason in DECODER_REASONS:
            continue
        # The documented rules (common.latest_input), for a message that decoded.
        message = handle.decoder.decode(payload)
        assert not isinstance(message, str)
        age_ns = None if not synced else now - (message.mono_ns - PEER_AHEAD_NS)
        live = before is not None and now - before_arrival < SILENCE_NS
        if not live:
            expected = None
        elif message.epoch != before.epoch:
            expected = FOREIGN_EPOCH
        else:
            expected = (DUPLICATE if message.seq == before.seq else OUT_OF_ORDER
                        if message.seq < before.seq else None)
        if expected is None and age_ns is not None:
            expected = STALE if age_ns > STALE_NS else FROM_FUTURE if age_ns < -STALE_NS else None
        if expected is None and live and message.seq - before.seq > MAX_SEQ_JUMP:
            expected = SEQ_JUMP
        assert reason == expected, (reason, expected, message, before)
        if reason is None:
            latest = stream.latest
            assert latest == message
            if live:
                assert latest.epoch == before.epoch and 0 < latest.seq - before.seq <= MAX_SEQ_JUMP
            if synced:
                assert -STALE_NS <= age_ns <= STALE_NS
            assert_decoder_contract(kind, latest)


# -- the stations' own callbacks, on a stand-in session ------------------------------------------------------


PAIR = "fuzz"


def new_station(role: str) -> tuple[typing.Any, StandInSession]:
    """A real SlaveStation or MasterStation on a stand-in session."""
    session = StandInSession()
    kind = SlaveStation if role == "slave" else MasterStation
    return kind(StationOptions(pair=PAIR, quiet=True), load_scenario(PAPER), session), session  # type: ignore[arg-type]


#: One station of each role for the tests that only add to its counters (the cores take a while to build).
station = functools.cache(new_station)


def station_keys(role: str) -> dict[str, type[Message]]:
    peer = "master" if role == "slave" else "slave"
    control = {MASTER_STATE: MasterState} if role == "slave" else {SLAVE_FEEDBACK: SlaveFeedback}
    return {**control, EMERGENCY_STOP: EmergencyStop, clock_key(peer, "ping"): ClockPing,
            clock_key(peer, "pong"): ClockPong}


def test_the_stand_in_session_sees_every_subscription_of_a_station() -> None:
    for role in ("slave", "master"):
        _, session = station(role)
        # The queryable of its status answers with the newest Status whatever the query holds.
        assert set(session.callbacks) | set(session.queryables) == {
            *(key(PAIR, name) for name in station_keys(role)), key(PAIR, estop_relay_key(role)),
            key(PAIR, f"{role}/status")}
        assert set(session.queryables) == {key(PAIR, EMERGENCY_STOP), key(PAIR, estop_relay_key(role)),
                                           key(PAIR, f"{role}/status")}


def _status_of(role: str, session: StandInSession, live: typing.Any) -> Status:
    live._status(DeadlineTicker(1000.0), False)
    payload = next(p for k, p in reversed(session.sent) if k == key(PAIR, f"{role}/status"))
    return msgspec.msgpack.decode(payload, type=Status)  # not the checking decoder: NaN latencies are fine


@pytest.mark.parametrize("role", ["slave", "master"])
@settings(max_examples=150, deadline=None)
@given(seed=SEEDS, count=st.integers(1, 40))
def test_the_stations_callbacks_survive_hostile_payloads_and_status_counts_them(role: str, seed: int,
                                                                                count: int) -> None:
    live, session = station(role)
    keys = station_keys(role)
    control = next(iter(keys))
    stream = live.inputs[0]
    offered = stream.accepted + sum(stream.rejected.values())
    fuzz = Fuzz(seed)
    for _ in range(count):
        name = fuzz.rng.choice(sorted(keys))
        kind = keys[name]
        case = hostile(kind, fuzz.rng.choice(CATEGORIES), fuzz)
        payload = case.payload
        decoded = decoder(kind).decode(payload)
        # Nesting near the recursion limit decodes or not with the depth of the stack it is decoded on,
        # which here and on the station's callback differ by a few frames.
        depth_dependent = case.label.startswith("nested")
        if kind is ClockPong and not isinstance(decoded, str) and decoded.origin == role:
            # A forged answer to this station's own pings: see the xfail test below; not sent here.
            continue
        engaged, estimate, sent = live.estop_engaged, live.clock.estimate, len(session.sent)
        refused = sum(live._estop.rejected.values())
        if kind is EmergencyStop:  # a command is a query
            session.query(key(PAIR, name), payload)  # zenoh's thread: must never raise
        else:
            session.deliver(key(PAIR, name), payload)
        # The e-stop's worker thread publishes each acknowledgement on <role>/estop (for the recording)
        # when it gets to it, which may be during a later payload: that is not a reply to this one.
        replies = [item for item in session.sent[sent:] if item[0] != key(PAIR, estop_ack_key(role))]
        if name == control:
            offered += 1
            assert replies == []
        elif kind is EmergencyStop and depth_dependent:
            # Decoded or not on the station's deeper stack: refused (and counted), it keeps its state;
            # decoded, it takes the command.
            command = decoded if not isinstance(decoded, str) else built(kind, case.original)
            station_refused = sum(live._estop.rejected.values()) > refused
            assert live.estop_engaged == (engaged if station_refused else command.engaged)
        elif kind is EmergencyStop:
            assert live.estop_engaged == (engaged if isinstance(decoded, str) else decoded.engaged)
        elif kind is ClockPing:
            # A ping that decodes is answered with exactly one pong that echoes it; nothing else is.
            if depth_dependent and not replies:
                pass  # too deep for the station's callback, a few frames deeper than this test
            elif isinstance(decoded, str) and not depth_dependent:
                assert replies == []
            else:
                ping = decoded if not isinstance(decoded, str) else ClockPing(**case.original)
                [(reply_key, reply)] = replies
                pong = msgspec.msgpack.decode(reply, type=ClockPong)
                assert reply_key == key(PAIR, clock_key(role, "pong"))
                assert (pong.origin, pong.ping_mono_ns) == (ping.origin, ping.mono_ns)
        else:
            assert live.clock.estimate is estimate and replies == []
    assert stream.accepted + sum(stream.rejected.values()) == offered
    # Status shows every one of those counts, by reason, with those of the clock and e-stop keys.
    status = _status_of(role, session, live)
    assert status.accepted == stream.accepted
    assert status.rejected == Rejections(**{
        reason: stream.rejected[reason] + live._side_rejected[reason] + live._estop.rejected[reason]
        for reason in REJECTIONS})


def test_a_forged_pong_neither_poisons_the_clock_nor_crashes_the_station() -> None:
    # The slave's; the master shares the code (runtime.station.Station).
    live, session = new_station("slave")
    before = live.clock.estimate
    # "origin" is the victim, t1 and t2 as far apart as MessagePack allows: a negative round trip, so
    # ClockSync prefers it to every genuine exchange.
    forged = ClockPong(**envelope(0, INT_MIN, 0), origin="slave", ping_mono=Time.from_ns(INT_MAX),
                       received_mono=Time.from_ns(INT_MIN))
    session.deliver(key(PAIR, clock_key("master", "pong")), msgspec.msgpack.encode(forged))
    _status_of("slave", session, live)  # what run() does every 100 ms
    assert live.clock.estimate == before, live.clock.estimate


@pytest.mark.parametrize("name", [EMERGENCY_STOP, clock_key("master", "ping"), clock_key("master", "pong")])
def test_rejections_on_the_clock_and_emergency_stop_keys_are_shown_in_status(name: str) -> None:
    live, session = station("slave")
    before = _status_of("slave", session, live).rejected[MALFORMED]
    if name == EMERGENCY_STOP:
        session.query(key(PAIR, name), b"\x00garbage")
    else:
        session.deliver(key(PAIR, name), b"\x00garbage")
    assert _status_of("slave", session, live).rejected[MALFORMED] == before + 1


def test_a_version_1_message_is_refused_as_wrong_version_and_counted_in_status() -> None:
    # A master state as version 1 of the wire format had it: an integer epoch and nanosecond stamps.
    v1 = {"schema_version": 1, "epoch": 8529002146091272936, "seq": 5, "mono_ns": 10**12,
          "wall_ns": 1_700_000_000 * 10**9, "position_m": 0.1, "velocity_m_per_s": 0.0,
          "operator_force_N": 0.0, "feedback_force_N": 0.0, "reference_m": 0.25, "tick": 5}
    assert WireDecoder(MasterState).decode(msgspec.msgpack.encode(v1)) == WRONG_VERSION
    live, session = new_station("slave")
    before = _status_of("slave", session, live).rejected.wrong_version
    session.deliver(key(PAIR, MASTER_STATE), msgspec.msgpack.encode(v1))
    assert _status_of("slave", session, live).rejected.wrong_version == before + 1
    assert live.master.latest is None
