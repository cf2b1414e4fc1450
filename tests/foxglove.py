"""Helpers for the tests that check recordings and the live view as Foxglove's own code reads them."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import ROOT

#: The check with Foxglove's and Lichtblick's own parsers, beside the repository (see its README).
FOXGLOVE_CHECK = ROOT.parent / "shared" / "tools" / "foxglove-check" / "foxglove-check"


def foxglove_check_unavailable() -> str | None:
    """Why foxglove-check cannot run here, or None when it can."""
    if not FOXGLOVE_CHECK.exists():
        return f"{FOXGLOVE_CHECK} is not there"
    for tool in ("node", "npm"):
        if shutil.which(tool) is None:
            return f"{tool} is not installed (foxglove-check runs Foxglove's parsers in node)"
    return None


def foxglove_check(recording: Path, tmp_path: Path) -> dict[str, Any]:
    """Run foxglove-check on a recording; fail with its problems unless it exits 0, else its JSON result."""
    reason = foxglove_check_unavailable()
    if reason is not None:
        pytest.skip(reason)
    out = tmp_path / f"{recording.stem}.check.json"
    done = subprocess.run([str(FOXGLOVE_CHECK), str(recording), "--json", str(out)], capture_output=True,
                          text=True, timeout=600, check=False)
    if done.returncode == 2:
        pytest.fail(f"foxglove-check could not run:\n{done.stdout}\n{done.stderr}")
    assert done.returncode == 0, \
        f"foxglove-check found problems in {recording}:\n{done.stdout}\n{done.stderr}"
    return json.loads(out.read_text())
