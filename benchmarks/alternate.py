"""Alternating pairs: one command timed in this tree and in another revision's, turn about.

On a machine whose speed drifts within minutes (this project's VM: the same offline run took 2.1 to 4.3 s
within an hour), one timing of each tree compares the minutes rather than the code. This times a
command ``--pairs`` times in each of two trees, in pairs whose order alternates, after one untimed run in
each (it fills numba's cache of a new tree, which takes half a minute), and prints every pair, the median
of the differences and the median ratio.

The other revision is checked out in a temporary git worktree, removed at the end. The command runs with
each tree as its working directory; it must import the project from there, so give it as
``python -m MODULE ...`` (``python`` is replaced by this interpreter): an installed console script would
import the tree it was installed from in both turns.

Run: ``.venv/bin/python -m benchmarks.alternate --base REV [--pairs 6] -- python -m scenarios.cli run
scenarios/paper_example.toml --mode offline --out /tmp/alt --quiet``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Each tree writes its bytecode, as Python does by default: a new worktree under PYTHONDONTWRITEBYTECODE
#: would compile every module at every run (about 0.1 s) and lose each pair by that.
COMMAND_ENV = {name: value for name, value in os.environ.items() if name != "PYTHONDONTWRITEBYTECODE"}


def timed(command: list[str], cwd: Path) -> float:
    """Run a command in a directory and return its wall time (s); a failure stops the benchmark."""
    start = time.perf_counter()
    done = subprocess.run(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                          env=COMMAND_ENV)
    wall = time.perf_counter() - start
    if done.returncode not in (0, 1):  # 1: ran, but unstable (a run's own verdict)
        raise SystemExit(f"{' '.join(command)} failed in {cwd} (exit {done.returncode}):\n{done.stderr}")
    return wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", required=True, metavar="REV", help="the revision to compare against")
    parser.add_argument("--pairs", type=int, default=6, help="timed pairs (default 6)")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command")
    args = parser.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command after --")
    if args.pairs < 1:
        parser.error(f"--pairs must be at least 1, not {args.pairs}")
    known = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet",
                            f"{args.base}^{{commit}}"], capture_output=True)
    if known.returncode != 0:
        parser.error(f"--base {args.base}: not a revision of {ROOT}")
    command = [sys.executable if word == "python" else word for word in command]
    with tempfile.TemporaryDirectory(prefix="alternate-") as scratch:
        base = Path(scratch) / "base"
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "--quiet", str(base),
                        args.base], check=True)
        try:
            trees = {"this": ROOT, "base": base}
            for tree in trees.values():
                timed(command, tree)
            walls: dict[str, list[float]] = {name: [] for name in trees}
            for pair in range(args.pairs):
                order = ("this", "base") if pair % 2 == 0 else ("base", "this")
                for name in order:
                    walls[name].append(timed(command, trees[name]))
                print(f"pair {pair + 1}: this tree {walls['this'][-1]:.2f} s, {args.base} "
                      f"{walls['base'][-1]:.2f} s ({order[0]} first)", flush=True)
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], check=False)
    differences = [b - t for t, b in zip(walls["this"], walls["base"], strict=True)]
    ratios = [b / t for t, b in zip(walls["this"], walls["base"], strict=True)]
    print(f"this tree faster by {statistics.median(differences):+.3f} s in the median pair "
          f"({min(differences):+.3f} to {max(differences):+.3f} s); median ratio {args.base} / this "
          f"{statistics.median(ratios):.3f}; medians {statistics.median(walls['this']):.2f} s and "
          f"{statistics.median(walls['base']):.2f} s")


if __name__ == "__main__":
    main()
