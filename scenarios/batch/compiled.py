"""The batch engine's compiled loops: the link's decisions, the stations' input judgement, and the tick.

Compiled with numba (``cache=True``: the machine code is kept beside this file and loaded in a fraction
of a second by later processes; ``nogil=True``: batches on several threads run on several cores). Each
loop is the arithmetic of the code it stands for, in the same order, so that its results are those of
the single-run engine to the last bit where they can be (a left-to-right sum is a left-to-right sum in
IEEE arithmetic whatever the language; numba contracts nothing into fused multiply-adds unless told
to):

- :func:`pcg64_uniforms` draws a stream's uniforms as numpy's PCG64 does, only those it reads, and
  :func:`link_copies` decides each message's copies from them as
  :class:`scenarios.link.impairment.ImpairedLink` does;
- :func:`judge_stream` delivers the copies as ``ImpairedLink.deliver`` does and judges them as
  :class:`runtime.latest_input.LatestInput` does;
- :func:`stream_record` and :func:`judgement_counts` count what a stream did, for the trace and the
  stations' Status;
- :func:`run_ticks` runs the tick protocols (:mod:`master_station.protocol`,
  :mod:`slave_station.protocol`) and both cores' exact flows for every run of a batch.

Only what these loops are given is batched; the engine (:mod:`scenarios.batch.engine`) hands the ticks
that need an event located (a mode that changes inside the tick, an input breakpoint) back to the
run's own scalar flow.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import numba
import numpy as np
from numba.core.runtime import rtsys

#: Safety states as the loops keep them (:mod:`common.safety`): the stations start running offline.
RUNNING, FADING, SAFE = 1, 2, 3
#: Link reasons, in :data:`scenarios.batch.schedule.REASONS` order.
REASON_NONE, REASON_LOSS, REASON_GE, REASON_OUTAGE, REASON_REORDERED = 0, 1, 2, 3, 4
#: Judgements of a delivered copy, in :data:`scenarios.batch.schedule.JUDGEMENTS` order.
ACCEPTED, DUPLICATE, OUT_OF_ORDER, STALE, FROM_FUTURE, SEQ_JUMP = 0, 1, 2, 3, 4, 5
#: The slave's safe hold (:data:`slave_station.core.SAFE_HOLD`).
SAFE_HOLD = 0
#: What :func:`run_ticks` returns when it ran every tick it was asked to, and when a run's law divided
#: by zero (the batch then fails, as it did when numba raised the ZeroDivisionError itself).
DONE, DIVIDED_BY_ZERO = -1, -2

# numba's default error model checks every division for a zero divisor, to raise ZeroDivisionError; in
# the tick loop those checks cost as much as the arithmetic (0.93 against 0.46 ms for 43 runs of 55
# ticks). Under numpy's a division by zero gives inf or NaN, as the same IEEE division does elsewhere:
# the only divisor the data decides is a law's recorded DIV, which _replay reports instead of raising.
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


def _import_arraymath() -> None:
    """Import ``numba.np.arraymath`` with scipy's linear algebra hidden from it.

    The environment of a cached loop imports that module, and its import asks whether BLAS is there by
    importing ``scipy.linalg``: a quarter of a second on these machines, for a process that needs no other
    part of it (an offline run, a sweep). Hidden, numba behaves as it does where scipy is absent, which it
    supports: its inner product falls back to a loop, and ``np.dot`` and ``@`` import scipy's BLAS when
    they are compiled. The loops here use neither. A process that has imported ``scipy.linalg`` already
    loses nothing to it, and nothing is hidden.

    The hiding is the whole process's: another thread importing scipy's linear algebra meanwhile would
    fail, so this module is imported before a command starts its threads (:func:`engine.run_many`).
    """
    hidden = "scipy.linalg" not in sys.modules
    if hidden:
        sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # an import of it fails
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        if hidden:
            del sys.modules["scipy.linalg"]


def _loop(function: Callable[..., Any]) -> numba.core.dispatcher.Dispatcher:
    """Compile ``function`` as a batch loop (:data:`_JIT`) that loads its cached code without the registries.

    Before every load from its cache numba loads its registries of implementations (a fifth of a second
    on these machines: every module of numba's that implements numpy, random numbers or typed
    containers). They are what compiling needs. Loading machine code needs numba's runtime, initialised
    here instead, and the symbols its code calls: numba's C helpers, registered with its target
    context, and those of the modules the cached code refers to, which unpickling its environment
    imports. That holds for loops like these, of plain arrays and scalars, without typed containers,
    ``parallel=True`` or extensions; a loop that called a symbol none of those register would end the
    process in LLVM instead of raising. A load that misses compiles, and numba's compiler loads the
    registries itself. Where this numba keeps its cache otherwise, the loop loads as numba does.
    """
    loop = numba.njit(**_JIT)(function)
    cache = getattr(loop, "_cache", None)
    load = getattr(cache, "_load_overload", None)
    guard = getattr(cache, "_guard_against_spurious_io_errors", None)
    if load is None or guard is None:
        return loop

    def load_overload(signature: object, target_context: object) -> object:
        rtsys.initialize(target_context)
        with guard():
            return load(signature, target_context)
        return None  # the guard swallowed an error of the cache's file system: compile instead

    cache.load_overload = load_overload
    return loop


_import_arraymath()


@_loop
def link_copies(phase, sent_ns, plain, outage, delay_ns, jitter_ns, keep_order, loss, ge_on, ge_p,
                ge_r, ge_loss_good, ge_loss_bad, duplicate, reorder, reorder_gap, uniforms, offsets,
                copy_base, draw_loss, draw_move, draw_ge_loss, draw_reorder):
    """The copies of messages 0 ... M-1 in decision order: message, duplicate, dropped, reason, due time.

    The per-message logic of ``ImpairedLink.send``: ``phase[n]`` indexes the per-phase parameters,
    ``uniforms[n]`` are message n's draws and ``offsets[n, copy]`` its copies' unit jitter.
    """
    m = sent_ns.size
    message = np.empty(2 * m, np.int64)
    is_copy = np.zeros(2 * m, np.bool_)
    dropped = np.zeros(2 * m, np.bool_)
    reason = np.zeros(2 * m, np.int8)
    due = np.full(2 * m, -1, np.int64)
    count = 0
    bad = False
    since_reorder = 0
    last_due = np.int64(-(1 << 63))
    for n in range(m):
        p = phase[n]
        sent = sent_ns[n]
        if not ge_on[p]:
            bad = False  # a phase without the model restarts the chain in the good state
        copies = 1
        if not plain[p] and not outage[p] and uniforms[n, 0] < duplicate[p]:
            copies = 2
        for c in range(copies):
            message[count] = n
            is_copy[count] = c == 1
            if plain[p] or outage[p]:
                lost = outage[p]
                why = REASON_OUTAGE if lost else REASON_NONE
                normal = not lost
                at = sent + delay_ns[p]
            else:
                k = copy_base[c]
                why = REASON_NONE
                if ge_on[p]:
                    if bad:
                        ge_lost = uniforms[n, k + draw_ge_loss] < ge_loss_bad[p]
                        bad = uniforms[n, k + draw_move] >= ge_r[p]
                    else:
                        ge_lost = uniforms[n, k + draw_ge_loss] < ge_loss_good[p]
                        bad = uniforms[n, k + draw_move] < ge_p[p]
                    if ge_lost:
                        why = REASON_GE
                if uniforms[n, k + draw_loss] < loss[p]:
                    why = REASON_LOSS
                lost = why != REASON_NONE
                normal = False
                at = sent
                if not lost:
                    if uniforms[n, k + draw_reorder] < reorder[p] and since_reorder >= reorder_gap[p] - 1:
                        since_reorder = 0
                        why = REASON_REORDERED
                    else:
                        normal = True
                        at = sent + delay_ns[p]
                        if jitter_ns[p] != 0.0:
                            at = max(sent, at + np.int64(np.rint(jitter_ns[p] * offsets[n, c])))
            if normal:
                since_reorder += 1
                if at > last_due:
                    last_due = at
                elif keep_order[p]:
                    at = last_due
            dropped[count] = lost
            reason[count] = why
            due[count] = -1 if lost else at
            count += 1
    return message[:count], is_copy[:count], dropped[:count], reason[:count], due[:count]


_LOW32, _BITS32 = np.uint64(0xFFFFFFFF), np.uint64(32)


@numba.njit(inline="always")
def _high_product(a, b):
    """The high 64 bits of the 128-bit product of two 64-bit integers, from their 32-bit halves."""
    a_low, a_high, b_low, b_high = a & _LOW32, a >> _BITS32, b & _LOW32, b >> _BITS32
    low_low, low_high, high_low = a_low * b_low, a_low * b_high, a_high * b_low
    carry = (low_low >> _BITS32) + (low_high & _LOW32) + (high_low & _LOW32)
    return a_high * b_high + (low_high >> _BITS32) + (high_low >> _BITS32) + (carry >> _BITS32)


@numba.njit(inline="always")
def _affine(high, low, map_row):
    """``A s + C`` mod 2**128 of the state s = (high, low), ``map_row`` = (A high, A low, C high, C low)."""
    a_high, a_low, c_high, c_low = map_row[0], map_row[1], map_row[2], map_row[3]
    product = low * a_low
    out_low = product + c_low
    out_high = _high_product(low, a_low) + low * a_high + high * a_low + c_high
    return out_high + (np.uint64(1) if out_low < product else np.uint64(0)), out_low


@numba.njit(inline="always")
def _uniform(high, low):
    """The double numpy's PCG64 draws from a state: its XSL-RR output's top 53 bits over 2**53."""
    word = high ^ low
    turn = high >> np.uint64(58)
    word = (word >> turn) | (word << ((np.uint64(64) - turn) & np.uint64(63)))
    return np.float64(word >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@_loop
def pcg64_uniforms(state_high, state_low, maps, read, out):
    """Uniforms ``read`` of messages 0 ... len(out) - 1 into ``out[n, j]``, as numpy's PCG64 draws them.

    Message n's draw j is uniform n * D + j of the stream (D = ``len(maps)``): the output of the state
    after n * D + j + 1 steps. ``maps[j - 1]`` is the map of j steps (see ``schedule._pcg64``), so each
    draw read costs one map, and the next message one more, where numpy's generator steps D times.
    """
    last = maps.shape[0] - 1
    high, low = state_high, state_low
    for n in range(out.shape[0]):
        for j in read:
            at_high, at_low = _affine(high, low, maps[j])
            out[n, j] = _uniform(at_high, at_low)
        high, low = _affine(high, low, maps[last])


@_loop
def judge_stream(message, dropped, due_ns, sent_ns, now_ns, stale_ns, silence_ns, max_seq_jump):
    """Deliver a stream's kept copies at the tick boundaries and judge them in delivery order.

    A copy is handed over at the first boundary at or after its due time (beyond the last: never), by
    due time, then decision order, as ``ImpairedLink.deliver`` hands them out, and judged as
    ``LatestInput.offer`` judges it. Returns, per tick, the message held (-1: none) and how long ago it
    was accepted, and per copy the tick it was handed over (-1: never), its judgement (-1: not handed
    over) and its age when it was accepted.
    """
    ticks = now_ns.size
    kept = np.flatnonzero(~dropped)
    due = due_ns[kept]
    in_order = True
    for i in range(1, due.size):
        if due[i] < due[i - 1]:
            in_order = False
            break
    # Most streams are delivered in decision order already; a stable sort puts the others in it.
    order = kept if in_order else kept[np.argsort(due, kind="mergesort")]
    boundary = np.full(message.size, -1, np.int64)
    k = 0
    for c in order:
        while k < ticks and now_ns[k] < due_ns[c]:
            k += 1
        if k == ticks:
            break
        boundary[c] = k
    latest = np.full(ticks, -1, np.int64)
    silent = np.full(ticks, -1, np.int64)
    judged = np.full(message.size, -1, np.int8)
    age_ns = np.zeros(message.size, np.int64)
    held, arrived = np.int64(-1), np.int64(0)
    at = 0
    for k in range(ticks):
        now = now_ns[k]
        while at < order.size and boundary[order[at]] == k:
            c = order[at]
            at += 1
            seq = message[c]
            live = held >= 0 and now - arrived < silence_ns
            age = now - sent_ns[seq]
            if live and seq == held:
                verdict = DUPLICATE
            elif live and seq < held:
                verdict = OUT_OF_ORDER
            elif age > stale_ns:
                verdict = STALE
            elif age < -stale_ns:
                verdict = FROM_FUTURE
            elif live and seq - held > max_seq_jump:
                verdict = SEQ_JUMP
            else:
                verdict = ACCEPTED
                held, arrived = seq, now
                age_ns[c] = age
            judged[c] = verdict
        if held >= 0:
            latest[k] = held
            silent[k] = now - arrived
    return latest, silent, boundary, judged, age_ns


@_loop
def stream_record(message, dropped, due_ns, now_ns, end_tick):
    """One stream's copies sent by tick ``end_tick``, as the trace counts them.

    Returns, in decision order, their send times and the latencies of those delivered by then, and how
    many of them were dropped and how many were still in flight.
    """
    end_ns = now_ns[end_tick]
    sent_ns = np.empty(message.size, np.int64)
    latency_ns = np.empty(message.size, np.int64)
    sent = delivered = lost = flying = 0
    for c in range(message.size):
        if message[c] > end_tick:
            continue
        at = now_ns[message[c]]
        sent_ns[sent] = at
        sent += 1
        if dropped[c]:
            lost += 1
        elif due_ns[c] <= end_ns:
            latency_ns[delivered] = due_ns[c] - at
            delivered += 1
        else:
            flying += 1
    return sent_ns[:sent], latency_ns[:delivered], lost, flying


@_loop
def judgement_counts(boundary, judged, end_tick, judgements):
    """How many copies of a stream the station was handed by tick ``end_tick`` with each judgement code."""
    counts = np.zeros(judgements, np.int64)
    for c in range(boundary.size):
        if 0 <= boundary[c] <= end_tick:
            counts[judged[c]] += 1
    return counts


@numba.njit(inline="always")
def _saturation(force, limit):
    """``common.plant.saturation_of`` (NaN: no limit)."""
    if limit != limit:
        return 0
    if force > limit:
        return 1
    if force < -limit:
        return 2
    return 0


@numba.njit(inline="always")
def _load(slots, at, rows, r, count):
    """Put ``rows[r, :count]`` into ``slots[at:]``, element by element."""
    for i in range(count):
        slots[at + i] = rows[r, i]


@numba.njit(inline="always")
def _replay(ops, values, outputs, sizes, r, q, slots, result):
    """Replay run r's recorded law method q (:mod:`scenarios.batch.program`) into ``result``.

    Its inputs are in ``slots`` (put there by the caller); returns whether it divided by zero.
    """
    count = sizes[r, q, 0]
    zero = False
    for i in range(sizes[r, q, 1]):
        code, a, b = ops[r, q, i, 0], ops[r, q, i, 1], ops[r, q, i, 2]
        if code == 0:
            slots[count + i] = values[r, q, i]
        elif code == 1:
            slots[count + i] = slots[a] + slots[b]
        elif code == 2:
            slots[count + i] = slots[a] - slots[b]
        elif code == 3:
            slots[count + i] = slots[a] * slots[b]
        elif code == 4:
            zero = zero or slots[b] == 0.0
            slots[count + i] = slots[a] / slots[b]
        else:
            slots[count + i] = -slots[a]
    for j in range(sizes[r, q, 2]):
        result[j] = slots[outputs[r, q, j]]
    return zero


@numba.njit(inline="always")
def _map_dot(maps, r, mode, state, features, out):
    """``ModalFlow.step`` by run r's map of ``mode``: each row times (*state, *features), left to right."""
    n = state.size
    for i in range(maps.shape[2]):
        acc = maps[r, mode, i, 0] * state[0]
        for j in range(1, n):
            acc = acc + maps[r, mode, i, j] * state[j]
        for j in range(features.size):
            acc = acc + maps[r, mode, i, n + j] * features[j]
        out[i] = acc


