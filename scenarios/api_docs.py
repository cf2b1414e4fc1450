"""``docs/api.md``: the Python API's names, signatures and docstrings, generated from :mod:`scenarios.api`.

``python -m scenarios.api_docs`` writes it; ``--check`` exits 1 when the file differs from what the code
gives (a test runs that), so the document cannot fall behind the API.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
from pathlib import Path

from scenarios import api
from scenarios.generated_doc import write_or_check

#: Where the document lives, from the repository's root.
DOCUMENT = Path(__file__).resolve().parents[1] / "docs" / "api.md"

_HEADER = """# Python API

Generated from the docstrings of `scenarios/api.py` by `python -m scenarios.api_docs` (a test checks that
this file is what they give): edit the docstrings, not this file.

Every name is importable from the `scenarios` package. The API does what the `teleop-scenario`
commands do, through the same code: the same validation and error messages, the same engines, the same
files in an output folder. `examples/` has scripts that use it; each is run by a test.

A ten-line script: the paper's example at three slave masses, offline, and x_S(t) for each.

```python
import matplotlib.pyplot as plt

from scenarios import load_scenario, run

for mass_kg in (0.1, 1.0, 10.0):
    scenario = load_scenario("scenarios/paper_example.toml", {"plant.slave_mass_kg": mass_kg})
    trace = run(scenario).trace
    plt.plot(trace.time_s, trace.slave_position_m, label=f"m_S = {mass_kg} kg")
plt.xlabel("t [s]"), plt.ylabel("x_S [m]"), plt.legend(), plt.savefig("slave_positions.png")
```
"""

#: What the API re-exports from elsewhere, with where it is documented.
_ELSEWHERE = {
    "Scenario": "the validated scenario, `common.config.Scenario` (its keys: docs/scenario_files.md)",
    "Trace": "a run's signals, `scenarios.report.trace.Trace` (see `RunResult`)",
    "Recording": "what `read_recording` returns, `scenarios.recording.reader.Recording`",
    "RecordingError": "a file with nothing readable in it, `scenarios.recording.reader.RecordingError`",
    "ScenarioError": "a scenario that cannot be used: `source`, `key`, `reason` "
                     "(`common.scenario_file.ConfigError`)",
}


def _signature(function: object) -> str:
    """A function's signature with its annotations as written (they are strings in the module)."""
    signature = inspect.signature(function)
    parts = []
    for parameter in signature.parameters.values():
        text = f"**{parameter.name}" if parameter.kind is parameter.VAR_KEYWORD else parameter.name
        if parameter.annotation is not parameter.empty:
            text += f": {parameter.annotation}"
        if parameter.default is not parameter.empty:
            text += f" = {parameter.default!r}"
        parts.append(text)
    return f"({', '.join(parts)}) -> {signature.return_annotation}"


def _entry(name: str) -> str:
    """The section of one name."""
    item = getattr(api, name)
    if name in _ELSEWHERE:
        return f"### `{name}`\n\n{_ELSEWHERE[name]}.\n"
    if dataclasses.is_dataclass(item):
        fields = ", ".join(field.name for field in dataclasses.fields(item))
        heading = f"### class `{name}` ({fields})"
    else:
        heading = f"### `{name}{_signature(item)}`"
    return f"{heading}\n\n```text\n{inspect.getdoc(item)}\n```\n"


def render() -> str:
    """The text of docs/api.md.

    Returns
    -------
    str
        The document.
    """
    functions = [n for n in api.__all__ if inspect.isfunction(getattr(api, n))]
    others = [n for n in api.__all__ if n not in functions]
    parts = [_HEADER, "## Functions\n", *map(_entry, functions), "## Types\n", *map(_entry, others)]
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    """Write ``docs/api.md``, or check it.

    Parameters
    ----------
    argv : list of str, optional
        ``--check`` to compare instead of writing.

    Returns
    -------
    int
        0, or 1 when ``--check`` finds the file out of date.
    """
    return write_or_check(DOCUMENT, render, "python -m scenarios.api_docs", argv)


if __name__ == "__main__":
    sys.exit(main())
