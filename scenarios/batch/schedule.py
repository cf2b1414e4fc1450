"""Each run's link, decided up front: every copy's fate, and what each station holds at every tick.

The link's decisions depend only on the send times and the seeded draws, never on what a message says
(:mod:`scenarios.link.impairment`), and a station's judgement of its input only on the copies' sequence
numbers, send times and arrival times (:mod:`runtime.latest_input`). In the offline runtime every stream
sends one message a tick, numbered from 0, at the tick boundaries. So before any physics runs, a run's
two streams can be decided whole: :func:`link_schedule` makes the decisions
:class:`~scenarios.link.impairment.ImpairedLink` makes, decision for decision, from the same uniforms
(message n owns draws n * DRAWS ... (n + 1) * DRAWS - 1 of its stream, whoever draws them), of which it
computes only those the stream's settings can read: a compiled PCG64 jumps from one message's draws to
the next, where numpy's generator would make all eleven; :func:`judge` then hands each copy to the
station at the first tick boundary at or after its due time, in due-time then decision order as
``ImpairedLink.deliver`` does, and judges it as ``LatestInput.offer`` does.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass

import msgspec
import numpy as np
from numpy.random import PCG64, SeedSequence

from common.config import LinkDirection, Scenario
from common.wire import DUPLICATE, FROM_FUTURE, OUT_OF_ORDER, SEQ_JUMP, STALE
from runtime.latest_input import input_limits
from scenarios.link.impairment import (
    _COPY_BASE,
    _GE_LOSS,
    _GE_MOVE,
    _JITTER,
    _LOSS,
    _REORDER,
    DIRECTION_IDS,
    DRAWS,
    _Phase,
    _phases,
    unit_jitter,
)

#: PCG64's multiplier (numpy's ``pcg64.h``): a step takes the 128-bit state s to s * multiplier + the
#: stream's increment, and a uniform is drawn from the state after its step.
_PCG64_MULTIPLIER = 0x2360ED051FC65DA44385DF649FCCF645
_LOW64 = (1 << 64) - 1
_MOD128 = (1 << 128) - 1

#: A decision's ``reason`` by the code :func:`link_schedule` gives it.
REASONS = ("", "loss", "gilbert_elliott", "outage", "reordered")
#: A delivered copy's judgement by its code: accepted (None), or the rejection's name.
JUDGEMENTS = (None, DUPLICATE, OUT_OF_ORDER, STALE, FROM_FUTURE, SEQ_JUMP)


@dataclass(frozen=True)
class LinkSchedule:
    """The decisions about one stream's copies, in decision order (their ``LinkDecision.seq``)."""

    message: np.ndarray  # the message (its seq and its send tick) of each copy
    duplicate: np.ndarray
    dropped: np.ndarray
    reason: np.ndarray  # index into REASONS
    due_ns: np.ndarray  # -1 for a dropped copy


@dataclass(frozen=True)
class StreamJudgement:
    """What a station made of one stream over the ticks of a run."""

    #: At each tick, after the copies delivered then: the message held (-1 before the first) and how
    #: long ago it was accepted.
    latest: np.ndarray
    silent_ns: np.ndarray
    #: Per copy (decision order): the tick it was handed over (-1: not during the run), its judgement
    #: (index into JUDGEMENTS; -1: not handed over) and, when accepted, its age then.
    boundary: np.ndarray
    judged: np.ndarray
    age_ns: np.ndarray


