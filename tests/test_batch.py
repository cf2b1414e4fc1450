"""The batch engine against the single-run engine: the same link decisions, the same runs, the same summaries.

The reference is always :func:`scenarios.offline.run_offline` (and :class:`ImpairedLink` for the link),
run here on the same scenarios: no figure below was copied from the batch engine's own output.
"""

from __future__ import annotations

import math
import threading
import weakref
from typing import Any

import msgspec
import numpy as np
import pytest

from common.config import LinkDirection
from common.messages import Message, envelope
from common.signals import Sine
from scenarios.batch import engine, plan
from scenarios.batch.engine import run_many, simulate, summary_of, unsupported
from scenarios.batch.plan import BatchCancelled
from scenarios.batch.schedule import REASONS, link_schedule
from scenarios.link.impairment import ImpairedLink
from scenarios.offline import run_offline
from scenarios.report.summary import summarize
from tests.conftest import paper

RELATIVE = 1e-9


def close(a: Any, b: Any, path: str = "") -> list[str]:
    """Where two summaries differ by more than RELATIVE (NaN equals NaN)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), path
        return [d for key in a for d in close(a[key], b[key], f"{path}.{key}")]
    if isinstance(a, float) and isinstance(b, float):
        same = (math.isnan(a) and math.isnan(b)) or a == b or abs(a - b) <= RELATIVE * max(abs(a), abs(b))
        return [] if same else [f"{path}: {a!r} != {b!r}"]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def alone(scenario: msgspec.Struct) -> dict[str, Any]:
    return summarize(run_offline(scenario).trace, scenario, "offline")


LINKS = {
    "loss": {"delay_ms": 3.0, "loss": 0.2},
    "gilbert_elliott": {"delay_ms": 2.0, "gilbert_elliott": {"p": 0.05, "r": 0.2, "h": 0.1, "k": 0.95}},
    "jitter_fifo": {"delay_ms": 5.0, "jitter_ms": 4.0},
    "jitter_reordering": {"delay_ms": 5.0, "jitter_ms": 4.0, "keep_order": False,
                          "jitter_distribution": "pareto"},
    "normal_jitter": {"delay_ms": 5.0, "jitter_ms": 2.0, "jitter_distribution": "normal"},
    "duplicate": {"delay_ms": 1.0, "jitter_ms": 3.0, "duplicate": 0.3, "keep_order": False},
    "reorder": {"delay_ms": 4.0, "reorder": 0.25, "reorder_gap": 3, "duplicate": 0.1},
    "outage": {"delay_ms": 2.0, "outages": [[0.3, 0.12], [0.6, 0.02]]},
    "schedule": {"delay_ms": 1.0, "schedule": [{"at_s": 0.2, "loss": 0.5}, {"at_s": 0.4, "jitter_ms": 30.0},
                                               {"at_s": 0.7, "delay_ms": 250.0}]},
}


@pytest.mark.parametrize("name", sorted(LINKS))
@pytest.mark.parametrize("direction", ["master_to_slave", "slave_to_master"])
def test_link_decisions_are_impaired_links(name: str, direction: str) -> None:
    settings = msgspec.convert(LINKS[name], LinkDirection)
    sent = np.rint(np.arange(1500) * 1e9 / 1000.0).astype(np.int64)
    link = ImpairedLink(direction, settings, 7)
    expected = [link.send(Message(**envelope(n, int(t), int(t))), int(t)) for n, t in enumerate(sent)]
    flat = [d for decisions in expected for d in decisions]
    got = link_schedule(direction, settings, 7, sent)
    assert got.message.size == len(flat)
    assert [(int(m), bool(c), bool(x), REASONS[r], int(t)) for m, c, x, r, t in
            zip(got.message, got.duplicate, got.dropped, got.reason, got.due_ns, strict=True)] == [
        (d.message_seq, d.duplicate, d.dropped, d.reason, d.delivered_ns) for d in flat]


def mixed_runs() -> list[msgspec.Struct]:
    """Masses, gains, both feedback variants, every impairment, walls, saturation, references with breaks."""
    short = "duration_s=1.2"
    wall = "environment={kind = 'wall', position_m = 0.2, stiffness_N_per_m = 3000.0, damping_Ns_per_m = 5.0}"
    runs = [paper(short), paper(short, "plant.slave_mass_kg=0.1", "controller.K2=3"),
            paper(short, "plant.slave_mass_kg=10", "controller.feedback=continuous"),
            paper(short, "controller.feedback=continuous", "plant.slave_mass_kg=0.3", "controller.K2=2"),
            paper(short, wall, "plant.slave_mass_kg=0.1", "plant.master_mass_kg=0.1"),
            paper(short, wall, "plant.slave_force_limit_N=3", "link.master_to_slave.delay_ms=4"),
            paper(short, "plant.slave_force_limit_N=0.8", "controller.K1=400"),
            paper(short, "operator.reference={kind = 'ramp', final_m = 0.2, start_s = 0.0123, "
                         "duration_s = 0.4567}"),
            paper(short, "operator.reference={kind = 'waypoints', points = [[0.0, 0.0], [0.3304, 0.1], "
                         "[0.8, -0.05]]}", "environment={kind = 'step', force_N = 2.0, at_s = 0.5004}")]
    for i, (_, table) in enumerate(sorted(LINKS.items())):
        inline = "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in table.items()) + "}"
        direction = ("master_to_slave", "slave_to_master")[i % 2]
        runs.append(paper(short, f"link.{direction}={inline}", f"seed={i}",
                          f"plant.slave_mass_kg={(0.2, 1.0, 4.0)[i % 3]}"))
    runs.append(paper(short, "link.master_to_slave={delay_ms = 2.0, outages = [[0.2, 0.3]]}",
                      "link.slave_to_master={delay_ms = 1.0, outages = [[0.5, 0.2]]}", "safety.fade_ms=40"))
    return runs


def _toml(value: Any) -> str:
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, bool):
        return str(value).lower()
    return repr(value)


def test_batch_equals_single_over_a_mixed_sweep() -> None:
    runs = mixed_runs()
    batched = run_many(runs)
    for scenario, got in zip(runs, batched, strict=True):
        assert close(alone(scenario), got) == [], scenario
    # The mix exercised what it is meant to: safe holds, fades, rejected inputs, events and breakpoints.
    assert any(s["safety"]["slave"]["safe_entries"] for s in batched)
    assert any(s["safety"]["master"]["safe_entries"] for s in batched)
    assert any(s["safety"]["slave"]["rejected"]["duplicate"] for s in batched)
    assert any(s["safety"][station]["rejected"]["out_of_order"]
               for s in batched for station in ("master", "slave"))


def test_runs_of_one_link_and_seed_share_its_decisions_and_are_judged_by_their_own_settings() -> None:
    link = "link.master_to_slave={delay_ms = 4.0, jitter_ms = 3.0}"
    runs = [paper("duration_s=1.2", link, "seed=3", f"safety.stale_ms={stale_ms}", f"plant.slave_mass_kg={m}")
            for stale_ms in (5.0, 40.0) for m in (0.5, 2.0)]
    batched = simulate(runs)
    summaries = [summary_of(run) for run in batched]
    for scenario, got in zip(runs, summaries, strict=True):
        assert close(alone(scenario), got) == [], scenario
    # Copies 4 +- 3 ms old: a 5 ms bound refuses some, a 40 ms one none.
    stale = [s["safety"]["slave"]["rejected"]["stale"] for s in summaries]
    assert stale[0] > 0 and stale[1] > 0 and stale[2] == stale[3] == 0
    assert len({id(run.schedules["master_to_slave"]) for run in batched}) == 1


def test_diverging_runs_diverge_at_the_same_tick_and_leave_the_others_alone() -> None:
    diverging = [paper("duration_s=2", "plant.slave_mass_kg=0.1", "plant.master_mass_kg=0.1",
                       "controller.feedback=continuous", f"controller.K2={k2}") for k2 in (8.0, 12.0)]
    steady = [paper("duration_s=2", f"plant.slave_mass_kg={m}", "controller.feedback=continuous")
              for m in (0.5, 2.0)]
    together = simulate([diverging[0], steady[0], diverging[1], steady[1]])
    for run, scenario in zip(together, [diverging[0], steady[0], diverging[1], steady[1]], strict=True):
        expected = alone(scenario)
        assert close(expected, summary_of(run)) == []
    assert not summary_of(together[0])["stable"] and not summary_of(together[2])["stable"]
    assert together[0].end_tick < diverging[0].ticks and together[1].end_tick == steady[0].ticks
    # Alone in their batch, the steady runs give the same figures.
    assert close(summary_of(simulate(steady)[1]), summary_of(together[3])) == []


def test_the_bundled_scenarios_batch_bit_for_bit(bundled: list[msgspec.Struct]) -> None:
    for scenario, got in zip(bundled, run_many(bundled, threads=2), strict=True):
        assert msgspec.json.encode(got) == msgspec.json.encode(alone(scenario)), scenario.name


@pytest.fixture
def bundled() -> list[msgspec.Struct]:
    from common.scenario_file import load_scenario
    from tests.conftest import SCENARIOS

    return [load_scenario(path, ["duration_s=3.6"]) for path in sorted(SCENARIOS.glob("*.toml"))]


def test_a_cancelled_batch_stops_while_it_samples_its_signals(monkeypatch: pytest.MonkeyPatch) -> None:
    # Ctrl-C during a long run's preparation: the signals' tables (a block of ticks at a time) are where
    # its time goes before the compiled loop, which looks at the event between its slices.
    cancel = threading.Event()
    sampled: list[int] = []

    def values(self: Sine, t_s: np.ndarray) -> np.ndarray:
        sampled.append(t_s.size)
        cancel.set()  # as if Ctrl-C came while the first block was sampled
        return np.zeros(t_s.size)

    monkeypatch.setattr(Sine, "values", values)
    scenario = paper("duration_s=600")  # its environment is a sine force
    assert scenario.ticks > 4 * plan.TABLE_BLOCK_TICKS
    with pytest.raises(BatchCancelled):
        simulate([scenario], cancel=cancel)
    # One block's four samplings (its boundaries, two nodes, the left limits), not the 600 s of ticks.
    assert sampled == [plan.TABLE_BLOCK_TICKS] * 4


def test_each_batch_is_let_go_once_its_runs_are_taken(monkeypatch: pytest.MonkeyPatch) -> None:
    # A sweep's memory is a few batches, not all of them: some 160 bytes a run-tick each.
    scenarios = [paper("duration_s=0.2", f"seed={seed}") for seed in range(4)]
    monkeypatch.setattr(engine, "BATCH_RUN_TICKS", scenarios[0].ticks + 1)  # a run a batch
    taken: list[weakref.ref] = []

    def result(_: int, run: Any) -> int:
        taken.append(weakref.ref(run))
        return sum(ref() is not None for ref in taken[:-1])  # the earlier batches' runs still held

    assert run_many(scenarios, result=result, threads=1) == [0, 0, 0, 0]


def test_an_unsupported_run_runs_alone(monkeypatch: pytest.MonkeyPatch) -> None:
    scenario = paper("duration_s=0.3")
    assert unsupported(scenario) is None
    monkeypatch.setattr(engine, "BATCHED_METHODS", frozenset())
    assert "switching" in unsupported(scenario)
    used = []
    got = run_many([scenario], alone=lambda _, s: used.append(s) or alone(s))
    assert used == [scenario] and close(alone(scenario), got[0]) == []


@pytest.mark.parametrize("runs", [1, 5, 52, 53, 256])
def test_batches_cover_every_run_once_and_give_each_worker_a_share(runs: int) -> None:
    scenarios = [paper()] * runs  # 10 s runs: at most BATCH_RUN_TICKS // 10001 = 52 a batch
    largest = engine.BATCH_RUN_TICKS // (scenarios[0].ticks + 1)
    cut, single = engine.batches(scenarios, workers=2)
    assert single == [] and sorted(i for members in cut for i in members) == list(range(runs))
    sizes = [len(members) for members in cut]
    assert max(sizes) <= largest and max(sizes) - min(sizes) <= 1
    # Whole rounds of two workers (but for a single run), and at most one batch more than batches of
    # the largest size would make.
    assert len(cut) % 2 == 0 or len(cut) == runs == 1
    assert len(cut) <= math.ceil(runs / largest) + 1

class ListSink:
    """Keeps every message it is given, encoded (NaN latencies compare equal so)."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes, int]] = []

    def write(self, key: str, message: Message, log_time_ns: int) -> None:
        self.items.append((key, msgspec.json.encode(message), log_time_ns))

    def close(self) -> None:
        pass


