"""``teleop-scenario faults``: run the chosen fault cases, print the table, write ``DIR/faults.json``.

It prints a table (``DIR/faults.json`` keeps every figure, ``DIR/<case>/`` every run) and exits 1 if a
case fails. ``--quick`` runs the subset that CI runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common.scenario_file import ConfigError, load_scenario, parse_override
from runtime.bad_input import bad_input
from runtime.exit_codes import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK
from scenarios.faults.cases import CASES, FAULT_RUN_S, QUICK, FaultCase
from scenarios.faults.evidence import gather
from scenarios.faults.judging import CaseResult, Check, judge
from scenarios.prog import PROG
from scenarios.realtime import run_realtime
from scenarios.recording.reader import RecordingError

DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "paper_example.toml"


def run_case(case: FaultCase, scenario_file: Path, overrides: Sequence[str], out: Path) -> CaseResult:
    """Run one fault case and judge it.

    Parameters
    ----------
    case : FaultCase
        The case.
    scenario_file : Path
        The scenario it runs.
    overrides : sequence of str
        The user's ``--set`` overrides (the case's own and ``duration_s`` come after them).
    out : Path
        The case's directory.

    Returns
    -------
    CaseResult
        The verdict.

    Raises
    ------
    ConfigError
        When the scenario with the overrides is not valid.
    """
    everything = [*overrides, f"duration_s={FAULT_RUN_S}", *case.overrides]
    scenario = load_scenario(scenario_file, everything)
    out.mkdir(parents=True, exist_ok=True)
    station_args = {case.step: ["--clock-step-ms", f"{case.step_ms:g}"]} if case.step else {}
    run = run_realtime(scenario_file, everything, scenario, out, actions=case.actions,
                       station_args=station_args)
    if run.interrupted:
        raise KeyboardInterrupt
    try:
        evidence = gather(run.recording)
    except RecordingError as error:
        return CaseResult(case, [Check("recording", False, str(error))], {}, out, run.failure)
    checks, figures = judge(case, scenario, evidence, run)
    return CaseResult(case, checks, figures, out, run.failure)


def _cell(value: Any, unit: str) -> str:
    return "-" if value is None else f"{value:.0f} {unit}" if unit == "ms" else f"{value}"


def table(results: Sequence[CaseResult]) -> str:
    """The results as a text table, with every failed check spelled out below it.

    Parameters
    ----------
    results : sequence of CaseResult
        The verdicts.

    Returns
    -------
    str
        The table.
    """
    head = ("fault", "result", "safe entry", "recovery", "lost before", "sender drops", "max |x|", "misses")
    rows = [head]
    for r in results:
        f = r.figures
        rows.append((r.case.name, "pass" if r.passed else "FAIL",
                     "-" if f.get("safe_entry_ms") is None else f"{f['safe_entry_ms']:.1f} ms",
                     _cell(f.get("recovery_ms"), "ms"), _cell(f.get("lost_before_fault"), ""),
                     _cell(f.get("sender_dropped"), ""),
                     "-" if "max_abs_position_m" not in f else f"{f['max_abs_position_m']:.3f} m",
                     _cell(f.get("deadline_misses"), "")))
    widths = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    for r in results:
        for check in r.checks:
            if not check.passed:
                lines.append(f"  {r.case.name}: {check.name} failed: {check.detail}")
    return "\n".join(lines)


def _looks_like_a_file(name: str) -> bool:
    return name.endswith(".toml") or Path(name).is_file()


def _selection_problem(only: Sequence[str], quick: bool) -> str | None:
    """Why ``--only`` and ``--quick`` select no case to run (None when they select some)."""
    names = [c.name for c in CASES]
    unknown = [n for n in only if n not in names]
    if unknown:
        message = f"--only {', '.join(unknown)}: no such fault (see --list: {', '.join(names)})"
        files = [n for n in unknown if _looks_like_a_file(n)]
        if files:
            # --only takes one or more names, so argparse hands it the scenario file that follows.
            message += (f"; {files[0]} looks like the scenario FILE, which --only took as a case name: "
                        f"put FILE before --only, or after --, as in {PROG} faults FILE --only NAME ...")
        return message
    left_out = [n for n in only if n not in QUICK] if quick else []
    if left_out:
        # --quick keeps only the quick cases: a named case outside them would silently not run.
        empty = "selects no case" if len(left_out) == len(only) else f"would not run {', '.join(left_out)}"
        return (f"--only {', '.join(only)} with --quick {empty}: {', '.join(left_out)} "
                f"{'is' if len(left_out) == 1 else 'are'} not in the quick set ({', '.join(QUICK)}); "
                f"drop --quick to run {'it' if len(only) == 1 else 'all of them'}")
    return None


def _suite_keys(case: FaultCase) -> dict[str, str]:
    """The keys the suite sets for a case, each with why (a user's --set of one would be overridden)."""
    keys = {"duration_s": f"every case runs {FAULT_RUN_S:g} s, its fault at fixed times in it"}
    why = f"the {case.name} case sets it to inject its fault; --only can leave that case out"
    for override in case.overrides:
        keys[override.partition("=")[0].strip()] = why
    return keys


def _contains(value: Any, rest: Sequence[str]) -> bool:
    """Whether a table value (from ``--set link.master_to_slave={...}``) sets the key path ``rest``."""
    for segment in rest:
        if not isinstance(value, dict) or segment not in value:
            return False
        value = value[segment]
    return True


def _overrides_conflict(text: str, suite_key: str) -> bool:
    """Whether the user's ``--set`` text sets ``suite_key``, itself, a part of it or a table holding it."""
    user = text.partition("=")[0].strip().split(".")
    suite = suite_key.split(".")
    if user[: len(suite)] == suite:
        return True
    if suite[: len(user)] != user:
        return False
    try:
        _, value = parse_override(text)
    except ValueError:  # malformed: load_scenario says so
        return False
    return _contains(value, suite[len(user):])


def _overrides_problem(scenario_file: Path, overrides: Sequence[str],
                       chosen: Sequence[FaultCase]) -> str | None:
    """Why the user's ``--set`` overrides cannot be used with the chosen cases (None when they can).

    A key the suite sets itself is refused rather than silently overridden; the overrides are validated
    on their own first, so that an error names only what the user typed, then with each case's own.
    """
    for text in overrides:
        for case in chosen:
            for key, why in _suite_keys(case).items():
                if _overrides_conflict(text, key):
                    given = text.partition("=")[0].strip()
                    return f"--set {given}: the fault suite sets {key} itself ({why})"
    try:
        load_scenario(scenario_file, list(overrides))
    except ConfigError as error:
        return str(error)
    source = f"{scenario_file}" + (f" (with --set {' --set '.join(overrides)})" if overrides else "")
    for case in chosen:  # every case's scenario is checked before anything runs
        try:
            load_scenario(scenario_file, [*overrides, f"duration_s={FAULT_RUN_S}", *case.overrides])
        except ConfigError as error:
            where = f"{source}: {error.key}" if error.key else source
            return (f"{where}: {error.reason} (in the {case.name} case, which sets "
                    f"{', '.join(_suite_keys(case))})")
    return None


def command_faults(args: argparse.Namespace) -> int:
    """``teleop-scenario faults``: run the cases, print the table, write ``DIR/faults.json``.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed command line.

    Returns
    -------
    int
        0 when every case passed, 1 when one failed, 2 for bad input, 130 when interrupted.
    """
    if args.list:
        for case in CASES:
            print(f"{case.name:18} {'quick ' if case.name in QUICK else '      '}{case.what}")
        return EXIT_OK
    problem = _selection_problem(args.only, args.quick)
    if problem:
        return bad_input(PROG, problem)
    chosen = [c for c in CASES
              if (not args.only or c.name in args.only) and (not args.quick or c.name in QUICK)]
    scenario_file = Path(args.file)
    problem = _overrides_problem(scenario_file, args.set, chosen)
    if problem:
        return bad_input(PROG, problem)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return bad_input(PROG, f"--out {out}: cannot create the directory: {error.strerror}")
    results: list[CaseResult] = []
    started = time.monotonic()
    try:
        for index, case in enumerate(chosen):
            if not args.quiet:
                print(f"[{index + 1}/{len(chosen)}] {case.name}: {case.what} ...", file=sys.stderr,
                      flush=True)
            result = run_case(case, scenario_file, args.set, out / case.name)
            results.append(result)
            if not args.quiet:
                elapsed = time.monotonic() - started
                left = elapsed / (index + 1) * (len(chosen) - index - 1)
                verdict = "pass" if result.passed else "FAIL"
                print(f"    {verdict} ({elapsed:.0f} s elapsed, about {left:.0f} s left)",
                      file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the cases run so far are reported", file=sys.stderr)
        _write_results(out, results)
        print(table(results))
        return EXIT_INTERRUPTED
    _write_results(out, results)
    print(table(results))
    failed = [r.case.name for r in results if not r.passed]
    which = f"; failed: {', '.join(failed)}" if failed else ""
    print(f"{len(results) - len(failed)} of {len(results)} passed{which}; runs in {out}")
    return EXIT_FAILED if failed else EXIT_OK


def _write_results(out: Path, results: Sequence[CaseResult]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    entries = [{"fault": r.case.name, "what": r.case.what, "passed": r.passed, "figures": r.figures,
                "failure": r.failure, "run": str(r.out),
                "checks": [{"name": c.name, "passed": c.passed, "detail": c.detail} for c in r.checks]}
               for r in results]
    (out / "faults.json").write_text(json.dumps(entries, indent=2) + "\n")


def add_faults_parser(verbs: argparse._SubParsersAction) -> None:
    """Register ``faults`` on the ``teleop-scenario`` parser.

    Parameters
    ----------
    verbs : argparse._SubParsersAction
        The sub-command registry.
    """
    parser = verbs.add_parser(
        "faults", help="run the real-time fault suite and print a pass/fail table",
        description="Run each fault scenario on real processes (as run --mode realtime), judge its recording "
                    "(stable; safe state entered in time; recovery in time; nothing lost from the recording "
                    "before the fault; the fault visibly injected), print a table and write DIR/faults.json. "
                    "Exit 0 when every case passes, 1 when one fails.")
    parser.add_argument("file", metavar="FILE", nargs="?", default=str(DEFAULT_SCENARIO),
                        help="the scenario the faults are injected into (default: the bundled paper "
                             f"example); each case runs it for {FAULT_RUN_S:g} s")
    parser.add_argument("--quick", action="store_true",
                        help=f"only the CI subset: {', '.join(QUICK)}")
    parser.add_argument("--only", metavar="NAME", nargs="+", default=[],
                        help="only these cases (see --list)")
    parser.add_argument("--list", action="store_true", help="list the cases and exit")
    parser.add_argument("--set", metavar="KEY=VALUE", action="append", default=[],
                        help="override a key of the scenario, as for run (repeatable)")
    parser.add_argument("--out", metavar="DIR", default="runs/faults",
                        help="where the runs and faults.json go (default: runs/faults)")
    parser.add_argument("--quiet", action="store_true", help="print only the table")
    parser.set_defaults(handler=command_faults)
