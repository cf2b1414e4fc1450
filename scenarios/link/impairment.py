"""The network-impairment model of one direction of the link, shared by every runtime.

A pure library: :class:`ImpairedLink` decides the fate of every message from the scenario seed, the
direction, its ``[link.<direction>]`` settings (:class:`common.config.LinkDirection`, which documents each
parameter) and the sequence of ``send`` calls, and from nothing else: not the clock, not when ``deliver`` is
called. The offline runtime and a link-emulator process therefore make the same decisions for the same
messages sent at the same times. Only the schedule and the outages look at the send times.

Random numbers come from PCG64 seeded with ``SeedSequence([seed mod 2**64, direction id])``. Message n (in
send order, from 0) owns the uniforms n * DRAWS ... (n + 1) * DRAWS - 1 of that stream whether it uses them
or not, so a given message gets the same numbers whatever happened to the earlier ones: a loss switched on
by the schedule drops the same messages as the same loss in force from the start. The numbers are drawn in
blocks, and skipped over with ``PCG64.advance`` while nothing random is in force.

For one message, in netem's order: an outage drops it; duplication may make a second copy; each copy then
meets loss and Gilbert-Elliott loss, reordering, and otherwise delay, jitter and ``keep_order``.
"""

from __future__ import annotations

import bisect
import heapq
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.random import PCG64, Generator, SeedSequence

from common.config import LinkDirection
from common.messages import LinkDecision, Message, Time

#: ``delivered`` of a dropped copy: -1 ns.
DROPPED = Time.from_ns(-1)

#: Stable ids of the directions in the seed: adding a direction must not change existing streams.
DIRECTION_IDS = {"master_to_slave": 0, "slave_to_master": 1}

#: Uniforms owned by each message: one for duplication, then per copy (original, duplicate) one each for
#: loss, the Gilbert-Elliott transition, the Gilbert-Elliott loss, jitter and reordering.
DRAWS = 11
_PER_COPY = 5
_COPY_BASE = (1, 1 + _PER_COPY)
_LOSS, _GE_MOVE, _GE_LOSS, _JITTER, _REORDER = range(_PER_COPY)

#: Messages per block of uniforms: large enough to amortise numpy's call overhead, small enough that
#: drawing a block stays a short pause in a 1 kHz loop.
BLOCK = 128


def unit_jitter(distribution: str) -> Callable[[np.ndarray], np.ndarray]:
    """Jitter in units of ``jitter_ms`` as a function of a uniform u in [0, 1), for one distribution.

    Each is increasing in u, so that a change of distribution maps a message to the same quantile.

    Parameters
    ----------
    distribution : str
        ``"uniform"``, ``"normal"`` or ``"pareto"`` (:class:`common.config.LinkDirection`).

    Returns
    -------
    callable
        The function, elementwise on an array of uniforms.
    """
    if distribution == "normal":
        # Imported when a link with normal jitter is made (before its loop, not in it), and only then:
        # scipy.special takes about 0.1 s to import, which a run without normal jitter need not pay.
        from scipy.special import ndtri

        # u = 0 would give -inf.
        return lambda u: ndtri(np.maximum(u, np.finfo(float).tiny))
    if distribution == "pareto":
        # netem's table: (4/3) (X - 3/2) with X = (1 - u)^(-1/3) Pareto of shape 3 and minimum 1.
        return lambda u: (4.0 / 3.0) * ((1.0 - u) ** (-1.0 / 3.0) - 1.5)
    return lambda u: 2.0 * u - 1.0


@dataclass(frozen=True, slots=True)
class _Phase:
    """The parameters in force over [start_ns, end_ns), in the units the per-message code uses."""

    start_ns: float
    end_ns: float
    outage: bool
    delay_ns: int
    jitter_ns: float
    distribution: str
    keep_order: bool
    loss: float
    #: (p, r, loss probability in good, loss probability in bad), or None when the model is off.
    gilbert_elliott: tuple[float, float, float, float] | None
    duplicate: float
    reorder: float
    reorder_gap: int
    #: Nothing random and no outage: every message gets the fixed delay (the fast path).
    plain: bool


