"""The safety states without processes: the slave's watchdog and hold, the master's fade, on a fake clock.

The tick protocols are pure, so a test drives them with the times and inputs it chooses; a station on a
stand-in session (its clock replaced by the test's) shows that the real-time scaffold feeds them what
arrives and publishes what they decide.
"""

from __future__ import annotations

import math
import threading
import time
import typing

import msgspec
import pytest

from common.messages import (
    MASTER_STATE,
    SLAVE_FEEDBACK,
    SLAVE_STATUS,
    MasterState,
    SlaveFeedback,
    Status,
    Time,
    envelope,
    key,
)
from common.safety import ESTOP, FADING, RUNNING, SAFE, WAITING
from master_station.protocol import MasterProtocol
from runtime.station import StationOptions
from slave_station.protocol import SlaveProtocol
from slave_station.station import SlaveStation
from tests.conftest import paper
from tests.stand_in import StandInSession

MS = 1_000_000
TICK_NS = 1 * MS  # the paper example's 1 kHz


class Stamps:
    """Sequence numbers per stream and the time the test sets."""

    def __init__(self) -> None:
        self.now_ns = 0
        self.seq: dict[str, int] = {}

    def __call__(self, stream: str) -> dict[str, object]:
        self.seq[stream] = self.seq.get(stream, -1) + 1
        return envelope(self.seq[stream], self.now_ns, self.now_ns)


def master_state(seq: int, position_m: float = 0.0, velocity_m_per_s: float = 0.0) -> MasterState:
    return MasterState(**envelope(seq, seq * TICK_NS, 0), position_m=position_m,
                       velocity_m_per_s=velocity_m_per_s, operator_force_N=0.0, feedback_force_N=0.0,
                       reference_m=0.0, tick=seq)


def feedback(seq: int, force_N: float, valid: bool = True) -> SlaveFeedback:
    return SlaveFeedback(**envelope(seq, seq * TICK_NS, 0), held_estimate_N=force_N,
                         display_force_N=force_N, phase=2, cycle=0, slave_position_m=0.0, master_seq=seq,
                         master_mono=Time(0, 0), valid=valid)


def run_slave(slave: SlaveProtocol, stamps: Stamps, ticks: range, arrivals: set[int],
              master: dict[int, MasterState]) -> list[str]:
    """Tick the slave; a master state arrives at each tick in ``arrivals``. Returns the state per tick."""
    states = []
    latest, arrived = None, None
    for k in ticks:
        stamps.now_ns = k * TICK_NS
        slave.publish()
        if k in arrivals:
            latest, arrived = master[k], k * TICK_NS
        slave.advance(latest, None if arrived is None else stamps.now_ns - arrived)
        states.append(slave.state)
    return states


def test_the_slave_enters_its_safe_hold_exactly_a_watchdog_after_the_last_master_state_and_resumes() -> None:
    scenario = paper()
    watchdog_ticks = round(scenario.safety.watchdog_ms * MS / TICK_NS)  # 50
    stamps = Stamps()
    slave = SlaveProtocol(scenario, stamps)
    master = {k: master_state(k, 0.01 * k / 1000) for k in range(1000)}
    last = 300  # the stream stops after this tick and returns at 500
    arrivals = {*range(10, last + 1), *range(500, 1000)}
    states = run_slave(slave, stamps, range(1000), arrivals, master)
    assert states[:10] == [WAITING] * 10  # no master state yet: the scenario has not started
    assert states[10:last + watchdog_ticks] == [RUNNING] * (last + watchdog_ticks - 10)
    # Silent for exactly watchdog_ms at tick last + 50: not fresh any more.
    assert states[last + watchdog_ticks:500] == [SAFE] * (500 - last - watchdog_ticks)
    assert states[500:] == [RUNNING] * 500
    changes = [(c.before, c.after) for c in slave.safety.take_changes()]
    assert changes == [(WAITING, RUNNING), (RUNNING, SAFE), (SAFE, RUNNING)]


