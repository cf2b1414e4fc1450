"""The link-impairment model: statistics, determinism, configuration, and the offline runtime.

Statistical checks compare measured rates with the configured probability within three standard errors
(about a 0.3 % chance of a false alarm each, for a seed drawn at random; the seeds here are fixed, so the
outcome is reproducible), and latency distributions with the configured one by a Kolmogorov-Smirnov test.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import msgspec
import numpy as np
import pytest
from scipy import stats

from common.config import GilbertElliott, LinkChange, LinkDirection
from common.messages import LinkDecision, MasterState, Message, envelope
from common.scenario_file import ConfigError, load_scenario
from scenarios.link.impairment import ImpairedLink
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from tests.conftest import PAPER, paper

PERIOD_NS = 1_000_000  # messages 1 ms apart, as the stations send them at 1 kHz
MESSAGES = 20_000
KS_ALPHA = 1e-3


def settings(**table: Any) -> LinkDirection:
    """A ``[link.<direction>]`` table, validated as the scenario loader does."""
    return msgspec.convert(table, LinkDirection)


def message(seq: int) -> MasterState:
    return MasterState(**envelope(seq, 0, 0), position_m=0.0, velocity_m_per_s=0.0,
                       operator_force_N=0.0, feedback_force_N=0.0, reference_m=0.0)


def send_all(link: ImpairedLink, count: int = MESSAGES, period_ns: int = PERIOD_NS) -> list[LinkDecision]:
    decisions: list[LinkDecision] = []
    for seq in range(count):
        decisions.extend(link.send(message(seq), seq * period_ns))
    return decisions


def decide(table: LinkDirection, count: int = MESSAGES, seed: int = 0,
           direction: str = "master_to_slave") -> list[LinkDecision]:
    return send_all(ImpairedLink(direction, table, seed), count)


def within_three_standard_errors(successes: int, trials: int, probability: float) -> bool:
    standard_error = math.sqrt(probability * (1.0 - probability) / trials)
    return abs(successes / trials - probability) < 3.0 * standard_error


def latencies_ms(decisions: list[LinkDecision]) -> np.ndarray:
    return np.array([d.delivered_ns - d.sent_ns for d in decisions if not d.dropped], dtype=float) / 1e6


# --- loss -------------------------------------------------------------------------------------------


def test_random_loss_rate_is_within_three_standard_errors() -> None:
    decisions = decide(settings(loss=0.1))
    assert len(decisions) == MESSAGES
    dropped = [d for d in decisions if d.dropped]
    assert within_three_standard_errors(len(dropped), MESSAGES, 0.1)
    assert {d.reason for d in dropped} == {"loss"}
    assert all(d.delivered_ns == -1 for d in dropped)


def test_gilbert_elliott_mean_burst_length_is_one_over_r() -> None:
    p, r = 0.05, 0.25
    decisions = decide(settings(gilbert_elliott={"p": p, "r": r}))
    lost = [d.dropped for d in decisions]
    assert {d.reason for d in decisions if d.dropped} == {"gilbert_elliott"}
    # With h = 0 and k = 1 (the defaults) a burst of losses is exactly one stay in the bad state, whose
    # length is geometric with mean 1 / r and standard deviation sqrt(1 - r) / r.
    bursts = [len(list(run)) for is_lost, run in itertools.groupby(lost) if is_lost]
    standard_error = math.sqrt(1.0 - r) / r / math.sqrt(len(bursts))
    assert abs(np.mean(bursts) - 1.0 / r) < 3.0 * standard_error
    # The chain spends a fraction p / (p + r) of the messages in the bad state: checked loosely, since
    # successive messages are correlated.
    assert sum(lost) / MESSAGES == pytest.approx(p / (p + r), rel=0.15)


def test_gilbert_elliott_loses_one_minus_h_in_the_bad_state_and_one_minus_k_in_the_good() -> None:
    # p = 1, r = 0: the chain starts good, then stays bad from the second message on.
    bad = [d.dropped for d in decide(settings(gilbert_elliott={"p": 1.0, "r": 0.0, "h": 0.7}))]
    assert within_three_standard_errors(sum(bad[1:]), MESSAGES - 1, 1.0 - 0.7)
    # A vanishing p: the chain stays good.
    good = [d.dropped for d in decide(settings(gilbert_elliott={"p": 1e-12, "k": 0.6}))]
    assert within_three_standard_errors(sum(good), MESSAGES, 1.0 - 0.6)


def test_gilbert_elliott_switched_off_by_the_schedule_restarts_in_the_good_state() -> None:
    stuck_bad = {"p": 1.0, "r": 0.0}  # and h = 0: everything after the first message is lost
    schedule = [{"at_s": 1.0, "gilbert_elliott": {"p": 0.0}}, {"at_s": 2.0, "gilbert_elliott": stuck_bad}]
    decisions = decide(settings(gilbert_elliott=stuck_bad, schedule=schedule), count=3_000)
    lost = [d.dropped for d in decisions]
    assert lost[:1_000] == [False] + [True] * 999
    assert lost[1_000:2_000] == [False] * 1_000
    assert lost[2_000:] == [False] + [True] * 999


def test_gilbert_elliott_without_r_is_independent_loss_with_probability_p() -> None:
    decisions = decide(settings(gilbert_elliott={"p": 0.2}))
    lost = np.array([d.dropped for d in decisions])
    assert within_three_standard_errors(int(lost.sum()), MESSAGES, 0.2)
    # Independence: a loss is as likely after a loss as after a delivery.
    after_loss = lost[1:][lost[:-1]]
    assert within_three_standard_errors(int(after_loss.sum()), after_loss.size, 0.2)


# --- delay and jitter -------------------------------------------------------------------------------

DELAY_MS, JITTER_MS = 20.0, 2.0
JITTER_LAWS = {
    "uniform": stats.uniform(loc=DELAY_MS - JITTER_MS, scale=2 * JITTER_MS),
    "normal": stats.norm(loc=DELAY_MS, scale=JITTER_MS),
    # netem's pareto: delay + jitter (4/3) (X - 3/2), X Pareto with shape 3 and minimum 1.
    "pareto": stats.pareto(b=3.0, loc=DELAY_MS - 2 * JITTER_MS, scale=4.0 / 3.0 * JITTER_MS),
}


@pytest.mark.parametrize("distribution", sorted(JITTER_LAWS))
def test_delivered_latencies_follow_delay_plus_jitter(distribution: str) -> None:
    decisions = decide(settings(delay_ms=DELAY_MS, jitter_ms=JITTER_MS, jitter_distribution=distribution,
                                keep_order=False))
    latency = latencies_ms(decisions)
    assert latency.size == MESSAGES
    law = JITTER_LAWS[distribution]
    assert stats.kstest(latency, law.cdf).pvalue > KS_ALPHA
    # The test has the power to tell the laws apart: each is rejected against a normal law with the same
    # mean and standard deviation, or (for the normal) against the uniform one.
    other = stats.uniform(*JITTER_LAWS["uniform"].args, **JITTER_LAWS["uniform"].kwds) \
        if distribution == "normal" else stats.norm(loc=law.mean(), scale=law.std())
    assert stats.kstest(latency, other.cdf).pvalue < KS_ALPHA


def test_a_latency_that_would_be_negative_is_zero() -> None:
    delay_ms, jitter_ms = 1.0, 2.0
    decisions = decide(settings(delay_ms=delay_ms, jitter_ms=jitter_ms, jitter_distribution="normal",
                                keep_order=False))
    latency = latencies_ms(decisions)
    assert latency.min() == 0.0
    assert within_three_standard_errors(int((latency == 0.0).sum()), latency.size,
                                        stats.norm.cdf(-delay_ms / jitter_ms))


def test_deliver_hands_out_each_copy_once_when_it_is_due() -> None:
    link = ImpairedLink("master_to_slave", settings(delay_ms=5.0, jitter_ms=3.0, keep_order=False,
                                                    duplicate=0.1, reorder=0.1, loss=0.1), seed=3)
    sends, polls_per_send = 2_000, 10
    step_ns = PERIOD_NS // polls_per_send
    decisions: list[LinkDecision] = []
    handed: list[tuple[int, int]] = []
    # Poll on until well after the last copy is due (delay + jitter < 10 ms).
    for tick in range((sends + 10) * polls_per_send):
        now_ns = tick * step_ns
        if tick % polls_per_send == 0 and tick < sends * polls_per_send:
            decisions.extend(link.send(message(tick // polls_per_send), now_ns))
        handed.extend((m.seq, now_ns) for m in link.deliver(now_ns))
    assert link.deliver(1 << 62) == []
    # In order of due time (ties in send order), each at the first poll at or after its due time.
    expected = sorted((d.delivered_ns, d.seq, d.message_seq) for d in decisions if not d.dropped)
    assert [seq for seq, _ in handed] == [seq for _, _, seq in expected]
    assert all(due_ns <= at_ns < due_ns + step_ns
               for (_, at_ns), (due_ns, _, _) in zip(handed, expected, strict=True))


# --- keep_order, duplication, reordering ------------------------------------------------------------


def delivery_order(table: LinkDirection, count: int = 5_000) -> tuple[list[LinkDecision], list[int]]:
    link = ImpairedLink("master_to_slave", table, seed=1)
    decisions: list[LinkDecision] = []
    order: list[int] = []
    for seq in range(count):
        decisions.extend(link.send(message(seq), seq * PERIOD_NS))
        order.extend(m.seq for m in link.deliver(seq * PERIOD_NS))
    order.extend(m.seq for m in link.deliver(1 << 62))
    return decisions, order


def overtakers(order: list[int]) -> set[int]:
    """The messages handed out before one sent earlier than them."""
    found: set[int] = set()
    smallest_after = math.inf
    for seq in reversed(order):
        if smallest_after < seq:
            found.add(seq)
        smallest_after = min(smallest_after, seq)
    return found


def test_keep_order_preserves_the_send_order_despite_jitter() -> None:
    # Jitter of +-10 ms on messages 1 ms apart: almost every message would overtake some other.
    jittery = {"delay_ms": 20.0, "jitter_ms": 10.0}
    decisions, order = delivery_order(settings(**jittery))
    assert order == sorted(order) == [d.message_seq for d in decisions]
    due = [d.delivered_ns for d in decisions]
    assert due == sorted(due)
    # Held, never hurried: no message comes before its own draw of delay + jitter could bring it.
    assert min(latencies_ms(decisions)) >= 20.0 - 10.0
    # The same draws without keep_order do reorder, so the check above is not vacuous.
    _, free_order = delivery_order(settings(**jittery, keep_order=False))
    assert len(overtakers(free_order)) > len(free_order) // 4


def test_duplicates_are_independent_copies_at_the_configured_rate() -> None:
    decisions, order = delivery_order(settings(delay_ms=10.0, duplicate=0.2), count=MESSAGES)
    copies = [d for d in decisions if d.duplicate]
    assert within_three_standard_errors(len(copies), MESSAGES, 0.2)
    assert len(decisions) == MESSAGES + len(copies)
    originals = {d.message_seq for d in decisions if not d.duplicate}
    assert originals == set(range(MESSAGES)) and {d.message_seq for d in copies} <= originals
    # Each copy is delivered: the message comes out twice.
    counts = np.bincount(order, minlength=MESSAGES)
    assert {d.message_seq for d in copies} == set(np.flatnonzero(counts == 2).tolist())
    assert set(counts.tolist()) == {1, 2}


def test_a_duplicate_meets_loss_on_its_own() -> None:
    decisions = decide(settings(duplicate=0.5, loss=0.3))
    copies = [d for d in decisions if d.duplicate]
    assert within_three_standard_errors(sum(d.dropped for d in copies), len(copies), 0.3)
    # ... and being duplicated says nothing about the original's fate.
    duplicated = {d.message_seq for d in copies}
    originals = [d for d in decisions if not d.duplicate and d.message_seq in duplicated]
    assert within_three_standard_errors(sum(d.dropped for d in originals), len(originals), 0.3)


def copy_pairs(decisions: list[LinkDecision]) -> list[tuple[LinkDecision, LinkDecision]]:
    """(original, copy) per message, for a link that duplicates every message (duplicate = 1)."""
    assert len(decisions) % 2 == 0
    pairs = list(zip(decisions[::2], decisions[1::2], strict=True))
    assert all(not o.duplicate and c.duplicate and o.message_seq == c.message_seq for o, c in pairs)
    return pairs


def test_a_duplicate_and_its_original_are_lost_independently() -> None:
    # Every message is sent twice and each copy meets loss p on its own: both are lost with probability
    # p^2, exactly one with 2 p (1 - p). A copy that shared its original's draw would be lost with it
    # (both lost with probability p, exactly one never).
    p = 0.3
    pairs = copy_pairs(decide(settings(duplicate=1.0, loss=p)))
    assert len(pairs) == MESSAGES
    both = sum(o.dropped and c.dropped for o, c in pairs)
    one = sum(o.dropped != c.dropped for o, c in pairs)
    assert within_three_standard_errors(both, MESSAGES, p**2), both / MESSAGES
    assert within_three_standard_errors(one, MESSAGES, 2 * p * (1 - p)), one / MESSAGES


def test_gilbert_elliott_is_stepped_once_per_copy() -> None:
    # The chain is stepped once per copy, as netem's clone passes its loss model a second time: the
    # original meets the chain's state, the chain moves, the copy meets the new state, the chain moves
    # again before the next message. With h = 0 and k = 1 a copy is lost exactly when it meets the bad
    # state, so the copy of a lost original is lost with P(bad -> bad) = 1 - r, that of a delivered one
    # with P(good -> bad) = p; and the next message's original follows its predecessor's copy the same
    # way. (Both copies meeting one state would lose every copy of a lost original.) Each of these
    # outcomes is decided by a fresh transition draw, selected by what came before, so each count is
    # binomial (Doob's optional skipping) and three standard errors apply exactly.
    p, r = 0.1, 0.3
    pairs = copy_pairs(decide(settings(duplicate=1.0, gilbert_elliott={"p": p, "r": r})))
    assert {d.reason for pair in pairs for d in pair if d.dropped} == {"gilbert_elliott"}
    for name, follow in (("the copy after its original", [(o.dropped, c.dropped) for o, c in pairs]),
                         ("the next original after a copy",
                          [(c.dropped, o.dropped) for (_, c), (o, _) in itertools.pairwise(pairs)])):
        after_loss = [lost for before, lost in follow if before]
        after_delivery = [lost for before, lost in follow if not before]
        assert len(after_loss) > 1000 and len(after_delivery) > 1000, name
        assert within_three_standard_errors(sum(after_loss), len(after_loss), 1 - r), \
            (name, sum(after_loss) / len(after_loss))
        assert within_three_standard_errors(sum(after_delivery), len(after_delivery), p), \
            (name, sum(after_delivery) / len(after_delivery))


def test_a_duplicate_is_reordered_independently_of_its_original() -> None:
    # Gap 1: every copy is reordered with probability P on its own draw.
    probability = 0.3
    pairs = copy_pairs(decide(settings(delay_ms=10.0, duplicate=1.0, reorder=probability)))
    reordered = [(o.reason == "reordered", c.reason == "reordered") for o, c in pairs]
    both = sum(a and b for a, b in reordered)
    one = sum(a != b for a, b in reordered)
    assert within_three_standard_errors(both, MESSAGES, probability**2), both / MESSAGES
    assert within_three_standard_errors(one, MESSAGES, 2 * probability * (1 - probability)), one / MESSAGES


def test_a_duplicate_draws_its_own_jitter() -> None:
    # Uniform jitter, no FIFO: the two copies' latencies are independent draws of delay + U[-j, j), so
    # their sample correlation is about N(0, 1 / n); a shared draw would make it 1.
    pairs = copy_pairs(decide(settings(delay_ms=DELAY_MS, jitter_ms=JITTER_MS, keep_order=False,
                                       duplicate=1.0)))
    original = latencies_ms([o for o, _ in pairs])
    copy = latencies_ms([c for _, c in pairs])
    assert original.size == copy.size == MESSAGES
    correlation = np.corrcoef(original, copy)[0, 1]
    assert abs(correlation) < 3.0 / math.sqrt(MESSAGES), correlation
    # ... and each copy's latency follows the configured law, as the originals' do.
    assert stats.kstest(copy, JITTER_LAWS["uniform"].cdf).pvalue > KS_ALPHA


def test_reordered_messages_go_at_once_at_the_configured_rate() -> None:
    delay_ms = 10.0
    decisions, order = delivery_order(settings(delay_ms=delay_ms, reorder=0.1), count=MESSAGES)
    reordered = [d for d in decisions if d.reason == "reordered"]
    assert within_three_standard_errors(len(reordered), MESSAGES, 0.1)
    assert all(d.delivered_ns == d.sent_ns for d in reordered)
    assert all(d.delivered_ns - d.sent_ns == delay_ms * 1e6 for d in decisions if not d.reason)
    # A reordered message overtakes those still delayed: the normally delayed ones sent in the last
    # delay_ms before it.
    normal_due = {d.message_seq: d.delivered_ns for d in decisions if not d.reason}
    window = round(delay_ms * 1e6 / PERIOD_NS)

    def overtakes(d: LinkDecision) -> bool:
        earlier = range(d.message_seq - window, d.message_seq)
        return any(normal_due.get(seq, -1) > d.sent_ns for seq in earlier)

    expected = {d.message_seq for d in reordered if overtakes(d)}
    assert overtakers(order) == expected
    assert len(expected) > 0.9 * len(reordered)


def test_reorder_gap_spaces_the_reordered_messages_as_in_netem() -> None:
    probability, gap = 0.3, 5
    decisions = decide(settings(delay_ms=10.0, reorder=probability, reorder_gap=gap))
    picked = [d.message_seq for d in decisions if d.reason == "reordered"]
    # At least gap - 1 normally delayed messages between two reordered ones...
    assert min(b - a for a, b in itertools.pairwise(picked)) >= gap
    # ... then each is reordered with the given probability: cycles of gap - 1 + G messages, G geometric.
    cycle_mean = gap - 1 + 1 / probability
    cycle_variance = (1 - probability) / probability**2
    expected = MESSAGES / cycle_mean
    standard_error = math.sqrt(MESSAGES * cycle_variance / cycle_mean**3)
    assert abs(len(picked) - expected) < 3 * standard_error


# --- outages and the schedule -----------------------------------------------------------------------


def test_outages_drop_everything_inside_and_nothing_outside() -> None:
    windows = [(0.1, 0.2), (0.3, 0.1), (0.5, 0.25), (1.0, 0.001), (2.0, 1.5)]  # the first two touch
    period_ns = PERIOD_NS // 4  # sends fall exactly on the window edges, and between them
    link = ImpairedLink("slave_to_master", settings(delay_ms=3.0, outages=[list(w) for w in windows]), seed=0)
    decisions = send_all(link, count=16_000, period_ns=period_ns)
    for d in decisions:
        inside = any(start_s * 1e9 <= d.sent_ns < (start_s + duration_s) * 1e9
                     for start_s, duration_s in windows)
        assert d.dropped == inside, d
        assert d.reason == ("outage" if inside else "")


def test_schedule_changes_take_effect_at_at_s() -> None:
    table = settings(delay_ms=10.0, keep_order=False, schedule=[
        {"at_s": 1.0, "delay_ms": 50.0},
        {"at_s": 2.0, "loss": 1.0},
        {"at_s": 3.0, "loss": 0.0, "jitter_ms": 5.0},
    ])
    decisions = decide(table, count=4_000)
    for d in decisions:
        t_s = d.sent_ns / 1e9
        if t_s < 1.0:
            assert d.delivered_ns - d.sent_ns == 10_000_000
        elif t_s < 2.0:
            assert d.delivered_ns - d.sent_ns == 50_000_000
        elif t_s < 3.0:
            assert d.dropped and d.reason == "loss"
        else:
            assert not d.dropped and abs(d.delivered_ns - d.sent_ns - 50e6) <= 5e6


def test_with_keep_order_a_shorter_delay_waits_for_the_messages_already_in_flight() -> None:
    decisions, order = delivery_order(settings(delay_ms=50.0, schedule=[{"at_s": 1.0, "delay_ms": 10.0}]))
    assert order == sorted(order)
    last_slow = max(d.delivered_ns for d in decisions if d.sent_ns < 1e9)
    for d in decisions:
        if d.sent_ns >= 1e9:
            assert d.delivered_ns == max(d.sent_ns + 10_000_000, last_slow)


def test_each_message_owns_its_random_numbers_whatever_came_before() -> None:
    # A loss switched on at 5 s drops the same messages as the same loss in force from the start.
    late = decide(settings(schedule=[{"at_s": 5.0, "loss": 0.3}]), count=10_000)
    always = decide(settings(loss=0.3), count=10_000)
    assert late[5_000:] == always[5_000:]
    assert not any(d.dropped for d in late[:5_000])


# --- determinism ------------------------------------------------------------------------------------

FULL = {
    "delay_ms": 20.0, "jitter_ms": 5.0, "jitter_distribution": "pareto", "loss": 0.05,
    "gilbert_elliott": {"p": 0.02, "r": 0.3, "h": 0.2, "k": 0.99}, "duplicate": 0.05, "reorder": 0.05,
    "reorder_gap": 3, "outages": [[2.0, 0.5]],
    "schedule": [{"at_s": 3.0, "keep_order": False, "delay_ms": 5.0}],
}


def test_the_same_seed_gives_the_same_decisions_and_another_seed_others() -> None:
    table = settings(**FULL)
    first = decide(table, count=5_000, seed=7)
    assert first == decide(table, count=5_000, seed=7)
    assert {d.reason for d in first} == {"", "loss", "gilbert_elliott", "outage", "reordered"}
    assert any(d.duplicate for d in first)
    other = decide(table, count=5_000, seed=8)
    assert [d.delivered_ns for d in other] != [d.delivered_ns for d in first]
    # The two directions of one scenario draw from different streams.
    reverse = decide(table, count=5_000, seed=7, direction="slave_to_master")
    assert [d.delivered_ns for d in reverse] != [d.delivered_ns for d in first]


def test_decisions_do_not_depend_on_when_deliver_is_called() -> None:
    table = settings(**FULL)
    polled, _ = delivery_order(table)
    assert polled == send_all(ImpairedLink("master_to_slave", table, seed=1), 5_000)


class DecisionSink:
    def __init__(self) -> None:
        self.decisions: list[LinkDecision] = []

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        if isinstance(message, LinkDecision):
            self.decisions.append(message)

    def close(self) -> None:
        pass


def offline_decisions(*overrides: str) -> list[LinkDecision]:
    sink = DecisionSink()
    run_offline(paper("duration_s=1", "link.master_to_slave.delay_ms=5", "link.master_to_slave.jitter_ms=2",
                      "link.master_to_slave.loss=0.1", "link.slave_to_master.duplicate=0.1", *overrides),
                sinks=[sink])
    return sink.decisions


def test_offline_runs_are_deterministic_in_the_seed() -> None:
    first = offline_decisions("seed=11")
    assert first == offline_decisions("seed=11")
    assert first != offline_decisions("seed=12")


# --- the offline runtime end to end -----------------------------------------------------------------


def test_offline_run_with_ten_percent_loss_both_ways_is_consistent_and_stable() -> None:
    delay_ms = 5.0
    scenario = paper(*(f"link.{d}.{key}={value}" for d in ("master_to_slave", "slave_to_master")
                       for key, value in (("loss", 0.1), ("delay_ms", delay_ms))))
    run = run_offline(scenario)
    summary = summarize(run.trace, scenario, "offline")
    assert summary["stable"] and summary["completed"] and not run.interrupted
    for direction, link in summary["link"].items():
        assert link["sent"] == scenario.ticks + 1, direction  # one message per tick boundary
        assert link["sent"] == link["delivered"] + link["dropped"] + link["in_flight_at_end"]
        assert within_three_standard_errors(link["dropped"], link["sent"], 0.1)
        # Only what was sent in the last delay_ms is still in flight at the end.
        assert 0 < link["in_flight_at_end"] <= delay_ms * scenario.timing.rate_hz / 1000
        assert link["latency_ms"]["max"] == delay_ms


# --- configuration ----------------------------------------------------------------------------------

M2S = "link.master_to_slave"
BAD_LINKS = [
    ([f"{M2S}.loss=1.5"], f"{M2S}.loss", "must be a probability in [0, 1], not 1.5"),
    ([f"{M2S}.jitter_ms=-1"], f"{M2S}.jitter_ms", "must be a number in [0, 1e+12] ms, not -1"),
    ([f"{M2S}.jitter_distribution=cauchy"], f"{M2S}.jitter_distribution",
     "unknown jitter_distribution 'cauchy' (must be one of 'normal', 'pareto', 'uniform')"),
    ([f"{M2S}.duplicate=2"], f"{M2S}.duplicate", "must be a probability in [0, 1], not 2"),
    ([f"{M2S}.delay_ms=5", f"{M2S}.reorder_gap=0"], f"{M2S}.reorder_gap",
     "must be a whole number >= 1, not 0"),
    ([f"{M2S}.reorder=0.1"], f"{M2S}.reorder", "needs delay_ms > 0"),
    ([f"{M2S}.delay_ms=5", f"{M2S}.reorder=0.1", f"{M2S}.schedule=[{{at_s=1.0, delay_ms=0.0}}]"],
     f"{M2S}.schedule[0].reorder", "needs delay_ms > 0"),
    ([f"{M2S}.gilbert_elliott.p=1.2"], f"{M2S}.gilbert_elliott.p",
     "must be a probability in [0, 1], not 1.2"),
    ([f"{M2S}.gilbert_elliott.r=0.5"], f"{M2S}.gilbert_elliott.p", "missing (required)"),
    ([f"{M2S}.gilbert_elliott.q=0.5"], f"{M2S}.gilbert_elliott.q", "unknown key"),
    ([f"{M2S}.outages=[[1.0, 0.5], [1.2, 0.5]]"], f"{M2S}.outages", "must not overlap"),
    ([f"{M2S}.outages=[[2.0, 0.5], [1.0, 0.5]]"], f"{M2S}.outages", "increasing start_s order"),
    ([f"{M2S}.outages=[[1.0, 0.0]]"], f"{M2S}.outages[0][1]", "must be a number in (0, 1e+09] s, not 0.0"),
    ([f"{M2S}.outages=[[-1.0, 0.5]]"], f"{M2S}.outages[0][0]", "must be a number in [0, 1e+09] s, not -1.0"),
    ([f"{M2S}.outages=[[1.0]]"], f"{M2S}.outages[0]", "must be a list of 2 values, not [1.0]"),
    ([f"{M2S}.outages=[[12.0, 1.0]]"], f"{M2S}.outages[0]", "not before the end of the run"),
    ([f"{M2S}.schedule=[{{at_s=2.0, loss=0.1}}, {{at_s=1.0, loss=0.2}}]"], f"{M2S}.schedule",
     "strictly increasing at_s"),
    ([f"{M2S}.schedule=[{{at_s=1.0, loss=1.1}}]"], f"{M2S}.schedule[0].loss",
     "must be a probability in [0, 1], not 1.1"),
    ([f"{M2S}.schedule=[{{at_s=1.0, outages=[]}}]"], f"{M2S}.schedule[0].outages", "unknown key"),
    ([f"{M2S}.schedule=[{{loss=0.1}}]"], f"{M2S}.schedule[0].at_s", "missing (required)"),
    ([f"{M2S}.schedule=[{{at_s=10.0, loss=0.1}}]"], f"{M2S}.schedule[0].at_s", "never apply"),
    (["link.slave_to_master.keep_order=maybe"], "link.slave_to_master.keep_order",
     "must be true or false, not 'maybe'"),
]


@pytest.mark.parametrize(("overrides", "key", "reason"), BAD_LINKS, ids=[c[1] for c in BAD_LINKS])
def test_bad_link_settings_name_the_key(overrides: list[str], key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as caught:
        load_scenario(PAPER, overrides)
    assert caught.value.key == key, caught.value
    assert reason in caught.value.reason, caught.value


def test_good_link_settings_load() -> None:
    scenario = load_scenario(PAPER, [
        f"{M2S}.delay_ms=20", f"{M2S}.jitter_ms=5", f"{M2S}.jitter_distribution=pareto",
        f"{M2S}.keep_order=false", f"{M2S}.gilbert_elliott={{p=0.01, r=0.3}}", f"{M2S}.reorder=0.1",
        f"{M2S}.reorder_gap=4", f"{M2S}.outages=[[1.0, 0.5], [1.5, 0.5]]",
        f"{M2S}.schedule=[{{at_s=0.0, loss=0.1}}, {{at_s=2.5, gilbert_elliott={{p=0.0}}, delay_ms=0.5}}]",
    ])
    link = scenario.link.master_to_slave
    assert link.gilbert_elliott is not None and link.gilbert_elliott.recovery == 0.3
    phases = link.in_force()
    assert [from_s for from_s, _ in phases] == [0.0, 0.0, 2.5]
    assert phases[-1][1].loss == 0.1 and phases[-1][1].delay_ms == 0.5 and phases[-1][1].reorder == 0.1
    assert msgspec.convert({"p": 0.2}, GilbertElliott).recovery == pytest.approx(0.8)


def test_a_schedule_entry_can_change_every_parameter_of_the_table_but_the_timeline() -> None:
    changeable = set(LinkChange.__struct_fields__) - {"at_s"}
    assert changeable == set(LinkDirection.__struct_fields__) - {"outages", "schedule"}