@functools.lru_cache(maxsize=256)
def _phase_table(key: bytes) -> tuple[np.ndarray, list[_Phase], dict[str, np.ndarray]]:
    """The schedule's phases of one direction's settings: their start times, themselves, their columns."""
    phases = _phases(msgspec.json.decode(key, type=LinkDirection))
    cuts = np.array([0 if i == 0 else p.start_ns for i, p in enumerate(phases)], dtype=np.int64)
    ge = [p.gilbert_elliott or (0.0, 0.0, 0.0, 0.0) for p in phases]
    columns = {
        "plain": np.array([p.plain for p in phases], dtype=np.bool_),
        "outage": np.array([p.outage for p in phases], dtype=np.bool_),
        "delay_ns": np.array([p.delay_ns for p in phases], dtype=np.int64),
        "jitter_ns": np.array([p.jitter_ns for p in phases], dtype=np.float64),
        "keep_order": np.array([p.keep_order for p in phases], dtype=np.bool_),
        "loss": np.array([p.loss for p in phases], dtype=np.float64),
        "ge_on": np.array([p.gilbert_elliott is not None for p in phases], dtype=np.bool_),
        "ge_p": np.array([g[0] for g in ge]), "ge_r": np.array([g[1] for g in ge]),
        "ge_loss_good": np.array([g[2] for g in ge]), "ge_loss_bad": np.array([g[3] for g in ge]),
        "duplicate": np.array([p.duplicate for p in phases], dtype=np.float64),
        "reorder": np.array([p.reorder for p in phases], dtype=np.float64),
        "reorder_gap": np.array([p.reorder_gap for p in phases], dtype=np.int64),
    }
    return cuts, phases, columns


def link_schedule(direction: str, settings: LinkDirection, seed: int, sent_ns: np.ndarray,
                  scratch: np.ndarray | None = None) -> LinkSchedule:
    """The fate of message n sent at ``sent_ns[n]``, n = 0 ... M-1, as ImpairedLink decides it.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``.
    settings : LinkDirection
        The direction's settings.
    seed : int
        The scenario seed.
    sent_ns : ndarray of int64
        The send times, not decreasing.
    scratch : ndarray, optional
        A float64 array of at least ``(M, DRAWS)``, of values in [0, 1) (zeros at first), to draw the
        uniforms into, which a batch reuses for all its streams: 10,000 messages' uniforms in new memory
        cost more in page faults than the drawing. Those the stream does not draw keep their values,
        which decide nothing (they meet a probability of 0).

    Returns
    -------
    LinkSchedule
        One entry per copy.
    """
    from scenarios.batch.compiled import link_copies, pcg64_uniforms

    cuts, phases, columns = _phase_table(msgspec.json.encode(settings))
    phase = np.maximum(np.searchsorted(cuts, sent_ns, side="right") - 1, 0)
    count = sent_ns.size
    # Send times do not decrease, so the phases met are those from the first message's to the last's.
    used = phases[phase[0] : phase[-1] + 1] if count else []
    random = any(not p.plain and not p.outage for p in used)
    uniforms = np.empty((0, DRAWS))
    if random:
        uniforms = np.zeros((count, DRAWS)) if scratch is None else scratch[:count]
        state, jumps = _pcg64(seed, direction)
        pcg64_uniforms(np.uint64(state >> 64), np.uint64(state & _LOW64), jumps, _read(used), uniforms)
    names = sorted({p.distribution for p in used if p.jitter_ns})
    offsets = np.zeros((count, 2))
    if random and names:
        jitter = uniforms[:, [base + _JITTER for base in _COPY_BASE]]
        unit = {name: unit_jitter(name)(jitter) for name in names}
        for i, p in enumerate(phases):
            if p.jitter_ns:
                offsets[phase == i] = unit[p.distribution][phase == i]
    message, duplicate, dropped, reason, due = link_copies(
        phase, sent_ns, *columns.values(), uniforms, offsets, np.array(_COPY_BASE, dtype=np.int64),
        _LOSS, _GE_MOVE, _GE_LOSS, _REORDER)
    return LinkSchedule(message, duplicate, dropped, reason, due)


def _read(used: list[_Phase]) -> np.ndarray:
    """The uniforms of a message (0 ... DRAWS - 1) that the phases met can read with a chance above 0.

    ``link_copies`` compares a uniform with a probability of 0 (no duplication, no loss, no reordering)
    to the same end whatever its value, and reads the Gilbert-Elliott ones only where the model is on.
    """
    read: set[int] = set()
    for p in used:
        if p.plain or p.outage:
            continue
        if p.duplicate:
            read.add(0)
        for base in _COPY_BASE if p.duplicate else _COPY_BASE[:1]:
            if p.loss:
                read.add(base + _LOSS)
            if p.gilbert_elliott is not None:
                read |= {base + _GE_MOVE, base + _GE_LOSS}
            if p.jitter_ns:
                read.add(base + _JITTER)
            if p.reorder:
                read.add(base + _REORDER)
    return np.array(sorted(read), dtype=np.int64)