def test_the_safe_hold_leaves_the_memory_and_the_estimate_alone_and_bounds_its_force() -> None:
    # A 1 kg slave chasing a master at 0.2 m/s when the stream stops: the hold's damping (critical for the
    # 10 kg end of the range, 89 N s/m) asks for more than the 2 N limit, so the hold saturates.
    limit_N = 2.0
    scenario = paper(f"safety.hold_force_limit_N={limit_N}")
    stamps = Stamps()
    slave = SlaveProtocol(scenario, stamps)
    mass = scenario.plant.slave_mass_kg
    master = {k: master_state(k, 0.2 * k * TICK_NS / 1e9, 0.2) for k in range(2000)}
    latest = None
    memory_before = held_before = None
    mean_forces, memories = [], []
    for k in range(2000):
        stamps.now_ns = k * TICK_NS
        fb, _ = slave.publish()
        if k < 1000:
            latest = master[k]
        silent = stamps.now_ns - latest.seq * TICK_NS
        if slave.state == SAFE:
            memories.append((slave.core.registers, fb.held_estimate_N))
        _, v_before = slave.core.state
        state_before = slave.state
        slave.advance(latest, silent)
        if state_before == RUNNING and slave.state == SAFE:
            memory_before, held_before = slave.core.registers, slave.core.held_estimate_N
        if slave.state == SAFE:
            _, v_after = slave.core.state
            # F_E is 0.5 sin(2 pi t) N: what is left of m dv/dt over the tick is the hold's mean force.
            t = k * TICK_NS / 1e9
            mean_forces.append(mass * (v_after - v_before) / (TICK_NS / 1e9)
                               - 0.5 * math.sin(2 * math.pi * (t + 0.0005)))
    assert memory_before is not None and memories, "the slave never entered its safe hold"
    assert all(registers == memory_before and held == held_before for registers, held in memories)
    assert max(abs(f) for f in mean_forces) <= limit_N * (1 + 1e-3)
    # The limit is reached (the hold saturates at first), so the bound above is the limit's doing.
    assert max(abs(f) for f in mean_forces) >= limit_N * (1 - 1e-3)


def test_the_master_fades_its_force_to_zero_over_fade_ms_after_a_watchdog_of_silence() -> None:
    scenario = paper()
    fade_ticks = round(scenario.safety.fade_ms * MS / TICK_NS)  # 100
    watchdog_ticks = round(scenario.safety.watchdog_ms * MS / TICK_NS)  # 50
    stamps = Stamps()
    master = MasterProtocol(scenario, stamps)
    force_N, last = 2.0, 200
    applied, states = [], []
    latest, arrived = None, None
    for k in range(600):
        stamps.now_ns = k * TICK_NS
        if 5 <= k <= last or k >= 500:
            latest, arrived = feedback(k, force_N), stamps.now_ns
        state = master.publish(stamps.now_ns, latest, None if arrived is None else stamps.now_ns - arrived)
        master.advance()
        applied.append(state.feedback_force_N)
        states.append(master.state)
    assert states[:5] == [WAITING] * 5 and applied[:5] == [0.0] * 5
    assert applied[5:last + watchdog_ticks] == [force_N] * (last + watchdog_ticks - 5)
    start = last + watchdog_ticks
    assert states[start:500] == [FADING] * (500 - start)
    # A linear ramp from the last force to zero over fade_ms, then zero.
    expected = [force_N * max(0.0, 1.0 - j / fade_ticks) for j in range(500 - start)]
    assert applied[start:500] == pytest.approx(expected, abs=1e-12)
    assert states[500:] == [RUNNING] * 100 and applied[500:] == [force_N] * 100


def test_the_master_fades_when_the_feedback_is_flagged_invalid_and_stops_at_once_on_the_estop() -> None:
    scenario = paper()
    stamps = Stamps()
    master = MasterProtocol(scenario, stamps)
    master.publish(0, feedback(0, 3.0), 0)
    assert master.state == RUNNING
    state = master.publish(TICK_NS, feedback(1, 3.0, valid=False), 0)
    assert master.state == FADING and state.feedback_force_N == 3.0  # the fade starts from the last force
    assert master.safety.changes[-1].why == "feedback flagged invalid"
    state = master.publish(2 * TICK_NS, feedback(2, 3.0), 0, estop=True)
    assert master.state == ESTOP and state.feedback_force_N == 0.0


def test_a_station_on_a_stand_in_session_feeds_its_protocol_what_arrives_and_publishes_its_decision(
        monkeypatch: pytest.MonkeyPatch) -> None:
    clock = {"now": 0}
    monkeypatch.setattr(SlaveStation, "now_ns", lambda self: clock["now"])
    session = StandInSession()
    station = SlaveStation(StationOptions(pair="t", quiet=True), paper(), session)  # type: ignore[arg-type]
    watchdog_ticks = round(station.scenario.safety.watchdog_ms * MS / TICK_NS)
    valid = []
    for k in range(200):
        clock["now"] = k * TICK_NS
        if k < 100:
            session.deliver(key("t", MASTER_STATE), msgspec.msgpack.encode(master_state(k)))
        station.report_changes(station.tick())
        _, payload = next(item for item in reversed(session.sent) if item[0] == key("t", SLAVE_FEEDBACK))
        valid.append(msgspec.msgpack.decode(payload, type=SlaveFeedback).valid)
    # Feedback published at a boundary carries the state decided in the tick before it.
    first_safe = 99 + watchdog_ticks
    assert valid[1:first_safe + 1] == [True] * first_safe
    assert valid[first_safe + 1:] == [False] * (199 - first_safe)
    assert [entry.split(" ", 1)[1] for entry in station.transitions] == [
        "waiting -> running: master state received",
        f"running -> safe: no master state for {station.scenario.safety.watchdog_ms:g} ms",
    ]


