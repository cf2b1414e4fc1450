"""Wire fuzzing against the running stations (issue 6, item 1): a flood of hostile payloads on every key.

A slave and a master run the paper example over loopback. An attacker session connects to both and,
for about 3 s at about 3 kHz, publishes hypothesis-generated payloads on every key a station subscribes
to (``master/state``, ``slave/feedback``, ``estop``, and both stations' ``clock/ping`` and
``clock/pong``): garbage, truncations, wrong shapes, deep nesting, other schema versions, NaN and
infinity, foreign epochs, replays, huge sequence jumps, timestamps far in the past and the future.

What may legitimately change a station's behaviour is left out, and only that: a valid emergency stop
is always a re-arm (``engaged = false``, which changes nothing while the stop is not engaged) rather
than an engage, and a valid clock ping or pong names neither station as its origin. A control message
that decodes is always one the stream must refuse (behind the live sequence, or stamped far from now):
a forged message that the rules accept would be obeyed, which is what authentication, not
validation, has to prevent.

Both stations must keep running through it: Status keeps coming at 10 Hz (no gap over 0.5 s), the
loop keeps its rate (ticks grow by rate_hz per second, within 5 %), the state is ``running`` but for
watchdog excursions (``safe``, ``fading``) shorter than 0.5 s that end by themselves (a loaded 2-core
machine trips the 50 ms watchdog now and then with no flood at all; anything the flood made the
stations obey would hold them out of ``running``, and estop or waiting are not allowed at all), the
hostile messages are counted under their reasons, each station keeps accepting its peer's stream, and
both processes stop cleanly afterwards without a traceback.
"""

from __future__ import annotations

import itertools
import signal
import threading
import time
import uuid
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager

import msgspec
import pytest
import zenoh
from hypothesis import Phase, given, settings
from hypothesis import strategies as st

from common.messages import (
    EMERGENCY_STOP,
    MASTER_STATE,
    MASTER_STATUS,
    MAX_SAFE_INTEGER,
    SLAVE_FEEDBACK,
    SLAVE_STATUS,
    ClockPing,
    ClockPong,
    EmergencyStop,
    MasterState,
    Message,
    SlaveFeedback,
    Status,
    Time,
    clock_key,
    key,
)
from common.wire import (
    FOREIGN_EPOCH,
    FROM_FUTURE,
    MALFORMED,
    NON_FINITE,
    OUT_OF_ORDER,
    SEQ_JUMP,
    STALE,
    WRONG_VERSION,
    WireDecoder,
)
from runtime.transport import free_loopback_port, peer_config
from tests.conftest import SCENARIOS
from tests.realtime_judging import OtherLoad
from tests.stations import Processes, station_args
from tests.test_fuzz_wire import CATEGORIES, SEEDS, Fuzz, decoder, hostile

#: Real-time processes: these tests run on their own, before the parallel part of the suite.
pytestmark = pytest.mark.realtime

PAPER = SCENARIOS / "paper_example.toml"
RATE_HZ = 1000.0  # timing.rate_hz of the paper example
STALE_NS = 200_000_000  # safety.stale_ms of the paper example

#: Every key a station subscribes to, and the message type it expects there.
TARGETS: dict[str, type[Message]] = {
    MASTER_STATE: MasterState,
    SLAVE_FEEDBACK: SlaveFeedback,
    EMERGENCY_STOP: EmergencyStop,
    clock_key("master", "ping"): ClockPing,
    clock_key("master", "pong"): ClockPong,
    clock_key("slave", "ping"): ClockPing,
    clock_key("slave", "pong"): ClockPong,
}
#: The reasons the flood must show up under, at each station (its control input is the other's stream).
EXPECTED_REASONS = {MALFORMED, WRONG_VERSION, NON_FINITE, FOREIGN_EPOCH, OUT_OF_ORDER, SEQ_JUMP, STALE,
                    FROM_FUTURE}

