"""The console commands' quick exit: what a command relies on at exit still happens."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

from runtime.entry import module_command
from scenarios.report import prestart

ROOT = Path(__file__).resolve().parents[1]
#: What the working folder's own scenarios package says when it is imported.
SHADOWED = "imported the working folder's scenarios"


def test_a_quick_exit_keeps_the_status_runs_the_exit_handlers_and_flushes_the_streams(tmp_path: Path) -> None:
    # What a command leaves for its exit: output still in the streams' buffers, and exit handlers (a
    # temporary directory's removal, distributed's client shutdown, logging's flush). An exit that
    # skipped the interpreter's own end (os._exit) would lose all three.
    handled = tmp_path / "handled.txt"
    script = textwrap.dedent(f"""
        import atexit, gc, sys
        from pathlib import Path
        from runtime.entry import exit_status

        atexit.register(lambda: Path({str(handled)!r}).write_text(f"frozen {{gc.get_freeze_count() > 0}}"))
        print("to stdout", end="")
        print("to stderr", end="", file=sys.stderr)
        sys.exit(exit_status(7))
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 7
    assert (done.stdout, done.stderr) == ("to stdout", "to stderr")
    assert handled.read_text() == "frozen True"


def _shadowing_folder(tmp_path: Path) -> Path:
    """A working directory whose own ``scenarios`` package would stop any process that imported it."""
    (tmp_path / "scenarios").mkdir()
    (tmp_path / "scenarios" / "__init__.py").write_text(f"raise SystemExit({SHADOWED!r})")
    return tmp_path


def test_a_module_started_from_a_folder_holding_a_scenarios_folder_is_this_package_s(tmp_path: Path) -> None:
    # A user's folder of scenario files named scenarios/, where `python -m` would import it instead.
    cwd = _shadowing_folder(tmp_path)
    shadowed = subprocess.run([sys.executable, "-m", "scenarios.link.emulator", "--help"], cwd=cwd,
                              capture_output=True, text=True, timeout=60)
    assert (shadowed.returncode, shadowed.stderr.strip()) == (1, SHADOWED)
    done = subprocess.run(module_command("scenarios.link.emulator", "--help"), cwd=cwd, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: teleop-link-emulator")


def test_the_drawing_process_started_from_such_a_folder_is_this_package_s(tmp_path: Path,
                                                                          monkeypatch) -> None:
    monkeypatch.chdir(_shadowing_folder(tmp_path))
    process = prestart.spawn()
    assert process is not None
    try:
        _, err = process.communicate(b"", timeout=60)  # nothing to draw: it prepares, and ends
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, err.decode()
