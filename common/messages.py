"""Wire messages between the stations, and the keys they travel on.

Every message is a msgspec Struct encoded as MessagePack, with a schema version, the sender's epoch and
sequence number, and its monotonic and wall-clock times. The offline runtime exchanges the same
structs, and recordings and the live view carry them as JSON, so every field must read the same in any
JSON client: each field has one JSON type, every object declares its properties, and every integer lies
within ±(2**53 - 1), which JavaScript numbers hold exactly. So an epoch is a string of hex digits, an
instant or a span of time is a :class:`Time` (``{sec, nsec}``, as Foxglove's own schemas carry time), and
integers are bounded: a decoder refuses a message outside the bounds as malformed. The Python names of
the times in nanoseconds (``mono_ns``, ``wall_ns``, ...) are read-only properties.

Every field says what it is, in its unit, in its ``description``: ``docs/messages.md`` is generated from
them (``python -m scenarios.recording.message_docs``).
"""

import math
import typing
from typing import Annotated, Any, Protocol

import msgspec
from msgspec import Meta

#: Version 2: epochs as strings, times as {sec, nsec}, bounded integers, the rejections as a struct.
SCHEMA_VERSION = 2
#: The largest integer a JavaScript number (a double) holds exactly.
MAX_SAFE_INTEGER = 2**53 - 1
NS_PER_S = 1_000_000_000


def _int(description: str, ge: int = -MAX_SAFE_INTEGER, le: int = MAX_SAFE_INTEGER) -> Any:
    return Annotated[int, Meta(ge=ge, le=le, description=description)]


def _float(description: str) -> Any:
    return Annotated[float, Meta(description=description)]


def _text(description: str, **constraints: Any) -> Any:
    return Annotated[str, Meta(description=description, **constraints)]


class Time(msgspec.Struct, frozen=True, gc=False):
    """An instant or a span of time, ``sec + nsec / 1e9`` seconds, as Foxglove's schemas carry time."""

    sec: _int("whole seconds, rounded down (negative before the origin)")
    nsec: _int("nanoseconds past sec", ge=0, le=NS_PER_S - 1)

    @classmethod
    def from_ns(cls, ns: int) -> "Time":
        """The time of an integer number of nanoseconds.

        Parameters
        ----------
        ns : int
            Nanoseconds; negative values give a negative ``sec`` and ``0 <= nsec < 1e9``.

        Returns
        -------
        Time
            The same time.
        """
        sec, nsec = divmod(ns, NS_PER_S)
        return cls(sec, nsec)

    @property
    def ns(self) -> int:
        """The time in nanoseconds."""
        return self.sec * NS_PER_S + self.nsec



#: The zero time: the clock offset and round trip before any clock exchange (and of two stations on one
#: virtual clock), and a feedback's ``master_mono`` before it tracked any master state.
ZERO_TIME = Time(0, 0)

def _flag(description: str) -> Any:
    return Annotated[bool, Meta(description=description)]


def _time(description: str) -> Any:
    return Annotated[Time, Meta(description=description)]


#: An epoch: a sender's random id, new at every start, as 1 to 16 lowercase hex digits.
EPOCH_PATTERN = "^[0-9a-f]{1,16}$"
#: The epoch of the offline runtime's messages and of a message built without one.
NO_EPOCH = "0"


class Stamper(Protocol):
    """What a runtime gives a station's tick protocol to stamp the messages it builds."""

    def __call__(self, stream: str) -> dict[str, Any]:
        """The envelope of the next message on ``stream``: ``epoch``, ``seq``, ``mono`` and ``wall``."""
        ...


def envelope(seq: int, mono_ns: int, wall_ns: int, epoch: str = NO_EPOCH) -> dict[str, Any]:
    """The fields every message starts with, from times in nanoseconds.

    Parameters
    ----------
    seq : int
        The sequence number on the message's stream.
    mono_ns, wall_ns : int
        The sender's monotonic and Unix wall-clock times.
    epoch : str
        The sender's epoch.

    Returns
    -------
    dict
        ``epoch``, ``seq``, ``mono`` and ``wall``, to be passed to a message's constructor.
    """
    return {"epoch": epoch, "seq": seq, "mono": Time.from_ns(mono_ns), "wall": Time.from_ns(wall_ns)}


