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

from scenarios.faults.cases import QUICK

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


def test_the_quick_fault_suite_passes(tmp_path: Path) -> None:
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
    assert not failed and suite.returncode == 0, f"{table}\n{failed}\n{log[-3000:]}"
    # Every case judged each of its criteria, and each run left its recording behind.
    for result in results:
        names = {c["name"] for c in result["checks"]}
        assert {"stable", "injected", "recording"} <= names, result
        assert (Path(result["run"]) / "recording.mcap").stat().st_size > 0
    assert all(name in table for name in QUICK)