def test_an_outage_offline_puts_the_slave_in_its_safe_hold_for_the_outage_less_the_watchdog() -> None:
    # A d = 5 ms link dark for 500 ms from t = 3 s: the last master state before it was sent one tick h
    # earlier and arrived d later; the slave holds from a watchdog W after that until the first state
    # sent after the outage arrives, d after its end: outage + h - W. The master fades from W after the
    # last feedback's arrival until the first valid feedback arrives, which the slave sends one tick after
    # it resumed: outage + d + 2 h - W.
    from scenarios.offline import run_offline
    from scenarios.report.summary import summarize

    scenario = paper("link.master_to_slave.delay_ms=5", "link.slave_to_master.delay_ms=5",
                     "link.master_to_slave.outages=[[3.0, 0.5]]",
                     "link.slave_to_master.outages=[[3.0, 0.5]]")
    h, d, watchdog, outage = 1e-3, 5e-3, scenario.safety.watchdog_ms / 1e3, 0.5
    safety = summarize(run_offline(scenario).trace, scenario, "offline")["safety"]
    assert safety["slave"]["safe_entries"] == 1 and safety["master"]["safe_entries"] == 1
    assert safety["slave"]["safe_s"] == pytest.approx(outage + h - watchdog, abs=1e-9)
    assert safety["master"]["safe_s"] == pytest.approx(outage + d + 2 * h - watchdog, abs=1e-9)
    assert safety["slave"]["estop_s"] == 0.0 and sum(safety["slave"]["rejected"].values()) == 0


def test_a_run_without_faults_reports_no_safety_event_even_behind_a_link_slower_than_the_watchdog() -> None:
    # Behind a 100 ms link the first master state reaches the slave only after twice the 50 ms watchdog;
    # a station that has received nothing yet does not trip its watchdog.
    from scenarios.offline import run_offline
    from scenarios.report.summary import summarize

    for overrides in ((), ("link.master_to_slave.delay_ms=100", "link.slave_to_master.delay_ms=100")):
        scenario = paper("duration_s=1", *overrides)
        safety = summarize(run_offline(scenario).trace, scenario, "offline")["safety"]
        quiet = all(figures["safe_entries"] == 0 and figures["safe_s"] == 0.0 for figures in safety.values())
        assert quiet, (overrides, safety)


def test_a_slave_that_held_during_the_run_stops_at_the_masters_last_state(
        monkeypatch: pytest.MonkeyPatch) -> None:
    # A watchdog trip leaves the slave fewer operating ticks than the master; the master's last state
    # (tick N) must still end its run, or a hand-started slave holds until it is stopped. The run is
    # real time (the station's own deadline loop) on a stand-in session; a timer stops a slave that
    # did not stop by itself, which the test then reports.
    scenario = paper("duration_s=0.3")
    session = StandInSession()
    station = SlaveStation(StationOptions(pair="t", quiet=True, duration_s=0.3, sched_fifo=False),
                           scenario, session)  # type: ignore[arg-type]
    silent, last = range(50, 130), 200  # 80 ms without master states, more than the 50 ms watchdog
    ticks = {"k": 0}
    tick = SlaveStation.tick

    def tick_with_arrivals(self: SlaveStation) -> int:
        k = ticks["k"]
        if k not in silent and k <= last:
            state = master_state(k)
            if k == last:
                state = msgspec.structs.replace(state, tick=scenario.ticks)
            session.deliver(key("t", MASTER_STATE), msgspec.msgpack.encode(state))
        ticks["k"] = k + 1
        return tick(self)

    monkeypatch.setattr(SlaveStation, "tick", tick_with_arrivals)
    stopped = threading.Event()

    def stop() -> None:
        stopped.set()
        station.stopping = True

    timer = threading.Timer(10.0, stop)
    timer.start()
    try:
        assert station.run() == 0
    finally:
        timer.cancel()
    assert not stopped.is_set(), f"the slave held on after the master's last state ({ticks['k']} ticks)"
    assert ticks["k"] == last + 1
    assert [entry.split(" ", 1)[1] for entry in station.transitions][-1] == \
        "running -> safe: shutdown: the master finished the run"