def _phases(settings: LinkDirection) -> list[_Phase]:
    """Cut the run where the schedule changes something or an outage starts or ends."""
    in_force = settings.in_force()
    change_ns = [round(from_s * 1e9) for from_s, _ in in_force]
    windows = [(round(start_s * 1e9), round((start_s + duration_s) * 1e9))
               for start_s, duration_s in settings.outages]
    cuts = sorted({0, *change_ns, *(edge for window in windows for edge in window)})
    phases = []
    for index, cut in enumerate(cuts):
        params = in_force[bisect.bisect_right(change_ns, cut) - 1][1]
        ge = params.gilbert_elliott
        gilbert_elliott = (ge.p, ge.recovery, 1.0 - ge.k, 1.0 - ge.h) if ge is not None and ge.p > 0 else None
        outage = any(start <= cut < end for start, end in windows)
        phases.append(_Phase(
            # Times before 0 get the initial parameters, times after the last cut the final ones.
            start_ns=cut if index else -math.inf,
            end_ns=cuts[index + 1] if index + 1 < len(cuts) else math.inf,
            outage=outage,
            delay_ns=round(params.delay_ms * 1e6),
            jitter_ns=params.jitter_ms * 1e6,
            distribution=params.jitter_distribution,
            keep_order=params.keep_order,
            loss=params.loss,
            gilbert_elliott=gilbert_elliott,
            duplicate=params.duplicate,
            reorder=params.reorder,
            reorder_gap=params.reorder_gap,
            plain=not (outage or gilbert_elliott or params.jitter_ms or params.loss or params.duplicate
                       or params.reorder),
        ))
    return phases