@numba.njit(inline="always")
def _slave_mode(r, mode, x, inputs, walls, wall_count, force_state, force_input, force_limit, modes):
    """``IdealDrive``'s mode function: the walls in contact and the actuator's saturation."""
    contacts = 0
    for i in range(wall_count[r]):
        position, stiffness, damping, side = walls[r, i, 0], walls[r, i, 1], walls[r, i, 2], walls[r, i, 3]
        penetration = side * (x[0] - position)
        if penetration > 0.0 and stiffness * penetration + damping * side * x[1] > 0.0:
            contacts |= 1 << i
    limit = force_limit[r, mode]
    saturation = 0
    if limit == limit:
        total = force_state[r, mode, 0] * x[0] + force_state[r, mode, 1] * x[1]
        for j in range(2, x.size):
            total += force_state[r, mode, j] * x[j]
        inner = 0.0 + force_input[r, mode, 0] * inputs[0]
        for j in range(1, 4):
            inner = inner + force_input[r, mode, j] * inputs[j]
        saturation = _saturation(total + inner, limit)
    return modes[r, mode, contacts, saturation]


@_loop
def run_ticks(k_from, k_to, resume, n_last,
              now_ns, dt, master_maps, operator, ref_group, ref_value, ref_features, ref_special,
              slave_maps, modes, state_dependent, force_state, force_input, force_limit, walls, wall_count,
              env_group, env_value, env_features, env_special, period, law_mode, prog_ops, prog_values,
              prog_outputs, prog_sizes, safety_ns, bound,
              master_group, master_ready, master_levels, slave_group, slave_ready, slave_levels, master_kinds,
              slave_kinds, fit, levels,
              fb_group, fb_latest, fb_silent, ms_group, ms_latest, ms_silent,
              xm, xs, registers, xm_next, xs_next, fader, fade_start, m_state, s_state, hold_m, active,
              end_tick, need_master, need_slave, applied, step_mode, sample,
              tr_master, tr_slave, tr_display, tr_phase, tr_valid, tr_m_state):
    """Run ticks ``k_from`` ... ``k_to - 1`` of every active run, as ``scenarios.offline.run_offline``.

    Returns :data:`DONE`, or the tick at which some runs need their scalar flow (``need_master``,
    ``need_slave``): the caller puts their end-of-tick states into ``xm_next`` and ``xs_next`` and calls
    again from that tick with ``resume`` true, which finishes it; or :data:`DIVIDED_BY_ZERO` at the end of
    the tick in which a run's law divided by zero.

    A tick whose mode changes inside it is located here by :func:`locate` when the run's master (or
    slave) has its maps over the binary fractions of the tick: ``master_ready[master_group[r]]``, with
    the maps at ``master_levels[master_group[r]]`` (``slave_...`` likewise); else it is flagged.

    Per run r: ``operator[r]`` = (direct, filtered, limit) of F_H; ``safety_ns[r]`` = (watchdog, fade);
    ``fader[r]`` = (last force, fade start force, fading flag); ``tr_master[k, r]`` = (x_M, v_M, F_H,
    applied, x_ref) and ``tr_slave[k, r]`` = (x_S, v_S, F_E, F_bar, live estimate) at boundary k;
    ``fb_latest[k, fb_group[r]]`` and ``fb_silent[...]`` = the feedback run r's master holds at tick k
    and how long ago it accepted it (``ms_...`` likewise for the slave's master state). The
    per-tick arrays are indexed tick first, so that a tick's work for all the runs stays in a few pages
    (run first, a tick touched a page per run and array: the loop went at a tenth of the speed).
    """
    runs = xm.shape[0]
    n = xs.shape[1]
    features_m = np.empty(6)
    features_s = np.empty(8)
    inputs = np.empty(4)
    end = np.empty(n)
    end_m = np.empty(xm.shape[1])
    # Run r's states at the tick's start, copied: a view of a row of xs or xm (xs[r]) costs two atomic
    # reference counts, which were a third of the loop's time (numba's NRT_incref and NRT_decref).
    x_s = np.empty(n)
    x_m = np.empty(xm.shape[1])
    slots = np.empty(prog_sizes[:, :, 0].max() + prog_ops.shape[2])
    out = np.empty(max(prog_outputs.shape[2], 1))
    zero = False
    for k in range(k_from, k_to):
        now = now_ns[k]
        if not (resume and k == k_from):
            flagged = False
            for r in range(runs):
                if not active[r]:
                    continue
                p, period_r = k % period[r], period[r]
                for i in range(n):
                    x_s[i] = xs[r, i]
                for i in range(x_m.size):
                    x_m[i] = xm[r, i]
                # -- the slave publishes its feedback and truth (SlaveProtocol.publish) ---------------
                q = 2 * period_r
                _load(slots, 0, registers, r, prog_sizes[r, q, 0])
                zero |= _replay(prog_ops, prog_values, prog_outputs, prog_sizes, r, q, slots, out)
                held = out[0]
                q = period_r + p
                _load(slots, 0, registers, r, prog_sizes[r, q, 0])
                zero |= _replay(prog_ops, prog_values, prog_outputs, prog_sizes, r, q, slots, out)
                shown = out[0]
                wall_force = 0.0
                for i in range(wall_count[r]):
                    position, stiffness, damping, side = (walls[r, i, 0], walls[r, i, 1], walls[r, i, 2],
                                                          walls[r, i, 3])
                    penetration = side * (x_s[0] - position)
                    if penetration > 0.0 and stiffness * penetration + damping * side * x_s[1] > 0.0:
                        wall_force += -stiffness * (x_s[0] - position) - damping * x_s[1]
                tr_slave[k, r, 0] = x_s[0]
                tr_slave[k, r, 1] = x_s[1]
                tr_slave[k, r, 2] = env_value[env_group[r], k] + wall_force
                tr_slave[k, r, 3] = held
                q = 2 * period_r + 1
                _load(slots, 0, xs, r, prog_sizes[r, q, 0])
                zero |= _replay(prog_ops, prog_values, prog_outputs, prog_sizes, r, q, slots, out)
                tr_slave[k, r, 4] = out[0]
                tr_display[k, r] = shown
                tr_phase[k, r] = law_mode[r, p]
                tr_valid[k, r] = s_state[r] == RUNNING
                # -- the master takes its newest feedback and decides its force (MasterProtocol) ------
                j, silent = fb_latest[k, fb_group[r]], fb_silent[k, fb_group[r]]
                watchdog, fade = safety_ns[r, 0], safety_ns[r, 1]
                if j >= 0 and tr_valid[j, r] and silent < watchdog:
                    m_state[r] = RUNNING
                    fader[r, 2] = 0.0
                    fader[r, 0] = tr_display[j, r]
                elif j >= 0:
                    m_state[r] = FADING
                    if fader[r, 2] == 0.0:
                        fader[r, 1], fader[r, 2], fade_start[r] = fader[r, 0], 1.0, now
                    if fade <= 0:
                        fader[r, 0] = 0.0
                    else:
                        fader[r, 0] = fader[r, 1] * max(0.0, 1.0 - (now - fade_start[r]) / fade)
                force = fader[r, 0] if j >= 0 else 0.0
                applied[r] = force
                tr_m_state[k, r] = m_state[r]
                direct, filtered, limit = operator[r, 0], operator[r, 1], operator[r, 2]
                g = ref_group[r]
                linear = direct * (ref_value[g, k] - x_m[0]) + filtered * x_m[2]
                bounded = -limit if -limit > linear else linear
                tr_master[k, r, 0] = x_m[0]
                tr_master[k, r, 1] = x_m[1]
                tr_master[k, r, 2] = limit if limit < bounded else bounded
                tr_master[k, r, 3] = force
                tr_master[k, r, 4] = ref_value[g, k]
                if not (abs(x_m[0]) < bound[r] and abs(x_s[0]) < bound[r]
                        and np.isfinite(x_m[1] + x_s[1] + held + force)) or k == n_last:
                    active[r] = False
                    end_tick[r] = k
                    continue
                # -- the slave takes its newest master state and decides (SlaveProtocol.advance) ------
                i, silent = ms_latest[k, ms_group[r]], ms_silent[k, ms_group[r]]
                if i >= 0 and silent < watchdog:
                    s_state[r] = RUNNING
                elif i >= 0 and s_state[r] != SAFE:
                    s_state[r] = SAFE
                    hold_m[r] = x_s[0]
                if s_state[r] == RUNNING:
                    mode = law_mode[r, p]
                    sample[r, 0] = tr_master[i, r, 0] if i >= 0 else 0.0
                    sample[r, 1] = tr_master[i, r, 1] if i >= 0 else 0.0
                else:
                    mode = SAFE_HOLD
                    sample[r, 0], sample[r, 1] = hold_m[r], 0.0
                step_mode[r] = mode
                # -- the master's tick (MasterCore.step, ModalFlow.advance's one-piece fast path) -----
                if ref_special[g, k]:
                    need_master[r] = True
                else:
                    for c in range(4):
                        features_m[c] = ref_features[g, k, c]
                    features_m[4], features_m[5] = force, 1.0
                    start = _saturation(direct * (features_m[0] - x_m[0]) + filtered * x_m[2], limit)
                    _map_dot(master_maps, r, start, x_m, features_m, end_m)
                    stop = _saturation(direct * (features_m[3] - end_m[0]) + filtered * end_m[2], limit)
                    if stop == start:
                        for i in range(end_m.size):
                            xm_next[r, i] = end_m[i]
                    elif master_ready[master_group[r]]:
                        xm_next[r, :] = locate(master_levels[master_group[r]], master_kinds, fit, levels, x_m,
                                               features_m, True, operator[r], 0, walls, wall_count,
                                               force_state, force_input, force_limit, modes, r)
                    else:
                        need_master[r] = True
                # -- the slave's tick (IdealDrive.advance) --------------------------------------------
                h = env_group[r]
                if env_special[h, k]:
                    need_slave[r] = True
                else:
                    x_now, v_now = sample[r, 0], sample[r, 1]
                    features_s[0] = x_now + v_now * 0.0
                    features_s[1] = x_now + v_now * dt[k]
                    features_s[2] = v_now
                    for c in range(4):
                        features_s[3 + c] = env_features[h, k, c]
                    features_s[7] = 1.0
                    if state_dependent[r, mode]:
                        inputs[0], inputs[1], inputs[2], inputs[3] = (features_s[0], v_now, features_s[3],
                                                                      1.0)
                        start = _slave_mode(r, mode, x_s, inputs, walls, wall_count, force_state,
                                            force_input, force_limit, modes)
                        _map_dot(slave_maps, r, start, x_s, features_s, end)
                        inputs[0], inputs[2] = features_s[1], features_s[6]
                        stop = _slave_mode(r, mode, end, inputs, walls, wall_count, force_state,
                                           force_input, force_limit, modes)
                        if stop == start:
                            for i in range(n):
                                xs_next[r, i] = end[i]
                        elif slave_ready[slave_group[r]]:
                            xs_next[r, :] = locate(slave_levels[slave_group[r]], slave_kinds, fit, levels,
                                                   x_s, features_s, False, operator[r], mode, walls,
                                                   wall_count, force_state, force_input, force_limit, modes,
                                                   r)
                        else:
                            need_slave[r] = True
                    else:
                        _map_dot(slave_maps, r, modes[r, mode, 0, 0], x_s, features_s, end)
                        for i in range(n):
                            xs_next[r, i] = end[i]
                flagged = flagged or need_master[r] or need_slave[r]
            if zero:
                return DIVIDED_BY_ZERO
            if flagged:
                return k
        # -- both cores advance; the law updates its registers (SlaveCore.step) ----------------------
        for r in range(runs):
            if not active[r]:
                continue
            need_master[r] = need_slave[r] = False
            for i in range(xm.shape[1]):
                xm[r, i] = xm_next[r, i]
            if step_mode[r] != SAFE_HOLD:
                # The update reads X before, X after and the registers, in this order.
                q = k % period[r]
                _load(slots, 0, xs, r, n)
                _load(slots, n, xs_next, r, n)
                _load(slots, 2 * n, registers, r, prog_sizes[r, q, 0] - 2 * n)
                zero |= _replay(prog_ops, prog_values, prog_outputs, prog_sizes, r, q, slots, out)
                for j in range(prog_sizes[r, q, 2]):
                    registers[r, j] = out[j]
            for i in range(n):
                xs[r, i] = xs_next[r, i]
        if zero:
            return DIVIDED_BY_ZERO
    return DONE