class Message(msgspec.Struct, kw_only=True):
    """Fields common to every message."""

    schema_version: _int("the wire format's version; a station refuses any other as wrong_version") \
        = SCHEMA_VERSION
    epoch: _text("the sender's epoch: random, new at every start of its process (hex)",
                 pattern=EPOCH_PATTERN) = NO_EPOCH
    seq: _int("the sender's sequence number on this stream, from 0 in each epoch", ge=0)
    mono: _time("when it was sent, on the sender's monotonic clock (offline: virtual time from 0)")
    wall: _time("when it was sent, on the sender's wall clock, Unix time (offline: virtual time from 0)")

    @property
    def mono_ns(self) -> int:
        """``mono`` in nanoseconds."""
        return self.mono.ns

    @property
    def wall_ns(self) -> int:
        """``wall`` in nanoseconds."""
        return self.wall.ns


class MasterState(Message, kw_only=True):
    """The master's state at a tick boundary, and the feedback force it applies over that tick.

    ``tick`` is the master core's tick, k in t_k = k / rate_hz: the operator's time. It stays 0 while the
    master waits for the slave, so the last state with tick k is the master as it truly was at t_k.
    """

    position_m: _float("x_M, the master's position (m)")
    velocity_m_per_s: _float("v_M, the master's velocity (m/s)")
    operator_force_N: _float("F_H, the operator's force on the master (N)")
    feedback_force_N: _float("the feedback force the master applies over the coming tick (N)")
    reference_m: _float("x_ref, the operator's reference position (m)")
    tick: _int("k of t_k = k / rate_hz, the operator's time; 0 while waiting for the slave", ge=0) = 0


class SlaveFeedback(Message, kw_only=True):
    """What the slave streams back: the held estimate and the force the master should display."""

    held_estimate_N: _float("F̄, the estimate of F_E held since the last phase-1 end (N)")
    display_force_N: _float("the force the master should display (N)")
    phase: _int("1 estimating, 2 tracking", ge=0)
    cycle: _int("k of the period kT <= t < (k+1)T", ge=0)
    slave_position_m: _float("x_S, the slave's position (m)")
    master_seq: _int("the seq of the master state the last tick tracked; -1 before the first", ge=-1)
    master_mono: _time("that master state's mono; zero while master_seq is -1")
    valid: _flag("false while the slave does not track the master (not running)") = True

    @property
    def master_mono_ns(self) -> int:
        """``master_mono`` in nanoseconds."""
        return self.master_mono.ns


class SlaveTruth(Message, kw_only=True):
    """Ground truth at the slave, for the recording only: no station may use it."""

    environment_force_N: _float("F_E, the environment's true force on the slave (N)")
    slave_position_m: _float("x_S, the slave's position (m)")
    slave_velocity_m_per_s: _float("v_S, the slave's velocity (m/s)")
    instantaneous_estimate_N: _float("F̂ = K0 v_S, the observer's instantaneous estimate (N)")
    held_estimate_N: _float("F̄, the held estimate (N)")
    phase: _int("1 estimating, 2 tracking", ge=0)
    estimate_error_N: _float("F̄ - F_E, the held estimate's error (N)")
    tracking_error_m: _float("x_M - x_S, with x_M the master state the slave tracks (0 before the first): "
                             "the error its controller sees, which lags the master by the link's delay (m)")


class LinkDecision(Message, kw_only=True):
    """What the link did with one copy of a message: delivered at ``delivered``, or dropped.

    ``reason`` says why a copy was dropped (``"loss"``, ``"gilbert_elliott"``, ``"outage"``) or that it was
    sent ahead of the delayed ones (``"reordered"``); it is empty for a copy delivered normally. A
    duplicated message has a second decision with ``duplicate`` true.
    """

    direction: _text("master_to_slave or slave_to_master")
    message_seq: _int("the seq of the message decided about; -1 for a payload that did not decode", ge=-1)
    sent: _time("when it was sent, on the link's clock (real time: the emulator's monotonic clock)")
    delivered: _time("when it is delivered, on the same clock; -1 ns ({sec: -1, nsec: 999999999}) if "
                     "dropped")
    dropped: _flag("the copy was dropped")
    reason: _text("why it was dropped (loss, gilbert_elliott, outage) or reordered; empty: delivered "
                  "normally") = ""
    duplicate: _flag("a second copy of the message") = False

    @property
    def sent_ns(self) -> int:
        """``sent`` in nanoseconds."""
        return self.sent.ns

    @property
    def delivered_ns(self) -> int:
        """``delivered`` in nanoseconds (-1 for a dropped copy)."""
        return self.delivered.ns