@pytest.mark.parametrize("overrides", [
    (),
    ("link.master_to_slave={delay_ms = 2.0, jitter_ms = 6.0, duplicate = 0.2, keep_order = false}",
     "link.slave_to_master={delay_ms = 1.0, loss = 0.3, outages = [[0.4, 0.2]]}"),
    ("plant.slave_mass_kg=0.1", "plant.master_mass_kg=0.1", "controller.feedback=continuous",
     "controller.K2=12"),
])
def test_the_batch_publishes_the_single_runs_messages(overrides: tuple[str, ...]) -> None:
    from scenarios.batch.messages import messages

    scenario = paper("duration_s=1.0", *overrides)
    sink = ListSink()
    run_offline(scenario, sinks=[sink])
    batched = [(k, msgspec.json.encode(m), t) for k, m, t in messages(simulate([scenario])[0])]
    assert len(batched) == len(sink.items)
    assert batched == sink.items


def test_a_law_that_divides_by_zero_fails_its_batch_whose_runs_then_run_alone(
        monkeypatch: pytest.MonkeyPatch) -> None:
    import dataclasses

    from scenarios.batch import plan, program

    built = plan.slave_model

    def dividing(scenario: msgspec.Struct) -> plan.SlaveModel:
        # The live estimate's program becomes x_S / 0, a division whose divisor only the data shows.
        model = built(scenario)
        ops, values, outputs, sizes = (array.copy() for array in model.programs)
        live = program.record(lambda state: state[0] / 0.0, model.shape[0])
        q = 2 * model.law_mode.size + 1
        assert ops.shape[1] >= live.values.size
        ops[q, : live.values.size], values[q, : live.values.size] = live.ops, live.values
        outputs[q, 0], sizes[q] = live.outputs[0], (live.inputs, live.values.size, live.outputs.size)
        return dataclasses.replace(model, programs=(ops, values, outputs, sizes))

    monkeypatch.setattr(plan, "slave_model", dividing)
    scenario = paper("duration_s=0.05")
    with pytest.raises(ZeroDivisionError):
        simulate([scenario])
    used = []
    assert run_many([scenario], alone=lambda _, s: used.append(s) or "alone") == ["alone"]
    assert used == [scenario]


