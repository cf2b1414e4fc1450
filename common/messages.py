"""Wire messages between the stations, and the keys they travel on.

Every message is a msgspec Struct encoded as MessagePack, with a schema version, the sender's epoch and
sequence number, and its monotonic and wall-clock timestamps in nanoseconds. The offline runtime
exchanges the same structs, so recordings of both runtimes have the same channels and schemas.
"""

from __future__ import annotations

from typing import Protocol

import msgspec

SCHEMA_VERSION = 1


class Stamper(Protocol):
    """What a runtime gives a station's tick protocol to stamp the messages it builds."""

    def __call__(self, stream: str) -> dict[str, int]:
        """The envelope of the next message on ``stream``: ``epoch``, ``seq``, ``mono_ns`` and ``wall_ns``."""
        ...


class Message(msgspec.Struct, kw_only=True):
    """Fields common to every message."""

    schema_version: int = SCHEMA_VERSION
    epoch: int = 0
    seq: int
    mono_ns: int
    wall_ns: int


class MasterState(Message, kw_only=True):
    """The master's state at a tick boundary, and the feedback force it applies over that tick.

    ``tick`` is the master core's tick, k in t_k = k / rate_hz: the operator's time. It stays 0 while the
    master waits for the slave, so the last state with tick k is the master as it truly was at t_k.
    """

    position_m: float
    velocity_m_per_s: float
    operator_force_N: float
    feedback_force_N: float
    reference_m: float
    tick: int = 0


class SlaveFeedback(Message, kw_only=True):
    """What the slave streams back: the held estimate and the force the master should display."""

    held_estimate_N: float
    display_force_N: float
    phase: int
    cycle: int
    slave_position_m: float
    master_seq: int
    master_mono_ns: int
    valid: bool = True


class SlaveTruth(Message, kw_only=True):
    """Ground truth at the slave, for the recording only: no station may use it."""

    environment_force_N: float
    slave_position_m: float
    slave_velocity_m_per_s: float
    instantaneous_estimate_N: float
    held_estimate_N: float
    phase: int


class LinkDecision(Message, kw_only=True):
    """What the link did with one copy of a message: delivered at ``delivered_ns``, or dropped.

    ``reason`` says why a copy was dropped (``"loss"``, ``"gilbert_elliott"``, ``"outage"``) or that it was
    sent ahead of the delayed ones (``"reordered"``); it is empty for a copy delivered normally.
    ``delivered_ns`` is -1 for a dropped copy. A duplicated message has a second decision with
    ``duplicate`` true.
    """

    direction: str
    message_seq: int
    sent_ns: int
    delivered_ns: int
    dropped: bool
    reason: str = ""
    duplicate: bool = False


class Status(Message, kw_only=True):
    """A station's health, published at 10 Hz: loop timing, inputs, link and safety state."""

    station: str
    state: str
    sched_fifo: bool
    ticks: int
    deadline_misses: int
    lateness_p50_us: float
    lateness_p99_us: float
    lateness_max_us: float
    lateness_histogram: list[int]
    accepted: int
    rejected: dict[str, int]
    latency_p50_ms: float
    latency_p99_ms: float
    clock_offset_ns: int
    round_trip_ns: int
    peer_epoch: int
    transitions: list[str]


class EmergencyStop(Message, kw_only=True):
    """Engage (or re-arm) the emergency stop of a pair: both stations hold their safe state meanwhile.

    It is sent as the payload of a query on :data:`EMERGENCY_STOP`; every station that receives it
    answers with an :class:`EmergencyStopAck`, and passes it on to its peer (:func:`estop_relay_key`), whose
    acknowledgement it forwards, so that a command that reaches one station reaches both.
    """

    engaged: bool
    reason: str = ""


class EmergencyStopAck(Message, kw_only=True):
    """A station's answer to an emergency-stop command: who it is, and its state once the command holds.

    ``command_epoch`` and ``command_seq`` are those of the command answered; ``engaged`` is the
    emergency stop as the station holds it now, ``state`` its state after its next tick.
    """

    station: str
    state: str
    engaged: bool
    command_epoch: int
    command_seq: int


class ClockPing(Message, kw_only=True):
    """The first half of an NTP-style exchange: sent at the sender's ``mono_ns`` (t1)."""

    origin: str


class ClockPong(Message, kw_only=True):
    """The answer to a ping: t1 echoed, t2 when it arrived, and t3 (this message's ``mono_ns``)."""

    origin: str
    ping_mono_ns: int
    received_mono_ns: int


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


#: The message type of every stream a pair publishes (besides the link decisions).
STREAM_TYPES: dict[str, type[Message]] = {
    MASTER_STATE: MasterState,
    SLAVE_FEEDBACK: SlaveFeedback,
    SLAVE_TRUTH: SlaveTruth,
    MASTER_STATUS: Status,
    SLAVE_STATUS: Status,
    EMERGENCY_STOP: EmergencyStop,
    **{clock_key(station, "ping"): ClockPing for station in ("master", "slave")},
    **{clock_key(station, "pong"): ClockPong for station in ("master", "slave")},
}
LINK_PREFIX = "link/"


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