def _rejections(reason: str) -> Any:
    return _int(f"refused as {reason}", ge=0)


class Rejections(msgspec.Struct, kw_only=True, gc=False):
    """Messages a station refused, by reason, in the order the reasons are checked (see common.wire)."""

    malformed: _int("undecodable, truncated, or a field out of its bounds", ge=0) = 0
    wrong_version: _int("another schema_version", ge=0) = 0
    non_finite: _int("a NaN or an infinity", ge=0) = 0
    foreign_epoch: _int("another epoch while the stream is live", ge=0) = 0
    duplicate: _int("the seq of the message held", ge=0) = 0
    out_of_order: _int("a seq behind the message held", ge=0) = 0
    stale: _int("older than safety.stale_ms (once the clocks are synchronised)", ge=0) = 0
    from_future: _int("stamped more than safety.stale_ms ahead", ge=0) = 0
    seq_jump: _int("further ahead in seq than a sender at the scenario's rate could be", ge=0) = 0
    unsolicited: _int("a clock pong answering no ping of ours, or with times that are not causal", ge=0) = 0

    def keys(self) -> tuple[str, ...]:
        """The reasons."""
        return self.__struct_fields__

    def __getitem__(self, reason: str) -> int:
        return getattr(self, reason)

    def items(self) -> list[tuple[str, int]]:
        """``(reason, count)`` for every reason."""
        return [(reason, getattr(self, reason)) for reason in self.__struct_fields__]


class Status(Message, kw_only=True):
    """A station's health, published at 10 Hz: loop timing, inputs, link and safety state."""

    station: _text("master or slave")
    state: _text("waiting, running, safe (slave), fading (master) or estop")
    sched_fifo: _flag("the loop runs under SCHED_FIFO")
    phase_locked: _flag("the ticks are locked to the input's arrivals (the slave's --phase-lock)") = False
    ticks: _int("ticks run since the start", ge=0)
    ticks_on_arrival: _int("of them, ticks that started as their input arrived, on the thread that "
                           "received it (a phase-locked slave; the others waited for their deadline)",
                           ge=0) = 0
    deadline_misses: _int("ticks whose work ended after the next deadline, since the start", ge=0)
    lateness_p50_us: _float("median wake-up lateness in the last status period (µs)")
    lateness_p99_us: _float("99th percentile of it (µs)")
    lateness_max_us: _float("largest of it (µs)")
    lateness_histogram: Annotated[list[_int("ticks", ge=0)], Meta(
        description="ticks by lateness since the start, in bins of runtime.ticker's edges")]
    accepted: _int("input messages accepted since the start", ge=0)
    rejected: Annotated[Rejections, Meta(description="input messages refused since the start, by reason")]
    latency_p50_ms: _float("median one-way latency of the inputs of the last status period, once the "
                           "clocks are synchronised (ms; not finite when none)")
    latency_p99_ms: _float("99th percentile of it (ms)")
    use_latency_p50_ms: _float("median time from the peer's publish of an input to this station's first "
                               "use of it in a tick, over the last status period, once the clocks are "
                               "synchronised (ms; not finite when none, and offline)") = math.nan
    use_latency_p99_ms: _float("99th percentile of it (ms)") = math.nan
    loop_delay_p50_ms: _float("master: median time from its publish of a state to its first use of the "
                              "feedback that echoes it, the loop delay an operator feels, over the last "
                              "status period, on its own clock (ms; not finite for the slave, when none, "
                              "and offline)") = math.nan
    loop_delay_p99_ms: _float("99th percentile of it (ms)") = math.nan
    clock_offset: _time("how far the peer's monotonic clock is ahead of this station's (zero before the "
                        "first clock exchange)")
    round_trip: _time("the round trip of the clock exchange that offset was measured with")
    peer_epoch: _text("the epoch of the peer's newest accepted input; 0 before the first",
                      pattern=EPOCH_PATTERN)
    transitions: Annotated[list[str], Meta(
        description="the last state changes, each '<mono ns> <before> -> <after>: <why>'")]

    @property
    def clock_offset_ns(self) -> int:
        """``clock_offset`` in nanoseconds."""
        return self.clock_offset.ns

    @property
    def round_trip_ns(self) -> int:
        """``round_trip`` in nanoseconds."""
        return self.round_trip.ns


