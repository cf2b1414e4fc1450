"""``teleop-scenario faults --quick``: the CI subset of the fault suite passes on this machine."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from common.scenario_file import load_scenario
from scenarios.faults.cases import QUICK
from tests.conftest import PAPER
from tests.realtime_judging import Messages, OtherLoad, safe_state_problems, stretches

pytestmark = pytest.mark.realtime


def _stop_everything(suite: subprocess.Popen, out: Path) -> None:
    """Stop the suite (it stops its runs' processes on SIGINT), then anything a run left behind."""
    if suite.poll() is None:
        suite.send_signal(signal.SIGINT)
        try:
            suite.wait(timeout=30)
        except subprocess.TimeoutExpired:
            suite.kill()
            suite.wait()
    for listing in out.glob("*/logs/processes.json"):
        with contextlib.suppress(json.JSONDecodeError, OSError):
            for pid in json.loads(listing.read_text()).values():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)


#: The suite's criteria that the machine's load changes by nature: how soon a starved station notices
#: a silence and recovers, how long another stall lasts, and how late a starved recorder last flushed
#: before it was killed (the killed recorder's "recording"). These are judged on an idle machine; on a
#: busy one a failure of them is reported, and every other criterion (the run stable, the fault
#: injected, the recording complete, which the stations' journals make it whatever the network dropped,
#: a killed recorder named and its file salvaged) must still pass, unless the fault came before the
#: stations had run (see _before_operation): a case is then only stable.
LOAD_SENSITIVE = ("recovery", "no other stretch", "cut-off file read")
#: Load-sensitive in one case only.
LOAD_SENSITIVE_IN = {"kill_recorder": ("recording",)}
#: The quick cases judged by tests/realtime_judging.py as well (its times are the stations' own stamps:
#: not for a case that steps a station's clock; and a killed recorder leaves too little to judge).
SAFE_STATE_JUDGED = ("outage", "delay_spike", "kill_slave")


def _load_sensitive(fault: str, check: str) -> bool:
    return (check in LOAD_SENSITIVE or check in LOAD_SENSITIVE_IN.get(fault, ())
            or check.endswith(" safe entry"))


def _before_operation(result: dict) -> bool:
    """Whether the runner's fault (a kill, a signal) came before both stations had run.

    The runner times it from the start of the master's process, and a start-up slowed by load can take
    longer than that: the case then tested nothing (a SIGUSR1 before the station's handler kills it).
    """
    run = Path(result["run"])
    events = json.loads((run / "logs" / "events.json").read_text()) \
        if (run / "logs" / "events.json").exists() else []
    if not events:
        return False
    messages = Messages.from_recording(run / "recording.mcap")
    for statuses in messages.statuses.values():
        ran = [int(e.split(" ", 1)[0]) for s in statuses for e in s.transitions if "-> running" in e]
        if not ran or min(ran) > events[0]["mono_ns"]:
            return True
    return False


def test_the_quick_fault_suite_passes(tmp_path: Path) -> None:
    load = OtherLoad()
    out = tmp_path / "faults"
    suite = subprocess.Popen([sys.executable, "-m", "scenarios.cli", "faults", "--quick", "--out", str(out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        table, log = suite.communicate(timeout=600)
    finally:
        _stop_everything(suite, out)
    results = json.loads((out / "faults.json").read_text())
    assert [r["fault"] for r in results] == list(QUICK), log
    failed = {r["fault"]: [c for c in r["checks"] if not c["passed"]] for r in results if not r["passed"]}
    if load.idle():
        assert not failed and suite.returncode == 0, f"{table}\n{failed}\n{log[-3000:]}"
    else:
        early = {r["fault"] for r in results if r["fault"] in failed and _before_operation(r)}
        excused = {f: [c for c in checks
                       if _load_sensitive(f, c["name"]) or (f in early and c["name"] != "stable")]
                   for f, checks in failed.items()}
        other = {f: [c for c in checks if c not in excused[f]] for f, checks in failed.items()}
        assert not any(other.values()), f"{table}\n{other}\n{log[-3000:]}"
        assert suite.returncode == (1 if failed else 0), log[-3000:]
        if failed:
            print(f"other processes used {load.share():.0%} of the machine; not judged: {excused}; "
                  f"the fault came before the operation in {sorted(early)}")
    # Every case judged each of its criteria, and each run left its recording behind.
    for result in results:
        names = {c["name"] for c in result["checks"]}
        assert {"stable", "injected", "recording"} <= names, result
        assert (Path(result["run"]) / "recording.mcap").stat().st_size > 0
    # What load cannot change, beyond the suite's own criteria: in the cases whose stations' clocks run
    # undisturbed and whose recorder lives, every stretch out of running was the safe state done right
    # (the slave held, flagged its feedback invalid, and left running only after watchdog_ms without
    # input; the master faded the force to zero over fade_ms), and the outage sent both out of it.
    scenario = load_scenario(PAPER)
    for result in results:
        if result["fault"] not in SAFE_STATE_JUDGED:
            continue
        messages = Messages.from_recording(Path(result["run"]) / "recording.mcap")
        found = stretches(messages)
        problems = safe_state_problems(messages, found, scenario)
        assert not problems, (result["fault"], problems)
        if result["fault"] == "outage":
            assert {s.station for s in found if s.end_ns is not None} == {"master", "slave"}, found
    assert all(name in table for name in QUICK)