class ImpairedLink:
    """One direction of the link with netem-like impairments; a :class:`scenarios.link.model.LinkModel`.

    Send times must not decrease from one ``send`` to the next; they count from the start of the run, in
    which the schedule and the outages are expressed.

    Parameters
    ----------
    direction : str
        ``"master_to_slave"`` or ``"slave_to_master"``: names the decisions and selects the random stream.
    settings : LinkDirection
        The direction's validated ``[link.<direction>]`` table.
    seed : int
        The scenario seed.
    """

    def __init__(self, direction: str, settings: LinkDirection, seed: int) -> None:
        if direction not in DIRECTION_IDS:
            raise ValueError(f"direction: {direction!r} is not one of {sorted(DIRECTION_IDS)}")
        self.direction = direction
        self._bit_generator = PCG64(SeedSequence([seed % 2**64, DIRECTION_IDS[direction]]))
        self._generator = Generator(self._bit_generator)
        self._phases = _phases(settings)
        self._cuts = [0 if index == 0 else phase.start_ns for index, phase in enumerate(self._phases)]
        distributions = {phase.distribution for phase in self._phases if phase.jitter_ns}
        self._units = {name: unit_jitter(name) for name in distributions}
        self._phase = self._phases[0]
        self._start_ns, self._end_ns = self._phase.start_ns, self._phase.end_ns
        self._sent = 0  # messages sent, the index of the next one
        self._decisions = 0  # decisions made, the seq of the next one
        self._position = 0  # uniforms consumed from the generator
        self._block_start = -BLOCK  # the message whose uniforms start the block; none drawn yet
        self._uniforms: list[float] = []
        self._offsets: dict[str, list[float]] = {}  # unit jitter per distribution, two per message
        self._bad = False  # Gilbert-Elliott state
        self._since_reorder = 0  # netem's counter: messages delayed normally since the last reordered
        self._last_due_ns = -(1 << 63)  # latest due time given to a normally delayed copy; none yet
        # In flight, as (due_ns, decision seq, message): those due no earlier than the last one appended
        # go to the FIFO, the few that overtake to the heap; deliver() merges the two.
        self._fifo: deque[tuple[int, int, Message]] = deque()
        self._heap: list[tuple[int, int, Message]] = []

    def send(self, message: Message, sent_ns: int) -> list[LinkDecision]:
        """Decide the fate of ``message``, sent at ``sent_ns``.

        Parameters
        ----------
        message : Message
            The message.
        sent_ns : int
            When it was sent, in ns from the start of the run; not earlier than the previous send.

        Returns
        -------
        list of LinkDecision
            One decision per copy (two when the message is duplicated), in copy order, for the recording.
        """
        if not self._start_ns <= sent_ns < self._end_ns:
            self._enter(sent_ns)
        phase = self._phase
        index = self._sent
        self._sent = index + 1
        if phase.plain:
            due_ns = sent_ns + phase.delay_ns
            return [self._accept(message, sent_ns, due_ns, phase.keep_order, duplicate=False)]
        if phase.outage:
            return [self._drop(message, sent_ns, "outage", duplicate=False)]
        row = index - self._block_start
        if row >= BLOCK:
            self._draw_block(index)
            row = 0
        decisions = [self._copy(message, sent_ns, phase, row, 0)]
        if self._uniforms[row * DRAWS] < phase.duplicate:
            decisions.append(self._copy(message, sent_ns, phase, row, 1))
        return decisions

    def deliver(self, now_ns: int) -> list[Message]:
        """Hand out what is due by ``now_ns``.

        Parameters
        ----------
        now_ns : int
            The current time.

        Returns
        -------
        list of Message
            The messages due at or before ``now_ns`` not handed out yet, by due time, then by send order.
        """
        fifo, heap = self._fifo, self._heap
        arrived = []
        if not heap:
            while fifo and fifo[0][0] <= now_ns:
                arrived.append(fifo.popleft()[2])
            return arrived
        while True:
            if fifo and fifo[0][0] <= now_ns and (not heap or fifo[0][:2] < heap[0][:2]):
                arrived.append(fifo.popleft()[2])
            elif heap and heap[0][0] <= now_ns:
                arrived.append(heapq.heappop(heap)[2])
            else:
                return arrived

    def next_due_ns(self) -> int | None:
        """When the earliest message in flight is due.

        Returns
        -------
        int or None
            Its due time (ns from the start of the run), or None when nothing is in flight.
        """
        fifo, heap = self._fifo, self._heap
        if not fifo:
            return heap[0][0] if heap else None
        return min(fifo[0][0], heap[0][0]) if heap else fifo[0][0]

    def _enter(self, sent_ns: int) -> None:
        """Switch to the phase that holds ``sent_ns``."""
        phase = self._phases[max(bisect.bisect_right(self._cuts, sent_ns) - 1, 0)]
        self._phase = phase
        self._start_ns, self._end_ns = phase.start_ns, phase.end_ns
        if phase.gilbert_elliott is None:
            self._bad = False

    def _draw_block(self, index: int) -> None:
        """Draw the uniforms of messages index ... index + BLOCK - 1, skipping those of earlier ones."""
        skip = index * DRAWS - self._position
        if skip:
            self._bit_generator.advance(skip)
        block = self._generator.random((BLOCK, DRAWS))
        self._position = (index + BLOCK) * DRAWS
        self._block_start = index
        self._uniforms = block.ravel().tolist()
        jitter = block[:, [base + _JITTER for base in _COPY_BASE]]
        self._offsets = {name: unit(jitter).ravel().tolist() for name, unit in self._units.items()}

    def _copy(self, message: Message, sent_ns: int, phase: _Phase, row: int, copy: int) -> LinkDecision:
        """Decide the fate of one copy, with the uniforms of its message's ``row`` in the block."""
        u = self._uniforms
        k = row * DRAWS + _COPY_BASE[copy]
        duplicate = copy == 1
        reason = ""
        ge = phase.gilbert_elliott
        if ge is not None:
            # The copy meets the state the chain is in; the chain then moves on.
            p, r, loss_good, loss_bad = ge
            if self._bad:
                lost = u[k + _GE_LOSS] < loss_bad
                self._bad = u[k + _GE_MOVE] >= r
            else:
                lost = u[k + _GE_LOSS] < loss_good
                self._bad = u[k + _GE_MOVE] < p
            if lost:
                reason = "gilbert_elliott"
        if u[k + _LOSS] < phase.loss:
            reason = "loss"
        if reason:
            return self._drop(message, sent_ns, reason, duplicate)
        if u[k + _REORDER] < phase.reorder and self._since_reorder >= phase.reorder_gap - 1:
            self._since_reorder = 0
            return self._schedule(message, sent_ns, sent_ns, "reordered", duplicate)
        due_ns = sent_ns + phase.delay_ns
        if phase.jitter_ns:
            jitter_ns = round(phase.jitter_ns * self._offsets[phase.distribution][2 * row + copy])
            due_ns = max(sent_ns, due_ns + jitter_ns)
        return self._accept(message, sent_ns, due_ns, phase.keep_order, duplicate)

    def _accept(self, message: Message, sent_ns: int, due_ns: int, keep_order: bool,
                duplicate: bool) -> LinkDecision:
        """Delay a copy normally: hold it behind earlier ones if the order is kept."""
        self._since_reorder += 1
        if due_ns > self._last_due_ns:
            self._last_due_ns = due_ns
        elif keep_order:
            due_ns = self._last_due_ns
        return self._schedule(message, sent_ns, due_ns, "", duplicate)

    def _schedule(self, message: Message, sent_ns: int, due_ns: int, reason: str,
                  duplicate: bool) -> LinkDecision:
        """Put a copy in flight until ``due_ns`` and record the decision."""
        seq = self._decisions
        self._decisions = seq + 1
        entry = (due_ns, seq, message)
        fifo = self._fifo
        if not fifo or due_ns >= fifo[-1][0]:
            fifo.append(entry)
        else:
            heapq.heappush(self._heap, entry)
        sent = Time.from_ns(sent_ns)
        return LinkDecision(
            seq=seq, mono=sent, wall=sent, direction=self.direction, message_seq=message.seq,
            sent=sent, delivered=Time.from_ns(due_ns), dropped=False, reason=reason, duplicate=duplicate,
        )

    def _drop(self, message: Message, sent_ns: int, reason: str, duplicate: bool) -> LinkDecision:
        """Record that a copy was dropped, and why."""
        seq = self._decisions
        self._decisions = seq + 1
        sent = Time.from_ns(sent_ns)
        return LinkDecision(
            seq=seq, mono=sent, wall=sent, direction=self.direction, message_seq=message.seq,
            sent=sent, delivered=DROPPED, dropped=True, reason=reason, duplicate=duplicate,
        )