class EmergencyStop(Message, kw_only=True):
    """Engage (or re-arm) the emergency stop of a pair: both stations hold their safe state meanwhile.

    It is sent as the payload of a query on :data:`EMERGENCY_STOP`; every station that receives it
    answers with an :class:`EmergencyStopAck`, and passes it on to its peer (:func:`estop_relay_key`), whose
    acknowledgement it forwards, so that a command that reaches one station reaches both.
    """

    engaged: _flag("true: engage; false: re-arm (release)")
    reason: _text("a note carried with the command and logged") = ""


class EmergencyStopAck(Message, kw_only=True):
    """A station's answer to an emergency-stop command: who it is, and its state once the command holds.

    ``command_epoch`` and ``command_seq`` are those of the command answered; ``engaged`` is the
    emergency stop as the station holds it now, ``state`` its state after its next tick.
    """

    station: _text("master or slave")
    state: _text("the station's state after its next tick")
    engaged: _flag("the emergency stop as the station holds it now")
    command_epoch: _text("the epoch of the command answered", pattern=EPOCH_PATTERN)
    command_seq: _int("the seq of the command answered", ge=0)


class ClockPing(Message, kw_only=True):
    """The first half of an NTP-style exchange: sent at the sender's ``mono`` (t1)."""

    origin: _text("the station that pings")


class ClockPong(Message, kw_only=True):
    """The answer to a ping: t1 echoed, t2 when it arrived, and t3 (this message's ``mono``)."""

    origin: _text("the station whose ping this answers")
    ping_mono: _time("t1: the ping's mono, on the pinging station's clock")
    received_mono: _time("t2: when the ping arrived, on this station's monotonic clock")

    @property
    def ping_mono_ns(self) -> int:
        """``ping_mono`` in nanoseconds."""
        return self.ping_mono.ns

    @property
    def received_mono_ns(self) -> int:
        """``received_mono`` in nanoseconds."""
        return self.received_mono.ns


def float_fields(kind: type[msgspec.Struct]) -> list[str]:
    """The fields of a struct that hold a float (whose value may be NaN or infinite).

    Parameters
    ----------
    kind : type
        A message struct.

    Returns
    -------
    list of str
        Their names, in declaration order.
    """
    def is_float(annotation: Any) -> bool:
        if typing.get_origin(annotation) is Annotated:
            annotation = typing.get_args(annotation)[0]
        return annotation is float

    return [f.name for f in msgspec.structs.fields(kind) if is_float(f.type)]


def key(pair: str, name: str) -> str:
    """The Zenoh key of one stream of a master-slave pair.

    Parameters
    ----------
    pair : str
        The pair's id.
    name : str
        The stream, e.g. ``"master/state"``.

    Returns
    -------
    str
        ``teleop/<pair>/<name>``.
    """
    return f"teleop/{pair}/{name}"


MASTER_STATE = "master/state"
SLAVE_FEEDBACK = "slave/feedback"
SLAVE_TRUTH = "slave/truth"
MASTER_STATUS = "master/status"
SLAVE_STATUS = "slave/status"
EMERGENCY_STOP = "estop"
LINK_MASTER_TO_SLAVE = "link/master_to_slave"
LINK_SLAVE_TO_MASTER = "link/slave_to_master"
STATIONS = ("master", "slave")