@_loop
def locate(maps, kinds, fit, levels, state, features, master, operator, law_mode, walls, wall_count,
           force_state, force_input, force_limit, modes, r):
    """``ModalFlow.advance`` over one whole-tick piece, its mode changes resolved to ``tick / 2**levels``.

    The tick is covered by the largest chunks that end in the mode they started in, each bounded by the
    last chunk found to end in another mode (:mod:`common.exact_flow`). ``maps[q, j]`` is
    mode q's map over ``tick / 2**j`` in coefficient form, ``kinds`` the channels' kinds (4 cubic, 2
    affine, 1 constant) and ``features`` their values as :meth:`ModalFlow.step` takes them. The mode
    function is the master's (``operator`` = direct, filtered, limit) when ``master``, else run r's
    slave drive's under law mode ``law_mode``. Its arithmetic is advance's in loop order, where numpy
    may sum in another (a matrix product): equal to rounding, not to the bit.
    """
    n = state.size
    p = kinds.size
    coeffs = np.zeros((4, p))
    at = 0
    for c in range(p):
        kind = kinds[c]
        if kind == 4:
            for i in range(4):
                acc = fit[i, 0] * features[at]
                for j in range(1, 4):
                    acc += fit[i, j] * features[at + j]
                coeffs[i, c] = acc
        elif kind == 2:
            coeffs[0, c] = features[at]
            coeffs[1, c] = features[at + 1] - features[at]
        else:
            coeffs[0, c] = features[at]
        at += kind
    length = 1 << levels
    x = state.copy()
    trial = np.empty(n)
    vector = np.empty(n + 4 * p)
    chunk = np.empty((4, p))
    inputs = np.empty(p)
    for c in range(p):
        inputs[c] = coeffs[0, c]
    mode = _mode_at(master, x, inputs, operator, law_mode, walls, wall_count, force_state, force_input,
                    force_limit, modes, r)
    done = 0
    # As advance's: the furthest a chunk may reach, short of the last chunk found to end in another mode.
    bound = length
    while done < length:
        reach = max(1, bound - done)
        size = 1
        while size * 2 <= reach:
            size *= 2
        while True:
            if size == length:
                chunk[:, :] = coeffs
            else:
                start, span = done / length, size / length
                for j in range(4):
                    for c in range(p):
                        acc = 0.0
                        for i in range(j, 4):
                            acc += _comb(i, j) * start ** (i - j) * span**j * coeffs[i, c]
                        chunk[j, c] = acc
            vector[:n] = x
            for i in range(4):
                for c in range(p):
                    vector[n + i * p + c] = chunk[i, c]
            level = levels
            bits = size
            while bits > 1:
                bits >>= 1
                level -= 1
            matrix = maps[mode, level]
            for i in range(n):
                acc = 0.0
                for j in range(vector.size):
                    acc += matrix[i, j] * vector[j]
                trial[i] = acc
            s = (done + size) / length
            for c in range(p):
                inputs[c] = coeffs[0, c] + s * (coeffs[1, c] + s * (coeffs[2, c] + s * coeffs[3, c]))
            end_mode = _mode_at(master, trial, inputs, operator, law_mode, walls, wall_count, force_state,
                                force_input, force_limit, modes, r)
            if end_mode == mode or size == 1:
                break
            bound = done + size - 1
            size >>= 1
        if end_mode != mode:
            bound = length
        x[:] = trial
        done += size
        mode = end_mode
    return x