def test_compiled_events_give_the_single_runs_summaries_to_a_billionth() -> None:
    # Sweeps locate events by the compiled bisection (to rounding, not to the bit): walls, saturations of
    # the actuator and of the operator's force, on impaired links, several runs sharing a master and a
    # slave so that the compiled loop meets each one's events after its first.
    runs = mixed_runs()
    runs += [paper("duration_s=1.2", f"seed={seed}", "plant.slave_force_limit_N=0.8", "controller.K1=400",
                   "link.slave_to_master.loss=0.2") for seed in range(3)]
    batched = run_many(runs, events="compiled", threads=2)
    for scenario, got in zip(runs, batched, strict=True):
        assert close(alone(scenario), got) == [], scenario


@pytest.mark.parametrize("seed", [0, 7, 2**63 + 12345, -3])
@pytest.mark.parametrize("direction", ["master_to_slave", "slave_to_master"])
def test_the_compiled_pcg64_draws_numpys_uniforms(seed: int, direction: str) -> None:
    from numpy.random import PCG64, Generator, SeedSequence

    from scenarios.batch.compiled import pcg64_uniforms
    from scenarios.batch.schedule import _pcg64
    from scenarios.link.impairment import DIRECTION_IDS, DRAWS

    expected = Generator(PCG64(SeedSequence([seed % 2**64, DIRECTION_IDS[direction]]))).random((3000, DRAWS))
    state, maps = _pcg64(seed, direction)
    got = np.full((3000, DRAWS), -1.0)
    pcg64_uniforms(np.uint64(state >> 64), np.uint64(state & (2**64 - 1)), maps, np.arange(DRAWS), got)
    assert np.array_equal(got, expected)
    # Only the draws read are made; the others are left as they were.
    some = np.full((3000, DRAWS), -1.0)
    pcg64_uniforms(np.uint64(state >> 64), np.uint64(state & (2**64 - 1)), maps, np.array([1, 9]), some)
    assert np.array_equal(some[:, [1, 9]], expected[:, [1, 9]]) and np.all(np.delete(some, [1, 9], 1) == -1.0)