def estop_relay_key(station: str) -> str:
    """The stream name on which a station takes an emergency-stop command passed on by its peer.

    Parameters
    ----------
    station : str
        ``"master"`` or ``"slave"``: the station that answers there.

    Returns
    -------
    str
        ``<station>/estop/relay``.
    """
    return f"{station}/estop/relay"


def estop_ack_key(station: str) -> str:
    """The stream on which a station publishes its acknowledgements of emergency-stop commands.

    Parameters
    ----------
    station : str
        ``"master"`` or ``"slave"``.

    Returns
    -------
    str
        ``<station>/estop``.
    """
    return f"{station}/estop"


def clock_key(station: str, half: str) -> str:
    """The stream name of a station's clock pings or pongs.

    Parameters
    ----------
    station : str
        ``"master"`` or ``"slave"``: the sender.
    half : str
        ``"ping"`` or ``"pong"``.

    Returns
    -------
    str
        ``<station>/clock/<half>``.
    """
    return f"{station}/clock/{half}"


def liveliness_key(pair: str, station: str) -> str:
    """The liveliness token a running station declares: present while its process is up.

    Parameters
    ----------
    pair : str
        The pair's id.
    station : str
        ``"master"`` or ``"slave"``.

    Returns
    -------
    str
        ``teleop/<pair>/<station>/alive``.
    """
    return key(pair, f"{station}/alive")


def wire_encoding(kind: type[Message]) -> str:
    """The Zenoh encoding every sample of a message type declares: MessagePack, with the schema's name.

    Parameters
    ----------
    kind : type
        The message struct.

    Returns
    -------
    str
        E.g. ``application/msgpack;MasterState``.
    """
    return f"application/msgpack;{kind.__name__}"


#: The message type of every stream a pair's stations publish.
STREAM_TYPES: dict[str, type[Message]] = {
    MASTER_STATE: MasterState,
    SLAVE_FEEDBACK: SlaveFeedback,
    SLAVE_TRUTH: SlaveTruth,
    MASTER_STATUS: Status,
    SLAVE_STATUS: Status,
    **{estop_ack_key(station): EmergencyStopAck for station in STATIONS},
    **{clock_key(station, "ping"): ClockPing for station in STATIONS},
    **{clock_key(station, "pong"): ClockPong for station in STATIONS},
}
LINK_PREFIX = "link/"
#: The streams each direction of the link carries, the control stream first: its decisions go on
#: ``link/<direction>``, the others' on ``link/<direction>/<stream>``.
LINK_STREAMS: dict[str, tuple[str, ...]] = {
    "master_to_slave": (MASTER_STATE, MASTER_STATUS, clock_key("master", "ping"),
                        clock_key("master", "pong")),
    "slave_to_master": (SLAVE_FEEDBACK, SLAVE_STATUS, clock_key("slave", "ping"), clock_key("slave", "pong")),
}


def decision_stream(direction: str, stream: str) -> str:
    """The stream on which the link publishes its decisions about one stream of one direction.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    stream : str
        One of :data:`LINK_STREAMS` ``[direction]``.

    Returns
    -------
    str
        ``link/<direction>`` for the control stream, ``link/<direction>/<stream>`` for the others.
    """
    control = LINK_STREAMS[direction][0]
    return f"{LINK_PREFIX}{direction}" if stream == control else f"{LINK_PREFIX}{direction}/{stream}"


def pair_streams() -> dict[str, type[Message]]:
    """Every stream of a pair, the stations' and the link's decisions, with its message type.

    What a recording and the live view declare a channel for, whether or not a run publishes on it, so
    that every run of the same pair has the same channels.

    Returns
    -------
    dict
        Stream name (the key without ``teleop/<pair>/``) to message struct.
    """
    streams = dict(STREAM_TYPES)
    for direction, carried in LINK_STREAMS.items():
        for stream in carried:
            streams[decision_stream(direction, stream)] = LinkDecision
    return streams


def stream_type(name: str) -> type[Message] | None:
    """The message type of a stream.

    Parameters
    ----------
    name : str
        The stream name, the key without ``teleop/<pair>/``.

    Returns
    -------
    type or None
        The message Struct, or None for a stream no station publishes.
    """
    if name.startswith(LINK_PREFIX):
        return LinkDecision
    return STREAM_TYPES.get(name)
