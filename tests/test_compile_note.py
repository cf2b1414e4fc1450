"""The note that the batch engine's loops are being compiled, at their first use in an installation."""

from __future__ import annotations

import io

import scenarios.batch.compiled as compiled
from scenarios.batch.engine import simulate
from scenarios.progress import note_compiling
from tests.conftest import paper


def test_once_the_engine_has_run_its_loops_are_in_the_cache() -> None:
    simulate([paper("duration_s=0.01")])
    assert compiled.cached() is True


def _note(scenarios, enabled=True) -> str:
    stream = io.StringIO()
    note_compiling(enabled, scenarios, stream)
    return stream.getvalue()


def test_the_note_is_given_only_before_a_compilation(monkeypatch) -> None:
    monkeypatch.setattr(compiled, "cached", lambda: False)
    assert "compiling the batch engine's loops" in _note([paper()])
    assert _note([paper()], enabled=False) == ""  # --quiet
    # A run the batch engine does not take runs in the single-run engine: nothing is compiled.
    assert _note([paper("controller.method=cruise")]) == ""
    for known in (True, None):
        monkeypatch.setattr(compiled, "cached", lambda known=known: known)
        assert _note([paper()]) == ""