@numba.njit(inline="always")
def _comb(i, j):
    """The binomial coefficient C(i, j) for i < 4."""
    out = 1.0
    for k in range(j):
        out = out * (i - k) / (k + 1)
    return out


@numba.njit(inline="always")
def _mode_at(master, x, inputs, operator, law_mode, walls, wall_count, force_state, force_input, force_limit,
             modes, r):
    """The master's or run r's slave drive's mode at a state and input values."""
    if master:
        return _saturation(operator[0] * (inputs[0] - x[0]) + operator[1] * x[2], operator[2])
    return _slave_mode(r, law_mode, x, inputs, walls, wall_count, force_state, force_input, force_limit,
                       modes)


def cached() -> bool | None:
    """Whether numba's cache holds the tick loop already, for this interpreter (None: it cannot tell).

    The loops are compiled at their first use in an installation, which takes about half a minute, and
    loaded from the cache afterwards; a command says so before it waits
    (:func:`scenarios.progress.note_compiling`).

    Returns
    -------
    bool or None
        Whether the cache's index of :func:`run_ticks` exists; None when this numba keeps it elsewhere.
    """
    # numba does not publish where a function's cache index is; its dispatcher and cache objects hold it.
    cache_file = getattr(getattr(run_ticks, "_cache", None), "_cache_file", None)
    index = getattr(cache_file, "_index_path", None)
    return None if not isinstance(index, str) else os.path.exists(index)