def test_the_slave_s_messages_built_after_its_step_report_the_boundary_before_it() -> None:
    # The station takes the boundary's values, steps with the new master state, and only then builds
    # the feedback and truth of that boundary: what they report must be the boundary's, not the step's.
    stamps = Stamps()
    before, after = SlaveProtocol(paper(), stamps), SlaveProtocol(paper(), stamps)
    for k in range(40):  # into the second period, the slave moving towards the master at 1 cm
        stamps.now_ns = k * TICK_NS
        state = master_state(k, position_m=0.01, velocity_m_per_s=0.0)
        expected = before.publish()
        before.advance(state, 0)
        boundary = after.boundary()
        after.advance(state, 0)
        built = after.messages(boundary)
        for sent, reference in zip(built, expected, strict=True):
            assert msgspec.structs.asdict(sent) | {"seq": 0} == msgspec.structs.asdict(reference) | {"seq": 0}
    # The step moved the slave: the boundary's position is not the one after it.
    assert after.core.state[0] != built[0].slave_position_m


def _locked_slave_fed_by_a_thread(monkeypatch: pytest.MonkeyPatch, fail_at: int | None = None
                                  ) -> tuple[StandInSession, list[str], typing.Callable[[], int]]:
    """A phase-locked slave on a stand-in session, and a thread that delivers a master state every 1 ms.

    Returns the session, the name of the thread that ran each tick, and the slave's run (which starts
    the thread, and stops it and the station whatever happens).
    """
    scenario = paper("duration_s=0.2")
    session = StandInSession()
    # As the runner starts it: no --duration-s, the master's last state ends the run.
    station = SlaveStation(StationOptions(pair="t", quiet=True, sched_fifo=False, phase_lock=True),
                           scenario, session)  # type: ignore[arg-type]
    threads: list[str] = []
    tick = SlaveStation.tick

    def recording_tick(self: SlaveStation) -> int:
        threads.append(threading.current_thread().name)
        if fail_at is not None and len(threads) >= fail_at and threading.current_thread().name == "zenoh":
            raise RuntimeError("a tick failed on zenoh's thread")
        return tick(self)

    monkeypatch.setattr(SlaveStation, "tick", recording_tick)
    done = threading.Event()

    def deliver() -> None:
        for k in range(scenario.ticks + 1):
            if done.is_set():
                return
            state = master_state(k)
            if k == scenario.ticks:  # the master's last state ends the slave's run
                state = msgspec.structs.replace(state, tick=scenario.ticks)
            session.deliver(key("t", MASTER_STATE), msgspec.msgpack.encode(state))
            time.sleep(TICK_NS / 1e9)

    def run() -> int:
        sender = threading.Thread(target=deliver, name="zenoh", daemon=True)
        timer = threading.Timer(10.0, lambda: setattr(station, "stopping", True))
        sender.start()
        timer.start()
        try:
            return station.run()
        finally:
            done.set()
            timer.cancel()
            sender.join()

    return session, threads, run


def test_a_locked_slave_runs_its_ticks_on_the_thread_that_delivers_its_states(
        monkeypatch: pytest.MonkeyPatch) -> None:
    session, threads, run = _locked_slave_fed_by_a_thread(monkeypatch)
    assert run() == 0
    # Each state that comes while no tick runs, within a period of its tick's deadline, is used by a
    # tick on the thread that delivered it; the tick thread runs the others, at their deadlines. A busy
    # machine changes the share, not that ticks run on arrival, that the last Status counts them, and
    # that the run ends at the master's last state.
    last = msgspec.msgpack.decode(next(payload for stream, payload in reversed(session.sent)
                                       if stream == key("t", SLAVE_STATUS)), type=Status)
    assert last.phase_locked and last.ticks_on_arrival == threads.count("zenoh") > 0
    assert last.ticks == len(threads)
    assert set(threads) <= {"zenoh", threading.current_thread().name}
    assert last.transitions[-1].split(" ", 1)[1] == "running -> safe: shutdown: the master finished the run"


def test_a_tick_that_fails_on_zenohs_thread_fails_the_station(monkeypatch: pytest.MonkeyPatch) -> None:
    # zenoh would only log an exception of its callback; the station must not go on as if nothing happened.
    _, threads, run = _locked_slave_fed_by_a_thread(monkeypatch, fail_at=20)
    with pytest.raises(RuntimeError, match="a tick failed on zenoh's thread"):
        run()
    # The failed tick was the last: no thread ran another after it.
    assert len(threads) >= 20 and threads[-1] == "zenoh"
