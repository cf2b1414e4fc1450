"""The scenario runner, the link model, reports, the bundled scenario files, and the Python API.

The API's names (:mod:`scenarios.api`) are importable from here, ``from scenarios import load_scenario,
run``; they are imported on first use, so that a command that needs none of them starts without them.
"""

from __future__ import annotations

import importlib
from typing import Any

#: The public names, all from scenarios.api (a test checks they are its __all__). Listed here so that a
#: missing attribute, such as a submodule that ``from scenarios import cli`` looks for first, does not
#: import the API.
API = (
    "Certificate", "CompareResult", "Recording", "RecordingError", "RunResult", "Scenario", "ScenarioError",
    "Summary", "SweepResult", "Trace", "certify", "compare", "load_scenario", "plot_report",
    "read_recording", "run", "salvage", "sweep",
)


def __getattr__(name: str) -> Any:
    """One of the API's names, from scenarios.api."""
    if name in API:
        return getattr(importlib.import_module("scenarios.api"), name)
    raise AttributeError(f"module 'scenarios' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *API])
