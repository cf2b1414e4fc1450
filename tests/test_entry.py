"""The console commands' quick exit: what a command relies on at exit still happens."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_a_quick_exit_keeps_the_status_runs_the_exit_handlers_and_flushes_the_streams(tmp_path: Path) -> None:
    # What a command leaves for its exit: output still in the streams' buffers, and exit handlers (a
    # temporary directory's removal, distributed's client shutdown, logging's flush). An exit that
    # skipped the interpreter's own end (os._exit) would lose all three.
    handled = tmp_path / "handled.txt"
    script = textwrap.dedent(f"""
        import atexit, sys
        from pathlib import Path
        from runtime.entry import exit_status

        atexit.register(Path({str(handled)!r}).write_text, "ran")
        print("to stdout", end="")
        print("to stderr", end="", file=sys.stderr)
        sys.exit(exit_status(7))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 7
    assert (done.stdout, done.stderr) == ("to stdout", "to stderr")
    assert handled.read_text() == "ran"