def _pcg64(seed: int, direction: str) -> tuple[int, np.ndarray]:
    """A stream's PCG64 state, seeded as ImpairedLink seeds it, and its maps over 1 ... DRAWS steps.

    A step is affine mod 2**128, so j steps are one: s -> A_j s + C_j. Row j - 1 holds (A_j, C_j) in
    64-bit halves, high first.
    """
    state = PCG64(SeedSequence([seed % 2**64, DIRECTION_IDS[direction]])).state["state"]
    maps, a, c = [], 1, 0
    for _ in range(DRAWS):
        a, c = a * _PCG64_MULTIPLIER & _MOD128, (c * _PCG64_MULTIPLIER + state["inc"]) & _MOD128
        maps.append((a >> 64, a & _LOW64, c >> 64, c & _LOW64))
    return state["state"], np.array(maps, dtype=np.uint64)


def judge(schedule: LinkSchedule, judging: tuple[int, int, int], now_ns: np.ndarray) -> StreamJudgement:
    """Deliver a stream's copies at the tick boundaries ``now_ns`` and judge them as the station does.

    Parameters
    ----------
    schedule : LinkSchedule
        The stream's decisions; message n was sent at ``now_ns[n]``.
    judging : (int, int, int)
        What the station judges by (:func:`runtime.latest_input.input_limits`): the stale age and the
        silence (ns), and the largest sequence jump.
    now_ns : ndarray of int64
        The tick boundaries of the run.

    Returns
    -------
    StreamJudgement
        The station's view of the stream.
    """
    from scenarios.batch.compiled import judge_stream

    latest, silent, boundary, judged, age = judge_stream(
        schedule.message, schedule.dropped, schedule.due_ns, now_ns, now_ns, *judging)
    return StreamJudgement(latest, silent, boundary, judged, age)


def decided_streams(scenarios: Sequence[Scenario], directions: Sequence[str], now_ns: np.ndarray,
                    scratch: np.ndarray | None = None
                    ) -> tuple[list[dict[str, LinkSchedule]], list[dict[str, StreamJudgement]]]:
    """Each run's streams decided (:func:`link_schedule`) and judged (:func:`judge`), shared where equal.

    A stream's schedule depends only on its direction, settings and seed, and its judgement only on the
    schedule and the safety settings: runs of a sweep over masses and gains share them, and get the same
    arrays, which nothing writes to. (Read-only arrays would be a second type to every compiled function
    that reads them.)

    Parameters
    ----------
    scenarios : sequence of Scenario
        The runs, all with the tick boundaries ``now_ns``.
    directions : sequence of str
        The streams of each run.
    now_ns : ndarray of int64
        The tick boundaries: message n of each stream is sent at ``now_ns[n]``.
    scratch : ndarray, optional
        As for :func:`link_schedule`.

    Returns
    -------
    schedules : list of dict
        Per run, its streams' schedules by direction.
    judgements : list of dict
        Per run, its streams' judgements by direction.
    """
    decided: dict[tuple[str, bytes, int], LinkSchedule] = {}
    judged: dict[tuple[tuple[str, bytes, int], tuple[int, int, int]], StreamJudgement] = {}
    schedules, judgements = [], []
    for scenario in scenarios:
        per_schedule, per_judgement = {}, {}
        judging = input_limits(scenario)
        for direction in directions:
            settings = getattr(scenario.link, direction)
            key = (direction, msgspec.json.encode(settings), scenario.seed)
            if key not in decided:
                decided[key] = link_schedule(direction, settings, scenario.seed, now_ns, scratch)
            view = (key, judging)
            if view not in judged:
                judged[view] = judge(decided[key], judging, now_ns)
            per_schedule[direction], per_judgement[direction] = decided[key], judged[view]
        schedules.append(per_schedule)
        judgements.append(per_judgement)
    return schedules, judgements