def test_a_process_without_scipys_linear_algebra_or_numbas_registries_batches_bit_for_bit() -> None:
    # Where nothing imported scipy.linalg (a run or a sweep from the command line), the engine loads its
    # cached loops with it hidden, and without numba's registries of implementations, which the first
    # line printed tells; the runs are still the very runs of a process where both are loaded (this one).
    import subprocess
    import sys

    from common.scenario_file import load_scenario
    from tests.conftest import SCENARIOS

    names = ["paper_example", "loss_10pct", "wall_contact_with_delay", "friction"]
    runs = [load_scenario(SCENARIOS / f"{name}.toml", ["duration_s=1"]) for name in names]
    run_many(runs, threads=2)  # the loops are in numba's cache, so the process below loads them
    script = (
        "import sys, msgspec\n"
        "from common.scenario_file import load_scenario\n"
        "from scenarios.batch.engine import run_many\n"
        f"runs = [load_scenario({str(SCENARIOS)!r} + f'/{{n}}.toml', ['duration_s=1']) for n in {names!r}]\n"
        "summaries = run_many(runs, threads=2)\n"
        "print('scipy.linalg' in sys.modules, 'numba.np.random.generator_methods' in sys.modules)\n"
        "print(msgspec.json.encode(summaries).decode())\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300,
                          cwd=SCENARIOS.parent)
    assert done.returncode == 0, done.stderr
    imported, summaries = done.stdout.splitlines()
    assert imported == "False False"
    expected = [alone(scenario) for scenario in runs]
    assert msgspec.json.decode(summaries) == msgspec.json.decode(msgspec.json.encode(expected))