FLOOD_S = 3.0
FLOOD_RATE_HZ = 3000.0
#: Hypothesis examples, each a batch of payloads: BATCHES * BATCH = FLOOD_S * FLOOD_RATE_HZ.
BATCHES, BATCH = 300, 30


class Listener:
    """Status of both stations (as sent, NaN included) and the newest genuine control messages."""

    def __init__(self, pair: str) -> None:
        self.prefix = f"teleop/{pair}/"
        self.lock = threading.Lock()
        self.status: dict[str, list[tuple[int, Status]]] = defaultdict(list)
        self.latest: dict[str, Message] = {}
        self._status = msgspec.msgpack.Decoder(Status)
        self._control = {MASTER_STATE: WireDecoder(MasterState), SLAVE_FEEDBACK: WireDecoder(SlaveFeedback)}

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.monotonic_ns()
        name = str(sample.key_expr)[len(self.prefix):]
        payload = sample.payload.to_bytes()
        if name in (MASTER_STATUS, SLAVE_STATUS):
            with self.lock:
                self.status[name.split("/")[0]].append((arrival, self._status.decode(payload)))
        elif name in self._control:
            message = self._control[name].decode(payload)
            if not isinstance(message, str):
                with self.lock:
                    self.latest[name] = message

    def statuses(self, station: str) -> list[tuple[int, Status]]:
        with self.lock:
            return list(self.status[station])

    def last(self, station: str) -> Status | None:
        statuses = self.statuses(station)
        return statuses[-1][1] if statuses else None

    def wait_for(self, predicate, timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if predicate():
                return
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def _session(listen: int | None = None, connect: tuple[int, ...] = ()) -> zenoh.Config:
    return peer_config(listen=[] if listen is None else [f"tcp/127.0.0.1:{listen}"],
                       connect=[f"tcp/127.0.0.1:{port}" for port in connect])


@contextmanager
def listener(pair: str, port: int) -> Iterator[Listener]:
    sink = Listener(pair)
    with zenoh.open(_session(listen=port)) as session:
        session.declare_subscriber(f"teleop/{pair}/**", sink.on_sample)
        yield sink


#: Stamped with the send time, at the moment it is sent (the payloads are made before the flood starts).
STAMP_AT_SEND = -1


def _tame(name: str, kind: type[Message], payload: bytes, fuzz: Fuzz, live: dict[str, Message]) -> bytes:
    """The payload, unless it decodes to something a station would act on (see the module docstring)."""
    message = decoder(kind).decode(payload)
    if isinstance(message, str):
        return payload
    if kind is EmergencyStop:
        message = msgspec.structs.replace(message, engaged=False)
    elif kind in (ClockPing, ClockPong):
        message = msgspec.structs.replace(message, origin=f"attacker-{message.origin}"[:40])
    else:
        genuine = live[name]
        far_ns = fuzz.rng.randint(STALE_NS + 10**9, 10**15) * fuzz.rng.choice((1, -1))
        choice = fuzz.rng.randrange(4)
        if choice == 0:  # a replay: at or behind where the live stream already was
            message = msgspec.structs.replace(message, epoch=genuine.epoch,
                                              seq=max(0, genuine.seq - fuzz.rng.randint(0, 10**6)))
        elif choice == 1:  # another run's epoch, stamped far from now (refused even after a stall)
            epoch = f"{fuzz.rng.getrandbits(63):x}"
            message = msgspec.structs.replace(message, epoch=epoch if epoch != genuine.epoch else "f" * 16,
                                              mono=Time.from_ns(time.monotonic_ns() + far_ns))
        else:  # a huge sequence jump in the live epoch, stamped far from now or now
            message = msgspec.structs.replace(
                message, epoch=genuine.epoch,
                seq=genuine.seq + fuzz.rng.randint(10**6, MAX_SAFE_INTEGER - genuine.seq),
                mono=Time.from_ns(time.monotonic_ns() + far_ns if choice == 2 else STAMP_AT_SEND))
    return msgspec.msgpack.encode(message)


def _stamped(name: str, payload: bytes) -> bytes:
    """The payload, with the send time as its stamp if it was made with :data:`STAMP_AT_SEND`."""
    if name not in (MASTER_STATE, SLAVE_FEEDBACK):
        return payload
    message = decoder(TARGETS[name]).decode(payload)
    if isinstance(message, str) or message.mono_ns != STAMP_AT_SEND:
        return payload
    return msgspec.msgpack.encode(msgspec.structs.replace(message, mono=Time.from_ns(time.monotonic_ns())))


def hostile_payloads(live: dict[str, Message]) -> list[tuple[str, bytes]]:
    """BATCHES hypothesis examples of BATCH payloads each, spread over every target key."""
    payloads: list[tuple[str, bytes]] = []
    names = sorted(TARGETS)

    @settings(max_examples=BATCHES, deadline=None, database=None, phases=[Phase.generate])
    @given(category=st.sampled_from(CATEGORIES), seed=SEEDS)
    def batch(category: str, seed: int) -> None:
        fuzz = Fuzz(seed)
        for index in range(BATCH):
            name = names[index % len(names)]
            kind = TARGETS[name]
            # Half the batch of the example's category, the rest of any.
            case = hostile(kind, category if index % 2 else fuzz.rng.choice(CATEGORIES), fuzz)
            payloads.append((name, _tame(name, kind, case.payload, fuzz, live)))

    batch()
    # The hard cases on every key, whatever the draw: nesting far beyond the recursion limit, NaN.
    fuzz = Fuzz(0)
    for name, kind in TARGETS.items():
        fields = msgspec.to_builtins(live[name]) if name in live else fuzz.fields(kind)
        fields.update({k: v for k, v in (("origin", "attacker"), ("engaged", False)) if k in fields})
        deep = msgspec.msgpack.encode({**fields, "zz": 0})[:-1] + b"\x91" * 50_000 + b"\xc0"
        payloads.append((name, deep))
        if kind in (MasterState, SlaveFeedback):
            first_float = next(f for f, v in fields.items() if isinstance(v, float))
            payloads.append((name, msgspec.msgpack.encode({**fields, first_float: float("nan")})))
    return payloads


#: The longest a station may be out of ``running`` at a time: the watchdog (50 ms) tripping over a stall of
#: the machine and recovering by itself. Hostility that the stations obeyed would hold them there.
MAX_EXCURSION_S = 0.5


def _excursions(statuses: list[Status], since_ns: float) -> list[tuple[str, float]]:
    """Every stretch out of ``running`` since ``since_ns`` (station clock): its state and length in s."""
    def stamp_of(entry: str) -> int:
        return int(entry.split(" ", 1)[0])

    changes = sorted({entry for status in statuses for entry in status.transitions
                      if stamp_of(entry) >= since_ns}, key=stamp_of)
    stretches, left_ns, state = [], None, None
    for entry in changes:
        stamp, change = entry.split(" ", 1)
        old, new = change.split(":", 1)[0].split(" -> ")
        if old == "running":
            left_ns, state = int(stamp), new
        elif new == "running" and left_ns is not None:
            stretches.append((state, (int(stamp) - left_ns) / 1e9))
            left_ns = None
        elif left_ns is not None:  # from one excursion state to another: keep the worst name
            state = new if new not in ("safe", "fading") else state
    if left_ns is not None:
        stretches.append((state, (statuses[-1].mono_ns - left_ns) / 1e9))
    return stretches


def test_stations_ride_through_a_flood_of_hostile_messages(processes: Processes) -> None:
    load = OtherLoad()
    pair = f"test-{uuid.uuid4().hex[:8]}"
    slave_port, master_port, sink_port = free_loopback_port(), free_loopback_port(), free_loopback_port()
    with listener(pair, sink_port) as sink:
        slave = processes.start("slave", "slave_station.station",
                                *station_args(PAPER, pair, slave_port, [sink_port]))
        master = processes.start("master", "master_station.station",
                                 *station_args(PAPER, pair, master_port, [slave_port, sink_port]))

        def ready() -> bool:
            statuses = [sink.last(station) for station in ("master", "slave")]
            return all(s is not None and s.state == "running" and s.round_trip_ns > 0 for s in statuses) \
                and set(sink.latest) == {MASTER_STATE, SLAVE_FEEDBACK}

        sink.wait_for(ready, 30, "both stations running, with their clocks synchronised")
        time.sleep(0.5)
        with sink.lock:
            live = dict(sink.latest)
        payloads = hostile_payloads(live)
        before = {station: sink.last(station) for station in ("master", "slave")}
        with zenoh.open(_session(connect=(slave_port, master_port))) as attacker:
            publishers = {name: attacker.declare_publisher(key(pair, name)) for name in TARGETS}
            time.sleep(0.5)  # the stations learn of the attacker's publications
            start_ns = time.monotonic_ns()
            period_ns = FLOOD_S * 1e9 / len(payloads)
            for index, (name, payload) in enumerate(payloads):
                publishers[name].put(_stamped(name, payload))
                delay_ns = start_ns + index * period_ns - time.monotonic_ns()
                if delay_ns > 0:
                    time.sleep(delay_ns / 1e9)
            flood_end_ns = time.monotonic_ns()
            time.sleep(1.0)
        idle = load.idle()
        if not idle:
            # A station starved by other jobs may be riding through a stall just now: it comes back by
            # itself, and that is what is judged then, not how long it took.
            sink.wait_for(lambda: all(sink.last(s).state == "running" for s in ("master", "slave")), 10,
                          "both stations running again")
        end_ns = time.monotonic_ns()
        assert slave.poll() is None and master.poll() is None, "a station exited during the flood"

        for station in ("master", "slave"):
            window = [(t, s) for t, s in sink.statuses(station) if start_ns - 5e8 <= t <= end_ns]
            arrivals = [t for t, _ in window]
            assert arrivals[0] <= start_ns and arrivals[-1] >= flood_end_ns, f"{station}: Status stopped"
            gaps = [(b - a) / 1e9 for a, b in itertools.pairwise(arrivals)]
            busy = f"other processes used {load.share():.0%} of the machine"
            assert max(gaps) <= 0.5 or not idle, f"{station}: Status stalled for {max(gaps):.2f} s"
            # Ticks keep pace with the sender's clock: rate_hz per second, within 5 %.
            first, last = window[0][1], window[-1][1]
            rate = (last.ticks - first.ticks) / ((last.mono_ns - first.mono_ns) / 1e9)
            assert abs(rate - RATE_HZ) <= 0.05 * RATE_HZ, f"{station}: {rate:.0f} ticks/s"
            # It stays running: any excursion is the watchdog riding through a stall, over by itself.
            assert last.state == "running", f"{station} ended {last.state}: {last.transitions}"
            excursions = _excursions([s for _, s in window], start_ns - 5e8)
            # (On a busy machine a stall may last longer: each must still be a safe state, and over.)
            assert all(state in ("safe", "fading") and (length_s <= MAX_EXCURSION_S or not idle)
                       for state, length_s in excursions), f"{station} left running: {excursions}; {busy}"
            grew = {reason for reason in EXPECTED_REASONS
                    if last.rejected[reason] > before[station].rejected[reason]}
            assert grew == EXPECTED_REASONS, f"{station}: nothing counted under {EXPECTED_REASONS - grew}"
            assert last.accepted > before[station].accepted, f"{station} stopped accepting its peer"

        # Both stop cleanly, as after any run: exit 0, the final statistics line, no traceback.
        for proc in (master, slave):
            proc.send_signal(signal.SIGTERM)
        for role in ("master", "slave"):
            code, err = processes.output(role, timeout_s=30)
            assert code == 0, err
            assert "stopped after" in err and "Traceback" not in err and "callback error" not in err, err
